"""Small datasets written in the real layouts, for the reader tests and the input benchmark
(benchmarks/training_suites.py): the files a reader meets, at any size."""

import numpy as np

from panojax import io


def random_rgb(rng, h, w):
  """An RGB image [h, w, 3] float32 of 8-bit values (exact through a PNG)."""
  return (np.round(rng.uniform(size=(h, w, 3)) * 255) / 255).astype(np.float32)


def write_3d60(root, rng, n=2, *, views=("Left_Down", "Up", "Right"), size=(16, 32), invalid=True):
  """n scenes of 3D60 (`Matterport3D/sceneI_color_0_VIEW_0.0.png` + `_depth_..exr`) under root.
  invalid: a few non-finite depth values in each file (the datasets' "no return").

  Returns ({(i, view): (rgb, depth)}, the Left_Down images' split-list lines)."""
  h, w = size
  truth, lines = {}, []
  for i in range(n):
    prefix = root / "Matterport3D" / f"scene{i}"
    prefix.parent.mkdir(parents=True, exist_ok=True)
    for v in views:
      rgb = random_rgb(rng, h, w)
      depth = rng.uniform(0.5, 8, (h, w)).astype(np.float32)
      if invalid:
        depth[0, :3] = np.inf
      io.write_image(f"{prefix}_color_0_{v}_0.0.png", rgb)
      io.write_exr_depth(f"{prefix}_depth_0_{v}_0.0.exr", depth)
      truth[(i, v)] = (rgb, depth)
    lines.append(f"Matterport3D/scene{i}_color_0_Left_Down_0.0.png")
  return truth, lines


def write_stanford2d3d(
  root, rng, areas=("area_1", "area_5a"), *, size=(16, 32), per_area=1, smooth=False, blank_rows=2
):
  """per_area panoramas of each Stanford2D3D area (`area_N/pano/{rgb,depth}/*.png`, depth uint16
  in 1/512 m) under root. smooth: images and depth drawn at 1/32 of the size and enlarged, as
  photographs compress (and decode) like smooth images; blank_rows: top rows of invalid depth
  (65535), as the real panoramas have.

  Returns {area: (rgb, raw depth) of its first panorama}."""
  h, w = size
  truth = {}
  for a in areas:
    (root / a / "pano" / "rgb").mkdir(parents=True, exist_ok=True)
    (root / a / "pano" / "depth").mkdir(parents=True, exist_ok=True)
    for k in range(per_area):
      name = f"camera_{a}_office_{k:02d}_frame_equirectangular_domain"
      if smooth:
        rgb = io.resize(random_rgb(rng, h // 32, w // 32), h, w)
        raw = io.resize(rng.integers(500, 4000, (h // 32, w // 32)).astype(np.float32), h, w)
        raw = np.round(raw).astype(np.uint16)
      else:
        rgb = random_rgb(rng, h, w)
        raw = rng.integers(100, 4000, (h, w)).astype(np.uint16)
      raw[:blank_rows] = 65535
      io.write_image(root / a / "pano" / "rgb" / f"{name}_rgb.png", rgb)
      io.write_depth_png(root / a / "pano" / "depth" / f"{name}_depth.png", raw, scale=1.0)
      truth.setdefault(a, (rgb, raw))
  return truth
