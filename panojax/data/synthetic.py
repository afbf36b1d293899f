"""The embedded dataset: procedural indoor rooms, ray cast exactly into ERP.

A scene is a room (floor, ceiling, four walls) with furniture-like boxes (yaw-rotated),
cylinders and spheres, and sometimes an interior wall with a doorway (for occlusions). Every
surface has its own multi-scale value-noise texture (two colours mixed by 4 octaves, octaves
faded out below the pixel footprint so the renders do not alias) and is lit by a few point
lights (Lambertian, no shadows: shading is view independent, so every view of a scene is
photometrically consistent). `render_scene` casts one ray per pixel from any camera centre:
the same scene seen at `c + t` for each translation t gives exact multi-view ground truth.

Everything here is numpy (it is input data); scenes are deterministic in (seed, index).
"""

import dataclasses
from collections.abc import Sequence

import numpy as np

from panojax import geometry

_EPS = 1e-4
_TILE = 256


@dataclasses.dataclass(frozen=True)
class Scene:
  """A procedural room. Lengths in metres, world frame = camera frame axes (y up)."""

  room_lo: np.ndarray  # [3]
  room_hi: np.ndarray  # [3]
  camera: np.ndarray  # [3] reference camera centre
  boxes: np.ndarray  # [K, 7]: centre xyz, half sizes xyz, yaw
  cylinders: np.ndarray  # [K, 5]: cx, cz, radius, y0, y1
  spheres: np.ndarray  # [K, 4]: centre xyz, radius
  colours: np.ndarray  # [S, 2, 3] two albedos per surface
  tex: np.ndarray  # [S, 4]: lattice spacing (m), u offset, v offset, angle
  lights: np.ndarray  # [L, 4]: position xyz, intensity
  noise: np.ndarray  # [_TILE, _TILE] value-noise lattice

  @property
  def num_surfaces(self) -> int:
    return len(self.colours)


def _add_box(boxes, centre, half, yaw=0.0):
  boxes.append(np.array([*centre, *half, yaw], np.float64))


def make_scene(seed: int, index: int, *, doorway_probability: float = 0.5) -> "Scene":
  """The scene of (seed, index): a random room, furniture and lights."""
  rng = np.random.default_rng([int(seed), int(index)])
  size = np.array([rng.uniform(3.0, 7.0), rng.uniform(2.4, 3.2), rng.uniform(3.0, 7.0)])
  lo = -size / 2
  lo[1] = 0.0
  hi = lo + size
  margin = 0.8
  camera = np.array(
    [
      rng.uniform(lo[0] + margin, hi[0] - margin),
      rng.uniform(1.0, 1.7),
      rng.uniform(lo[2] + margin, hi[2] - margin),
    ]
  )
  boxes, cylinders, spheres = [], [], []

  def far_from_camera(x, z, radius):
    return np.hypot(x - camera[0], z - camera[2]) > radius + 0.5

  if rng.uniform() < doorway_probability:
    axis = int(rng.integers(2)) * 2  # 0: wall at constant x, 2: at constant z
    other = 2 - axis
    pos = rng.uniform(lo[axis] + 0.6, hi[axis] - 0.6)
    if abs(pos - camera[axis]) > 0.6:
      door_w, door_h = rng.uniform(0.8, 1.4), rng.uniform(1.9, 2.2)
      door_c = rng.uniform(lo[other] + 0.4 + door_w / 2, hi[other] - 0.4 - door_w / 2)
      t = 0.06
      segments = [
        (lo[other], door_c - door_w / 2, 0.0, hi[1]),
        (door_c + door_w / 2, hi[other], 0.0, hi[1]),
        (door_c - door_w / 2, door_c + door_w / 2, door_h, hi[1]),
      ]
      for a, b, y0, y1 in segments:
        centre, half = np.zeros(3), np.zeros(3)
        centre[axis], half[axis] = pos, t
        centre[other], half[other] = (a + b) / 2, (b - a) / 2
        centre[1], half[1] = (y0 + y1) / 2, (y1 - y0) / 2
        _add_box(boxes, centre, half)

  for _ in range(int(rng.integers(3, 7))):
    half = np.array([rng.uniform(0.15, 0.7), rng.uniform(0.2, 0.6), rng.uniform(0.15, 0.7)])
    for _try in range(10):
      x = rng.uniform(lo[0] + 0.1 + half[0], hi[0] - 0.1 - half[0])
      z = rng.uniform(lo[2] + 0.1 + half[2], hi[2] - 0.1 - half[2])
      if far_from_camera(x, z, np.hypot(half[0], half[2])):
        _add_box(boxes, (x, half[1], z), half, rng.uniform(0, np.pi))
        break
  for _ in range(int(rng.integers(1, 4))):
    radius, height = rng.uniform(0.1, 0.35), rng.uniform(0.4, 2.0)
    x = rng.uniform(lo[0] + 0.1 + radius, hi[0] - 0.1 - radius)
    z = rng.uniform(lo[2] + 0.1 + radius, hi[2] - 0.1 - radius)
    if far_from_camera(x, z, radius):
      cylinders.append([x, z, radius, 0.0, height])
  for _ in range(int(rng.integers(1, 4))):
    radius = rng.uniform(0.12, 0.4)
    x = rng.uniform(lo[0] + radius, hi[0] - radius)
    z = rng.uniform(lo[2] + radius, hi[2] - radius)
    y = rng.uniform(radius, hi[1] - radius)
    if far_from_camera(x, z, radius):
      spheres.append([x, y, z, radius])

  boxes = np.array(boxes, np.float64).reshape(-1, 7)
  cylinders = np.array(cylinders, np.float64).reshape(-1, 5)
  spheres = np.array(spheres, np.float64).reshape(-1, 4)
  num_surfaces = 6 + len(boxes) + len(cylinders) + len(spheres)
  hue = rng.uniform(0.15, 0.95, (num_surfaces, 3))
  colours = np.stack(
    [
      hue,
      np.clip(
        hue * rng.uniform(0.3, 0.8, (num_surfaces, 1)) + rng.uniform(-0.1, 0.1, (num_surfaces, 3)),
        0.02,
        1,
      ),
    ],
    1,
  )
  tex = np.stack(
    [
      rng.uniform(0.08, 0.3, num_surfaces),
      rng.uniform(0, _TILE, num_surfaces),
      rng.uniform(0, _TILE, num_surfaces),
      rng.uniform(0, np.pi, num_surfaces),
    ],
    1,
  )
  n_lights = int(rng.integers(2, 4))
  lights = np.stack(
    [
      rng.uniform(lo[0] + 0.3, hi[0] - 0.3, n_lights),
      np.full(n_lights, hi[1] - 0.15),
      rng.uniform(lo[2] + 0.3, hi[2] - 0.3, n_lights),
      rng.uniform(0.6, 1.2, n_lights),
    ],
    1,
  )
  noise = rng.uniform(0.0, 1.0, (_TILE, _TILE)).astype(np.float32)
  return Scene(lo, hi, camera, boxes, cylinders, spheres, colours, tex, lights, noise)


def _room_exit(scene, origin, dx, dy, dz):
  """Distance [N] to the room's inside faces."""
  t = np.full(dx.shape, np.inf, np.float32)
  for k, comp in enumerate((dx, dy, dz)):
    lo = (scene.room_lo[k] - origin[k]) / comp
    hi = (scene.room_hi[k] - origin[k]) / comp
    t = np.minimum(t, np.maximum(lo, hi))
  return t


def _box_hits(boxes, origin, dx, dy, dz):
  """Entry distances [N, K] into yaw-rotated boxes (inf where missed)."""
  c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
  rel = origin - boxes[:, :3]
  o_l = (c * rel[:, 0] - s * rel[:, 2], rel[:, 1], s * rel[:, 0] + c * rel[:, 2])
  d_l = (c * dx - s * dz, np.broadcast_to(dy, (len(dx), len(boxes))), s * dx + c * dz)
  t_near = np.full((len(dx), len(boxes)), -np.inf, np.float32)
  t_far = np.full((len(dx), len(boxes)), np.inf, np.float32)
  for k in range(3):
    inv = 1.0 / d_l[k]
    t1 = (-boxes[:, 3 + k] - o_l[k]) * inv
    t2 = (boxes[:, 3 + k] - o_l[k]) * inv
    t_near = np.maximum(t_near, np.minimum(t1, t2))
    t_far = np.minimum(t_far, np.maximum(t1, t2))
  return np.where((t_near < t_far) & (t_near > _EPS), t_near, np.inf)


def _box_normals(boxes, points):
  """Outward normals [N, 3] of points on boxes [N, 7] (one box per point)."""
  c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
  rel = points - boxes[:, :3]
  p_l = np.stack([c * rel[:, 0] - s * rel[:, 2], rel[:, 1], s * rel[:, 0] + c * rel[:, 2]], -1)
  ratio = np.abs(p_l) / boxes[:, 3:6]
  axis = np.argmax(ratio, axis=1)
  n_l = np.zeros_like(p_l)
  n_l[np.arange(len(p_l)), axis] = np.sign(p_l[np.arange(len(p_l)), axis])
  return np.stack([c * n_l[:, 0] + s * n_l[:, 2], n_l[:, 1], -s * n_l[:, 0] + c * n_l[:, 2]], -1)


def _cylinder_hits(cyl, origin, dx, dy, dz):
  """Entry distances [N, K] into vertical cylinders (side or top cap)."""
  ox, oz = origin[0] - cyl[:, 0], origin[2] - cyl[:, 1]
  a = dx * dx + dz * dz
  b = 2 * (ox * dx + oz * dz)
  c = ox * ox + oz * oz - cyl[:, 2] ** 2
  disc = b * b - 4 * a * c
  t_side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
  y_side = origin[1] + t_side * dy
  t_side = np.where(
    (disc > 0) & (t_side > _EPS) & (y_side >= cyl[:, 3]) & (y_side <= cyl[:, 4]), t_side, np.inf
  )
  t_cap = (cyl[:, 4] - origin[1]) / dy
  px, pz = ox + t_cap * dx, oz + t_cap * dz
  cap_ok = (t_cap > _EPS) & (px * px + pz * pz <= cyl[:, 2] ** 2) & (origin[1] > cyl[:, 4])
  return np.minimum(t_side, np.where(cap_ok, t_cap, np.inf))


def _cylinder_normals(cyl, points):
  side = np.stack([points[:, 0] - cyl[:, 0], np.zeros(len(points)), points[:, 2] - cyl[:, 1]], -1)
  side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-9)
  cap = (points[:, 1] >= cyl[:, 4] - 1e-4) & (
    np.hypot(points[:, 0] - cyl[:, 0], points[:, 2] - cyl[:, 1]) < cyl[:, 2] * (1 - 1e-4)
  )
  return np.where(cap[:, None], np.array([0.0, 1.0, 0.0]), side)


def _sphere_hits(sph, origin, d):
  rel = origin - sph[:, :3]
  b = d @ rel.T.astype(np.float32)
  c = (rel * rel).sum(-1) - sph[:, 3] ** 2
  disc = b * b - c
  t = -b - np.sqrt(np.maximum(disc, 0))
  return np.where((disc > 0) & (t > _EPS), t, np.inf)


def _intersect(scene, origin, d):
  """Nearest hit of rays `origin + t d` (d [N, 3] unit): (t [N], surface id [N], normal [N, 3]).

  Surface ids: 0-5 room faces (x lo, x hi, y lo (floor), y hi, z lo, z hi), then boxes,
  cylinders, spheres in order.
  """
  n = len(d)
  dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
  with np.errstate(divide="ignore", invalid="ignore"):
    t_room = _room_exit(scene, origin, d[:, 0], d[:, 1], d[:, 2])
    groups = [(_box_hits, scene.boxes), (_cylinder_hits, scene.cylinders)]
    candidates = [t_room[:, None]]
    for fn, prims in groups:
      if len(prims):
        candidates.append(fn(prims, origin, dx, dy, dz))
    if len(scene.spheres):
      candidates.append(_sphere_hits(scene.spheres, origin, d))
    t_all = np.concatenate(candidates, axis=1)
  winner = np.argmin(t_all, axis=1)
  t = t_all[np.arange(n), winner]
  points = origin + t[:, None] * d
  normals = np.zeros((n, 3), np.float32)
  ids = np.zeros(n, np.int64)

  room = winner == 0
  p = points[room]
  dist = np.stack([np.abs(p - scene.room_lo), np.abs(p - scene.room_hi)], -1)  # [n, 3, 2]
  flat = dist.reshape(len(p), 6).argmin(axis=1)
  axis, is_hi = flat // 2, flat % 2
  face_n = np.zeros((len(p), 3), np.float32)
  face_n[np.arange(len(p)), axis] = np.where(is_hi == 1, -1.0, 1.0)
  normals[room], ids[room] = face_n, axis * 2 + is_hi

  offset = 1
  for prims, normal_fn in (
    (scene.boxes, _box_normals),
    (scene.cylinders, _cylinder_normals),
    (scene.spheres, None),
  ):
    k = len(prims)
    sel = (winner >= offset) & (winner < offset + k)
    if k and sel.any():
      which = winner[sel] - offset
      if normal_fn is None:
        normals[sel] = (points[sel] - prims[which, :3]) / prims[which, 3:4]
      else:
        normals[sel] = normal_fn(prims[which], points[sel])
      ids[sel] = 6 + (offset - 1) + which
    offset += k
  return t, ids, normals


def _texture(scene, points, normals, ids, footprint):
  """Albedo [N, 3] of hit points: two colours mixed by 4 octaves of value noise."""
  spacing, off_u, off_v, angle = (scene.tex[ids, k] for k in range(4))
  # Planar coordinates on the plane most facing the normal (consistent across views: they are
  # a function of the 3D point only).
  major = np.argmax(np.abs(normals), axis=1)
  u = np.where(major == 0, points[:, 2], points[:, 0])
  v = np.where(major == 1, points[:, 2], points[:, 1])
  cu, su = np.cos(angle), np.sin(angle)
  u, v = cu * u - su * v, su * u + cu * v
  signal = np.zeros(len(points))
  total = np.zeros(len(points))
  for octave in range(4):
    s = spacing * 2.0 ** (2 - octave)  # lattice spacing, coarse to fine
    fade = np.clip(s / footprint - 1.0, 0.0, 1.0)
    amp = 0.8**octave * fade
    x = u / s + off_u + 37 * octave
    y = v / s + off_v + 91 * octave
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    x0 = x0.astype(np.int64) % _TILE
    y0 = y0.astype(np.int64) % _TILE
    x1, y1 = (x0 + 1) % _TILE, (y0 + 1) % _TILE
    nz = scene.noise
    val = (nz[y0, x0] * (1 - fx) + nz[y0, x1] * fx) * (1 - fy) + (
      nz[y1, x0] * (1 - fx) + nz[y1, x1] * fx
    ) * fy
    signal += amp * (val - 0.5)
    total += amp
  mix = np.clip(0.5 + signal / np.maximum(total, 1e-6) * 1.6, 0.0, 1.0)[:, None]
  # Far away, where every octave has faded, the surface tends to the mean of its colours.
  return scene.colours[ids, 0] * (1 - mix) + scene.colours[ids, 1] * mix


def _shade(scene, points, normals):
  """Lambertian shading [N] from the point lights plus ambient light."""
  light = np.full(len(points), 0.3)
  for x, y, z, intensity in scene.lights:
    to_l = np.array([x, y, z]) - points
    dist2 = (to_l * to_l).sum(-1)
    cos = (normals * to_l).sum(-1) / np.sqrt(dist2)
    light += intensity * np.maximum(cos, 0.0) / (1.0 + 0.12 * dist2)
  return light


def render_scene(
  scene: "Scene", height: int, width: int, translation: Sequence[float] = (0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
  """Ray casts the scene from `scene.camera + translation`.

  Returns:
    (rgb [H, W, 3] float32 in [0, 1], depth [H, W] float32 metres).
  """
  d = geometry.erp_grid_np(height, width)[2].reshape(-1, 3).astype(np.float32)  # a copy
  origin = (scene.camera + np.asarray(translation, np.float64)).astype(np.float32)
  t, ids, normals = _intersect(scene, origin, d)
  points = origin + t[:, None] * d
  footprint = t * np.pi / height
  albedo = _texture(scene, points, normals, ids, footprint)
  rgb = np.clip(albedo * _shade(scene, points, normals)[:, None], 0.0, 1.0)
  return (
    rgb.reshape(height, width, 3).astype(np.float32),
    t.reshape(height, width).astype(np.float32),
  )


class SyntheticScenes:
  """Random-access procedural panoramas (a grain data source: `__len__`, `__getitem__`).

  Example i is scene (seed, start + i). Each example is a dict of numpy arrays:
    rgb [H, W, 3] float32, depth [H, W] float32 metres, mask [H, W] bool,
    and with `translations` (metres, [M, 3]) also
    views [M, H, W, 3], view_depths [M, H, W], translations [M, 3].
  """

  def __init__(
    self,
    *,
    seed: int = 0,
    height: int = 256,
    width: int = 512,
    start: int = 0,
    length: int = 1000,
    translations: Sequence[Sequence[float]] | np.ndarray = (),
    doorway_probability: float = 0.5,
  ):
    if width != 2 * height:
      raise ValueError(f"height, width: need W == 2H, got {height}x{width}")
    if length < 1 or start < 0:
      raise ValueError(f"start, length: need start >= 0 and length >= 1, got {start}, {length}")
    self.seed, self.height, self.width = seed, height, width
    self.start, self.length = start, length
    self.translations = np.asarray(translations, np.float32).reshape(-1, 3)
    self.doorway_probability = doorway_probability

  def __len__(self):
    return self.length

  def __getitem__(self, index):
    index = int(index)
    if not 0 <= index < self.length:
      raise IndexError(f"index {index} out of range for {self.length} synthetic scenes")
    scene = make_scene(self.seed, self.start + index, doorway_probability=self.doorway_probability)
    rgb, depth = render_scene(scene, self.height, self.width)
    out = {"rgb": rgb, "depth": depth, "mask": depth > 0}
    if len(self.translations):
      views = [render_scene(scene, self.height, self.width, t) for t in self.translations]
      out["views"] = np.stack([v[0] for v in views])
      out["view_depths"] = np.stack([v[1] for v in views])
      out["translations"] = self.translations.copy()
    return out

  def __repr__(self):
    return (
      f"SyntheticScenes(seed={self.seed}, {self.height}x{self.width}, "
      f"indices [{self.start}, {self.start + self.length}), "
      f"{len(self.translations)} extra views)"
    )
