"""A depth map as a triangle mesh of the ERP grid, and its GLB and OBJ files.

`erp_mesh` (numpy only) places a vertex at every `stride`-th pixel centre of every
`stride`-th row, at its depth along its ray (camera frame: x right, y up, z forward; metres),
coloured by the image. Neighbouring vertices make two triangles per grid cell; the cells wrap
across the longitude seam, so the mesh is closed there. The poles are left open: the first
and last rows sit half a pixel from them, and a fan to a pole vertex would invent a depth
there. A triangle is dropped where its vertices' depths differ by more than `max_jump`
relatively (max / min - 1), so that foreground and background are not joined by a skin, and
where any of its depths is not valid (0 or not finite). Triangles face the camera.

Writing the files takes trimesh (`pip install "panojax[mesh]"`), imported only when a file is
written.
"""

import pathlib

import numpy as np

from panojax import geometry, io, validate

MESH_FORMATS = {"glb": ".glb", "obj": ".obj"}


def erp_mesh(
  depth: np.ndarray, image: np.ndarray, *, stride: int = 1, max_jump: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(vertices [N, 3] float32 metres, faces [F, 3] int32, colours [N, 3] uint8) of a depth map
  [H, W] and its image [H, W, 3] (float in [0, 1] or uint8): N = ceil(H / stride) *
  ceil(W / stride) vertices, row-major, every one kept (a dropped triangle leaves its
  vertices)."""
  depth = np.asarray(depth, np.float32)
  validate.check_erp_shape(*depth.shape[:2], "depth")
  if np.shape(image)[:2] != depth.shape:
    raise ValueError(f"image: {np.shape(image)} for a depth map of {depth.shape}")
  if stride < 1 or max_jump <= 0:
    raise ValueError(f"stride {stride} and max_jump {max_jump}: need stride >= 1, max_jump > 0")
  h, w = depth.shape
  rows, cols = np.arange(0, h, stride), np.arange(0, w, stride)
  rays = geometry.erp_grid_np(h, w)[2][rows][:, cols]
  d = depth[rows][:, cols]
  vertices = (rays * np.where(np.isfinite(d), d, 0.0)[..., None]).reshape(-1, 3)
  colours = np.asarray(image)[rows][:, cols]
  if colours.dtype != np.uint8:
    colours = np.clip(np.round(np.nan_to_num(colours) * 255.0), 0, 255).astype(np.uint8)
  nr, nc = len(rows), len(cols)
  r, c = np.meshgrid(np.arange(nr - 1), np.arange(nc), indexing="ij")
  a, b = r * nc + c, r * nc + (c + 1) % nc  # the cell's top corners; (c + 1) % nc: the seam
  below_a, below_b = a + nc, b + nc
  faces = np.concatenate(
    [
      np.stack([a, b, below_a], -1).reshape(-1, 3),
      np.stack([b, below_b, below_a], -1).reshape(-1, 3),
    ]
  )
  fd = d.reshape(-1)[faces]
  valid = np.all(np.isfinite(fd) & (fd > 0), axis=1)
  with np.errstate(divide="ignore", invalid="ignore"):
    jump = fd.max(axis=1) / fd.min(axis=1) - 1.0
  keep = valid & (jump <= max_jump)
  return vertices.astype(np.float32), faces[keep].astype(np.int32), colours.reshape(-1, 3)


def write_mesh(
  path: str | pathlib.Path, vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray
) -> pathlib.Path:
  """Writes a mesh as GLB or OBJ (by the suffix), atomically, with its vertex colours."""
  try:
    import trimesh
  except ImportError:
    raise ImportError("mesh files need trimesh: pip install 'panojax[mesh]'") from None
  path = pathlib.Path(path)
  kind = {v: k for k, v in MESH_FORMATS.items()}.get(path.suffix.lower())
  if kind is None:
    raise ValueError(f"{path}: a mesh file is {' or '.join(MESH_FORMATS.values())}")
  rgba = np.concatenate([colours, np.full((len(colours), 1), 255, np.uint8)], axis=1)
  mesh = trimesh.Trimesh(vertices, faces, vertex_colors=rgba, process=False)
  with io.atomic_path(path) as tmp:
    data = mesh.export(file_type=kind)
    tmp.write_bytes(data if isinstance(data, bytes) else data.encode())
  return path
