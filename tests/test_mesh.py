"""The ERP mesh: trimesh reloads its GLB and OBJ; vertices sit at their depth along their
rays; the seam is closed, the poles open; no triangle spans a depth jump above the
threshold; the vertex count follows the stride."""

import numpy as np
import pytest
import trimesh  # the mesh extra (in the test extra too)

from panojax import geometry, mesh
from panojax.data import synthetic


def scene(h=32):
  ex = synthetic.SyntheticScenes(seed=3, height=h, width=2 * h, length=1)[0]
  return ex["depth"], ex["rgb"]


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_vertices_sit_at_their_depth_and_the_count_follows_the_stride(stride):
  depth, rgb = scene()
  v, f, c = mesh.erp_mesh(depth, rgb, stride=stride)
  h, w = depth.shape
  rows, cols = np.arange(0, h, stride), np.arange(0, w, stride)
  assert v.shape == (len(rows) * len(cols), 3) and c.shape == v.shape and c.dtype == np.uint8
  np.testing.assert_allclose(np.linalg.norm(v, axis=1), depth[rows][:, cols].ravel(), rtol=1e-5)
  rays = geometry.erp_grid_np(h, w)[2][rows][:, cols].reshape(-1, 3)
  np.testing.assert_allclose(v / np.linalg.norm(v, axis=1, keepdims=True), rays, atol=1e-5)
  assert f.min() >= 0 and f.max() < len(v)


def test_the_seam_is_closed_the_poles_open_and_no_triangle_spans_a_jump():
  depth, rgb = scene()
  depth = depth.copy()
  depth[:, 20:30] *= 0.5  # a foreground slab: jumps of 100% at its edges
  v, f, _ = mesh.erp_mesh(depth, rgb, stride=1, max_jump=0.1)
  h, w = depth.shape
  d = depth.ravel()[f]
  assert np.all(d.max(1) / d.min(1) - 1 <= 0.1)
  cols = f % w
  assert np.any((cols == 0).any(1) & (cols == w - 1).any(1))  # cells across the seam
  assert not np.any((cols == 19).any(1) & (cols == 20).any(1))  # cut at the slab's edge
  # Every cell of a smooth map is kept: 2 triangles per cell, rows - 1 bands (poles open).
  smooth = np.full((h, w), 3.0, np.float32)
  _, f_all, _ = mesh.erp_mesh(smooth, rgb, stride=1)
  assert len(f_all) == 2 * (h - 1) * w
  # Triangles face the camera: their normals point towards the origin.
  tri = v[f_all] if len(v) == h * w else None
  normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
  assert np.all(np.einsum("ij,ij->i", normals, tri.mean(1)) < 0)


@pytest.mark.parametrize("suffix", [".glb", ".obj"])
def test_trimesh_reloads_the_file(tmp_path, suffix):
  depth, rgb = scene()
  v, f, c = mesh.erp_mesh(depth, rgb, stride=2)
  path = mesh.write_mesh(tmp_path / f"m{suffix}", v, f, c)
  loaded = trimesh.load(path, force="mesh", process=False)
  # The same triangles, corner for corner (OBJ keeps only the vertices a triangle uses).
  np.testing.assert_allclose(loaded.vertices[loaded.faces], v[f], rtol=1e-6, atol=1e-6)
  if suffix == ".glb":  # GLB keeps every vertex, in order, with its colour
    np.testing.assert_allclose(loaded.vertices, v, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(loaded.faces, f)
    np.testing.assert_array_equal(loaded.visual.vertex_colors[:, :3], c)
  with pytest.raises(ValueError, match="a mesh file is .glb or .obj"):
    mesh.write_mesh(tmp_path / "m.stl", v, f, c)


def test_importing_panojax_imports_no_extra():
  import subprocess
  import sys

  code = (
    "import sys, panojax, panojax.inference, panojax.predict, panojax.mesh; "
    "print(sorted(m for m in ('trimesh', 'gradio', 'tensorboardX', 'matplotlib') if m in sys.modules))"
  )
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.strip() == "[]"


def test_predict_writes_a_mesh_of_the_predicted_depth(tmp_path):
  from flax import nnx

  from panojax import inference, io, predict
  from panojax.configs import tiny
  from panojax.models import panodepth

  c = tiny.get_config("coarse")
  model = panodepth.PanoDepth.from_config(c.model, rngs=nnx.Rngs(0))
  predictor = inference.Predictor(c, *nnx.split(model), 0)
  _, rgb = scene()
  io.write_image(tmp_path / "in" / "p.png", rgb)
  opts = predict.Options(formats=("npy", "glb"), mesh_stride=2)
  report = predict.predict_files(
    predictor, [tmp_path / "in"], tmp_path / "out", opts, progress=False
  )
  assert not report["failed"], report
  depth = np.load(tmp_path / "out" / "p_depth.npy")
  loaded = trimesh.load(tmp_path / "out" / "p_mesh.glb", force="mesh", process=False)
  np.testing.assert_allclose(
    np.linalg.norm(loaded.vertices, axis=1), depth[::2, ::2].ravel(), rtol=1e-5
  )
