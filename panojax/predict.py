"""Batch prediction on image files: what panojax-predict runs (usable from Python too)."""

import dataclasses
import glob
import itertools
import os
import pathlib
from typing import Any

import numpy as np

from panojax import geometry, io, validate, viz
from panojax.io import MAX_IMAGE_PIXELS

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
FORMATS = ("npy", "png16", "exr", "color", "ply", "glb", "obj", "views", "panel")
# 16-bit PNG depth units: millimetres (panojax's default), Stanford2D3D's 1/512 m, and
# Matterport3D's 1/4000 m, so predictions sit beside the datasets' own files.
PNG16_SCALES = (1000, 512, 4000)


def collect_inputs(
  inputs: list[str | pathlib.Path], exclude: str | pathlib.Path | None = None
) -> tuple[list[pathlib.Path], list[tuple[str, str]]]:
  """Files, globs and folders (str or Path; a folder gives the images of its whole tree, sorted,
  but hidden files and folders and anything under `exclude`, the output folder).

  Returns (paths, unmatched): the de-duplicated paths, and (input, reason) for each folder or
  glob that gave no image, so that a typo is reported rather than predicting nothing. A missing
  file stays in `paths` (predict_files reports it).
  """
  exclude = pathlib.Path(exclude).resolve() if exclude is not None else None

  def wanted(q, top):
    rel = q.relative_to(top).parts
    return (
      q.suffix.lower() in IMAGE_SUFFIXES
      and q.is_file()
      and not any(part.startswith(".") for part in rel)
      and not (exclude is not None and q.resolve().is_relative_to(exclude))
    )

  paths, unmatched = [], []
  for item in map(str, inputs):
    p = pathlib.Path(item)
    if p.is_dir():
      found = sorted(q for q in p.rglob("*") if wanted(q, p))
      if not found:
        unmatched.append((item, f"a folder with no images ({', '.join(IMAGE_SUFFIXES)})"))
    elif any(ch in item for ch in "*?["):
      found = sorted(pathlib.Path(q) for q in glob.glob(item))
      if not found:
        unmatched.append((item, "no files match this pattern"))
    else:
      found = [p]
    paths += found
  seen, out = set(), []
  for p in paths:  # the same file given twice (a folder and a glob, or `a/../a/x.png`) once
    key = p.resolve()
    if key not in seen:
      seen.add(key)
      out.append(p)
  return out, unmatched


def output_stems(paths: list[pathlib.Path]) -> dict[pathlib.Path, pathlib.Path]:
  """{input path: its outputs' stem relative to the output folder}: the inputs' tree below their
  common folder (by resolved path, so `..` never leads out of the output folder), so `a/x.png`
  and `b/x.png` write `a/x_*` and `b/x_*`; inputs that would still share a stem (`x.png`,
  `x.jpg`) keep their suffix in it (`x_png`, `x_jpg`), and a stem still taken (`x_png.png`
  beside those) gets a number (`x_png_2`): no two inputs write the same file."""
  resolved = [p.resolve() for p in paths]
  root = pathlib.Path(os.path.commonpath([p.parent for p in resolved])) if paths else None
  stems = {p: r.relative_to(root).with_suffix("") for p, r in zip(paths, resolved, strict=True)}
  counts = {}
  for stem in stems.values():
    counts[stem] = counts.get(stem, 0) + 1
  named = {
    p: (s.with_name(f"{s.name}_{p.suffix.lstrip('.').lower()}") if counts[s] > 1 else s)
    for p, s in stems.items()
  }
  taken, out = set(), {}
  for p, s in named.items():
    stem, k = s, 2
    while stem.as_posix().lower() in taken:  # lower: the same file on a case-blind disk
      stem, k = s.with_name(f"{s.name}_{k}"), k + 1
    taken.add(stem.as_posix().lower())
    out[p] = stem
  return out


# The widths over heights that --allow-resize pads to 2:1: a panorama cropped in latitude (a
# 360x90 degree strip is 4:1) up to a square one; no camera makes a taller or a thinner image.
PAD_RATIOS = (1.0, 4.0)


def fit_to_erp(image: np.ndarray, allow_resize: bool) -> np.ndarray:
  """Returns a 2:1 image; non-2:1 inputs raise unless `allow_resize` (then they are padded
  with black rows/columns to 2:1, which keeps the pixels' angles where they were), and
  even then outside `PAD_RATIOS`."""
  h, w = image.shape[:2]
  if w == 2 * h:
    return image
  if not allow_resize:
    validate.check_erp_shape(h, w, "image", " (--allow-resize pads it to 2:1)")
  if not PAD_RATIOS[0] <= w / h <= PAD_RATIOS[1]:
    raise ValueError(
      f"image: {w}x{h} is not an equirectangular panorama or a crop of one (width / height "
      f"{w / h:.3g}; --allow-resize pads {PAD_RATIOS[0]:g} to {PAD_RATIOS[1]:g})"
    )
  if w > 2 * h:
    pad = (w // 2 + w % 2) - h
    return np.pad(image, ((pad // 2, pad - pad // 2), (0, 0), (0, 0)))
  pad = 2 * h - w
  return np.pad(image, ((0, 0), (pad // 2, pad - pad // 2), (0, 0)))


@dataclasses.dataclass
class Options:
  formats: tuple = ("npy", "color")
  overwrite: bool = False
  allow_resize: bool = False
  ply_stride: int = 2
  ply_max_depth: float | None = None
  cmap: str = "turbo"
  png16_scale: int = 1000
  batch_size: int = 1
  max_pixels: int = MAX_IMAGE_PIXELS  # an input that declares more is refused undecoded
  mesh_stride: int = 2  # glb, obj: a vertex every that many pixels (`mesh.erp_mesh`)
  mesh_max_jump: float = 0.1  # glb, obj: cut triangles whose depths differ more, relatively

  def __post_init__(self):
    self.formats = tuple(self.formats)
    if self.cmap not in io.COLORMAPS:
      raise ValueError(f"cmap: expected one of {sorted(io.COLORMAPS)}, got {self.cmap!r}")
    if self.png16_scale not in PNG16_SCALES:
      raise ValueError(f"png16_scale: expected one of {PNG16_SCALES}, got {self.png16_scale}")
    if self.batch_size < 1:
      raise ValueError(f"batch_size: need >= 1, got {self.batch_size}")
    if self.max_pixels < 1:
      raise ValueError(f"max_pixels: need >= 1, got {self.max_pixels}")
    if not self.formats:
      raise ValueError(f"formats: none given; choose from {FORMATS}")
    bad = set(self.formats) - set(FORMATS)
    if bad:
      raise ValueError(f"formats: unknown {sorted(bad)}; choose from {FORMATS}")
    if self.ply_stride < 1:
      raise ValueError(f"ply_stride: need >= 1, got {self.ply_stride}")
    if self.mesh_stride < 1 or not self.mesh_max_jump > 0:
      raise ValueError(
        f"mesh_stride {self.mesh_stride}, mesh_max_jump {self.mesh_max_jump}: need >= 1 and > 0"
      )
    if {"glb", "obj"} & set(self.formats):
      import importlib.util

      if importlib.util.find_spec("trimesh") is None:  # before any image is predicted
        raise ValueError("formats glb and obj need trimesh: pip install 'panojax[mesh]'")
    if self.ply_max_depth is not None and not self.ply_max_depth > 0:
      raise ValueError(f"ply_max_depth: need > 0 metres, got {self.ply_max_depth}")


def outputs_for(
  stem: pathlib.Path, out_dir: pathlib.Path, formats: tuple[str, ...]
) -> dict[str, pathlib.Path]:
  """{format: output path} for an input whose outputs' stem is `stem` (a relative path)."""
  stem = pathlib.Path(stem)
  names = {
    "npy": "_depth.npy",
    "png16": "_depth.png",
    "exr": "_depth.exr",
    "color": "_depth_color.png",
    "ply": ".ply",
    "glb": "_mesh.glb",
    "obj": "_mesh.obj",
    "views": "_view0.png",
    "panel": "_panel.png",
  }
  return {f: out_dir / stem.parent / f"{stem.name}{names[f]}" for f in formats}


def write_prediction(
  stem: pathlib.Path, image: np.ndarray, result: dict, out_dir: pathlib.Path, opts: "Options"
) -> list[pathlib.Path]:
  """Writes the selected formats for one image; returns the paths written."""
  depth = result["depth"]
  written = []
  paths = outputs_for(stem, out_dir, opts.formats)
  if "npy" in paths:
    io.write_npy(paths["npy"], depth.astype(np.float32))
  if "png16" in paths:
    io.write_depth_png(paths["png16"], depth, scale=opts.png16_scale)
    sidecar = paths["png16"].with_suffix(".json")
    io.write_json(
      sidecar,
      {
        "depth_png_scale": opts.png16_scale,
        "metres": f"value / {opts.png16_scale}",
        "invalid": 0,
        "saturates_at_m": 65535 / opts.png16_scale,
      },
    )
    written.append(sidecar)
  if "exr" in paths:
    io.write_exr_depth(paths["exr"], depth)
  if "color" in paths:
    io.write_image(paths["color"], viz.depth_with_colour_bar(depth, cmap=opts.cmap))
  if {"glb", "obj"} & set(paths):
    from panojax import mesh

    built = mesh.erp_mesh(depth, image, stride=opts.mesh_stride, max_jump=opts.mesh_max_jump)
    for f in ("glb", "obj"):
      if f in paths:
        mesh.write_mesh(paths[f], *built)
  if "ply" in paths:
    s = max(1, int(opts.ply_stride))
    pts = np.asarray(geometry.depth_to_points(depth.astype(np.float32)))[::s, ::s].reshape(-1, 3)
    cols = image[::s, ::s].reshape(-1, 3)
    keep = np.isfinite(pts).all(-1) & (np.linalg.norm(pts, axis=-1) > 0)
    if opts.ply_max_depth:
      keep &= depth[::s, ::s].reshape(-1) <= opts.ply_max_depth
    io.write_ply(paths["ply"], pts[keep], cols[keep])
  if "views" in paths and "synth" in result:
    for m, view in enumerate(result["synth"]):
      p = paths["views"].with_name(f"{pathlib.Path(stem).name}_view{m}.png")
      io.write_image(p, view)
      written.append(p)
  if "panel" in paths:
    tiles = [("input", image), ("depth", viz.colorize_depth(depth, cmap=opts.cmap))]
    if "coarse" in result:
      tiles.append(("coarse", viz.colorize_depth(result["coarse"], cmap=opts.cmap)))
    if "confidence" in result:
      tiles.append(("confidence", viz.colorize_error(result["confidence"], vmax=1.0)))
    io.write_image(paths["panel"], viz.panel(tiles, columns=2))
  written += [p for f, p in paths.items() if f != "views"]
  return written


def predict_video(
  predictor: Any,
  path: pathlib.Path,
  stem: pathlib.Path,
  out_dir: pathlib.Path,
  opts: Options,
  *,
  progress: bool = True,
) -> list[pathlib.Path]:
  """Depth for every frame of an equirectangular video, in batches of `opts.batch_size`:
  `STEM_depth.mp4` (colour-mapped, with a colour bar in metres; the range is the first
  batch's 1st to 99th percentile, kept for the whole video so colours do not flicker) and,
  with "npy" in `opts.formats`, `STEM_frames/NNNNNN_depth.npy` per frame. Frames are
  predicted independently: no temporal smoothing. Returns the paths written."""
  video = out_dir / stem.parent / f"{stem.name}_depth.mp4"
  frames_dir = out_dir / stem.parent / f"{stem.name}_frames"
  reader = io.VideoReader(path, max_pixels=opts.max_pixels)
  written, size, bar = [], predictor.fixed_batch or opts.batch_size, None
  try:
    if progress:
      from tqdm import tqdm

      bar = tqdm(total=len(reader) or None, desc=path.name, unit="frame")
    batches = _batched((fit_to_erp(f, opts.allow_resize) for f in reader), opts.batch_size)
    first = next(batches, None)
    if first is None:
      raise io.ImageReadError(f"{path}: a video with no frames")
    h, w = first[0].shape[:2]
    with io.video_writer(video, reader.fps, (w + 64, h)) as write:
      lo = hi = None
      k = 0
      for batch in itertools.chain([first], batches):
        depths = predictor(batch, batch_size=size)
        if lo is None:
          lo, hi = (float(np.percentile(np.stack(depths), q)) for q in (1, 99))
          bar_image = viz.colour_bar(h, 64, lo, hi, cmap=opts.cmap)
        for depth in depths:
          coloured = viz.colorize_depth(depth, vmin=lo, vmax=hi, cmap=opts.cmap)
          write(np.concatenate([coloured, bar_image], axis=1))
          if "npy" in opts.formats:
            io.write_npy(frames_dir / f"{k:06d}_depth.npy", depth.astype(np.float32))
            written.append(frames_dir / f"{k:06d}_depth.npy")
          k += 1
        if bar is not None:
          bar.update(len(batch))
    written.append(video)
  finally:
    reader.close()
    if bar is not None:
      bar.close()
  return written


def _batched(items, n):
  it = iter(items)
  while batch := list(itertools.islice(it, n)):
    yield batch


def predict_files(
  predictor: Any, inputs: list, out_dir: str | pathlib.Path, opts: Options, *, progress: bool = True
) -> dict:
  """Predicts every input (see `collect_inputs`), writing `opts.formats` into `out_dir`, the
  inputs' folder tree mirrored there (`output_stems`); every file is written whole or not at all.

  Returns {"written": [paths], "failed": [(input, reason)], "skipped_existing": [inputs]}: an
  unreadable or non-2:1 image, a missing file and a folder or glob with no image each fail on
  their own; the others are still predicted. Existing output files are kept (unless
  `opts.overwrite`): an image whose every output exists is skipped, and one with some missing
  (a format added since the last run) gets those. A video file (`io.VIDEO_SUFFIXES`, given
  by name or glob; folders give images only) goes through `predict_video`.
  """
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  paths, unmatched = collect_inputs(inputs, exclude=out_dir)
  stems = output_stems(paths)
  videos = [p for p in paths if p.suffix.lower() in io.VIDEO_SUFFIXES]
  paths = [p for p in paths if p not in videos]
  want = ["depth"]
  if "views" in opts.formats:
    want.append("synth")
  if "panel" in opts.formats:
    want += ["coarse", "confidence"]
  outputs = tuple(want)
  report = {"written": [], "failed": list(unmatched), "skipped_existing": []}
  for path in videos:
    video = out_dir / stems[path].parent / f"{stems[path].name}_depth.mp4"
    if video.exists() and not opts.overwrite:
      report["skipped_existing"].append(str(path))
      continue
    try:
      written = predict_video(predictor, path, stems[path], out_dir, opts, progress=progress)
      report["written"] += [str(p) for p in written]
    except (OSError, ValueError) as e:
      report["failed"].append((str(path), str(e)))
  bar = None
  if progress:
    from tqdm import tqdm

    bar = tqdm(total=len(paths), desc="predict", unit="image")
  for start in range(0, len(paths), opts.batch_size):
    batch = []  # (path, image, formats to write) of this batch's readable inputs
    for path in paths[start : start + opts.batch_size]:
      try:
        if not path.is_file():
          raise FileNotFoundError("no such file")
        targets = outputs_for(stems[path], out_dir, opts.formats)
        todo = tuple(f for f, p in targets.items() if opts.overwrite or not p.exists())
        if not todo:
          report["skipped_existing"].append(str(path))
          continue
        image = io.read_image(path, max_pixels=opts.max_pixels, keep_uint8=True)
        batch.append((path, fit_to_erp(image, opts.allow_resize), todo))
      except (OSError, ValueError) as e:
        report["failed"].append((str(path), str(e)))
    if batch:
      size = predictor.fixed_batch or opts.batch_size  # an export runs its own batch size
      try:
        results = predictor([im for _, im, _ in batch], outputs=outputs, batch_size=size)
      except ValueError:  # an image the model refuses: one by one, so that it alone fails
        results = []
        for path, image, _ in batch:
          try:
            results.append(predictor(image, outputs=outputs))
          except ValueError as e:
            report["failed"].append((str(path), str(e)))
            results.append(None)
      for (path, image, todo), result in zip(batch, results, strict=True):
        if result is None:
          continue
        if outputs == ("depth",):  # the predictor gives the depth map itself for depth alone
          result = {"depth": result}
        try:
          written = write_prediction(
            stems[path], image, result, out_dir, dataclasses.replace(opts, formats=todo)
          )
          report["written"] += [str(p) for p in written]
        except (OSError, ValueError) as e:
          report["failed"].append((str(path), str(e)))
    if bar is not None:
      bar.update(len(paths[start : start + opts.batch_size]))
  if bar is not None:
    bar.close()
  return report
