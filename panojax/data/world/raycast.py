"""The embedded world's scenes and their exact ERP ray caster (numpy).

A `Scene` is a room (an axis-aligned box, or a round room: a vertical cylinder between floor
and ceiling) holding solid yaw-rotated boxes, vertical cylinders and spheres. Each surface has
a texture family (`materials.py`) mixing its two albedos, and the scene's lights are point
lights (optionally coloured, optionally spot cones), directional lights and an ambient term
(optionally a sky-to-ground hemisphere). Shading is Lambertian without shadows: view
independent, so every view of a scene is photometrically consistent. `render_scene` casts one
ray per pixel from `camera + R(yaw) t` with rays `R(yaw) d`: the same scene seen through any
translation t (camera frame) gives exact multi-view ground truth, and the depth is the
distance along each ray.
"""

import dataclasses
from collections.abc import Sequence

import numpy as np

from panojax import geometry
from panojax.data.world import materials

_EPS = 1e-4


@dataclasses.dataclass(frozen=True)
class Scene:
  """A procedural room. Lengths in metres, world frame axes as the camera's at yaw 0 (y up)."""

  room_lo: np.ndarray  # [3]
  room_hi: np.ndarray  # [3]
  camera: np.ndarray  # [3] reference camera centre
  boxes: np.ndarray  # [K, 7]: centre xyz, half sizes xyz, yaw
  cylinders: np.ndarray  # [K, 5]: cx, cz, radius, y0, y1
  spheres: np.ndarray  # [K, 4]: centre xyz, radius
  colours: np.ndarray  # [S, 2, 3] two albedos per surface
  tex: np.ndarray  # [S, 4]: lattice spacing (m), u offset, v offset, angle
  lights: np.ndarray  # [L, 4]: position xyz, intensity
  noise: np.ndarray  # [TILE, TILE] value-noise lattice
  family: np.ndarray | None = None  # [S] texture family (materials.FAMILIES); None: all noise
  light_colours: np.ndarray | None = None  # [L, 3]; None: white
  spots: np.ndarray | None = None  # [L, 4]: unit axis from the light, cos of the half angle
  suns: np.ndarray | None = None  # [D, 7]: unit direction to the light, intensity, colour
  ambient: np.ndarray | None = None  # [2, 3]: ground and sky colours; None: 0.3 grey
  yaw: float = 0.0  # the camera's rotation about y (radians)
  round_room: np.ndarray | None = None  # [3]: cx, cz, radius: walls of a vertical cylinder

  @property
  def num_surfaces(self) -> int:
    return len(self.colours)


def _room_exit(scene, origin, dx, dy, dz):
  """Distance [N] to the room's inside faces."""
  t = np.full(dx.shape, np.inf, np.float32)
  axes = (1,) if scene.round_room is not None else (0, 1, 2)
  for k, comp in zip(axes, [(dx, dy, dz)[k] for k in axes], strict=True):
    lo = (scene.room_lo[k] - origin[k]) / comp
    hi = (scene.room_hi[k] - origin[k]) / comp
    t = np.minimum(t, np.maximum(lo, hi))
  if scene.round_room is not None:  # the far root of the wall's cylinder (we are inside it)
    cx, cz, r = scene.round_room
    ox, oz = origin[0] - cx, origin[2] - cz
    a = dx * dx + dz * dz
    b = 2 * (ox * dx + oz * dz)
    c = ox * ox + oz * oz - r * r
    t_wall = (-b + np.sqrt(np.maximum(b * b - 4 * a * c, 0))) / (2 * a)
    t = np.minimum(t, np.where(a > 1e-12, t_wall, np.inf))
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


def _room_normals(scene, p):
  """(inward normals [n, 3], face ids [n]) of points on the room's faces: 0-5 are x lo, x hi,
  y lo (floor), y hi (ceiling), z lo, z hi; a round room's wall is face 0."""
  if scene.round_room is not None:
    cx, cz, r = scene.round_room
    floor = np.abs(p[:, 1] - scene.room_lo[1]) < 1e-3
    ceiling = ~floor & (np.abs(p[:, 1] - scene.room_hi[1]) < 1e-3)
    radial = np.stack([cx - p[:, 0], np.zeros(len(p)), cz - p[:, 2]], -1) / r
    n = np.where(floor[:, None], [0.0, 1.0, 0.0], np.where(ceiling[:, None], [0, -1.0, 0], radial))
    return n.astype(np.float32), np.where(floor, 2, np.where(ceiling, 3, 0))
  dist = np.stack([np.abs(p - scene.room_lo), np.abs(p - scene.room_hi)], -1)  # [n, 3, 2]
  flat = dist.reshape(len(p), 6).argmin(axis=1)
  axis, is_hi = flat // 2, flat % 2
  face_n = np.zeros((len(p), 3), np.float32)
  face_n[np.arange(len(p)), axis] = np.where(is_hi == 1, -1.0, 1.0)
  return face_n, axis * 2 + is_hi


def intersect(scene: Scene, origin: np.ndarray, d: np.ndarray) -> tuple:
  """Nearest hit of rays `origin + t d` (d [N, 3] unit, world frame): (t [N], surface id [N],
  normal [N, 3]). Surface ids: 0-5 the room's faces, then boxes, cylinders, spheres in order.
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
  normals[room], ids[room] = _room_normals(scene, points[room])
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


def _grey_shade(scene, points, normals):
  """Lambertian shading [N] from white point lights plus a grey ambient of 0.3."""
  light = np.full(len(points), 0.3)
  for x, y, z, intensity in scene.lights:
    to_l = np.array([x, y, z]) - points
    dist2 = (to_l * to_l).sum(-1)
    cos = (normals * to_l).sum(-1) / np.sqrt(dist2)
    light += intensity * np.maximum(cos, 0.0) / (1.0 + 0.12 * dist2)
  return light


def _shade(scene, points, normals):
  """Lambertian shading [N, 3]: coloured point (and spot) lights, directional lights and an
  ambient hemisphere (ground colour facing down, sky colour facing up)."""
  if scene.ambient is None:
    light = np.full((len(points), 3), 0.3)
  else:
    up = 0.5 + 0.5 * normals[:, 1:2]
    light = scene.ambient[0] * (1 - up) + scene.ambient[1] * up
  colours = np.ones((len(scene.lights), 3)) if scene.light_colours is None else scene.light_colours
  for i, (x, y, z, intensity) in enumerate(scene.lights):
    to_l = np.array([x, y, z]) - points
    dist2 = (to_l * to_l).sum(-1)
    cos = (normals * to_l).sum(-1) / np.sqrt(dist2)
    power = intensity * np.maximum(cos, 0.0) / (1.0 + 0.12 * dist2)
    if scene.spots is not None and scene.spots[i, 3] > -1:  # a cone, soft at its edge
      along = -(to_l @ scene.spots[i, :3]) / np.sqrt(dist2)
      power *= np.clip((along - scene.spots[i, 3]) / 0.08, 0.0, 1.0)
    light += power[:, None] * colours[i]
  for sun in () if scene.suns is None else scene.suns:
    light += sun[3] * np.maximum(normals @ sun[:3], 0.0)[:, None] * sun[4:7]
  return light


def render_scene(
  scene: Scene, height: int, width: int, translation: Sequence[float] = (0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
  """Ray casts the scene from `scene.camera + R(yaw) translation` (translation in the camera's
  frame, metres).

  Returns:
    (rgb [H, W, 3] float32 in [0, 1], depth [H, W] float32 metres).
  """
  d = geometry.erp_grid_np(height, width)[2].reshape(-1, 3).astype(np.float32)  # a copy
  t_cam = np.asarray(translation, np.float64)
  if scene.yaw:
    rot = _yaw_matrix(scene.yaw)
    d, t_cam = (d @ rot.T.astype(np.float32)).astype(np.float32), rot @ t_cam
  origin = (scene.camera + t_cam).astype(np.float32)
  t, ids, normals = intersect(scene, origin, d)
  points = origin + t[:, None] * d
  footprint = t * np.pi / height
  albedo = materials.albedo(scene, points, normals, ids, footprint)
  plain = scene.light_colours is None and scene.ambient is None and scene.suns is None
  shading = (
    _grey_shade(scene, points, normals)[:, None] if plain else _shade(scene, points, normals)
  )
  rgb = np.clip(albedo * shading, 0.0, 1.0)
  return (
    rgb.reshape(height, width, 3).astype(np.float32),
    t.reshape(height, width).astype(np.float32),
  )


def _yaw_matrix(yaw):
  c, s = np.cos(yaw), np.sin(yaw)
  return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def clearance(scene: Scene, point: np.ndarray) -> float:
  """The distance (metres) from `point` to the nearest surface, negative inside a solid or
  outside the room: where a camera can stand."""
  p = np.asarray(point, np.float64)
  if scene.round_room is not None:
    cx, cz, r = scene.round_room
    room = min(r - np.hypot(p[0] - cx, p[2] - cz), p[1] - scene.room_lo[1], scene.room_hi[1] - p[1])
  else:
    room = float(np.min(np.minimum(p - scene.room_lo, scene.room_hi - p)))
  out = [room]
  for b in scene.boxes:
    c, s = np.cos(b[6]), np.sin(b[6])
    rel = p - b[:3]
    local = np.array([c * rel[0] - s * rel[2], rel[1], s * rel[0] + c * rel[2]])
    q = np.abs(local) - b[3:6]
    out.append(np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0.0))
  for cx, cz, r, y0, y1 in scene.cylinders:
    q = np.array([np.hypot(p[0] - cx, p[2] - cz) - r, max(y0 - p[1], p[1] - y1)])
    out.append(np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0.0))
  for x, y, z, r in scene.spheres:
    out.append(np.linalg.norm(p - (x, y, z)) - r)
  return float(min(out))
