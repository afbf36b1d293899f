"""The varied world: the broad embedded world that models are trained on.

Layouts: rectangular rooms (2.5-9 m a side, 2.2-3.6 m high), L-shaped rooms, two rooms joined
by a doorway or a wide opening, and corridors. Objects: furniture (tables, chairs, shelves with
things on them, beds, sofas, cabinets, lamps), thin poles, frames on the walls and clutter,
against walls or free-standing. Materials: the five training texture families
(`materials.TRAINING`) over wide albedo and contrast ranges. Lights: coloured point lights, a
directional light at times, and a tinted ambient. The camera stands anywhere in the free space
at 0.8-1.9 m (at times near a wall or furniture), at any yaw.
"""

import numpy as np

from panojax.data.world import furniture, materials
from panojax.data.world.raycast import Scene, clearance

LAYOUTS = ("room", "l_shape", "two_rooms", "corridor")
# Where the camera may stand: this far from any surface (0.6 m, or this near at times) at its
# height and at the heights of the vertical baselines a stereo example renders (-0.24 to +0.4 m).
CAMERA_CLEARANCE = 0.25
CAMERA_OFFSETS = (-0.24, 0.0, 0.24, 0.4)


def _layout(rng, parts, wall_mat):
  """(room lo [3], room hi [3]) of a layout, its solid walls added to `parts`."""
  kind = LAYOUTS[int(rng.choice(4, p=[0.35, 0.2, 0.3, 0.15]))]
  if kind == "corridor":
    size = np.array([rng.uniform(1.2, 2.2), rng.uniform(2.3, 3.0), rng.uniform(5.0, 12.0)])
    if rng.uniform() < 0.5:
      size = size[[2, 1, 0]]
  else:
    low = 4.0 if kind != "room" else 2.5
    size = np.array([rng.uniform(low, 9.0), rng.uniform(2.2, 3.6), rng.uniform(low, 9.0)])
  lo = np.array([-size[0] / 2, 0.0, -size[2] / 2])
  hi = lo + size
  if kind == "l_shape":  # a solid block fills one corner, floor to ceiling
    fx, fz = rng.uniform(0.35, 0.6, 2) * size[[0, 2]]
    sx, sz = rng.choice([-1, 1], 2)
    cx = sx * (size[0] / 2 - fx / 2 + 0.05)
    cz = sz * (size[2] / 2 - fz / 2 + 0.05)
    parts.box((cx, size[1] / 2, cz), (fx / 2 + 0.05, size[1] / 2, fz / 2 + 0.05), 0.0, wall_mat)
  if kind == "two_rooms":  # an inner wall across the longer side, with a door or an opening
    axis = 0 if size[0] >= size[2] else 2
    other = 2 - axis
    pos = rng.uniform(lo[axis] + 1.2, hi[axis] - 1.2)
    t = rng.uniform(0.05, 0.15)
    opening = rng.uniform() < 0.4
    gap = rng.uniform(1.5, 0.7 * size[other]) if opening else rng.uniform(0.8, 1.4)
    top = hi[1] if opening else rng.uniform(1.9, 2.2)
    c = rng.uniform(lo[other] + 0.3 + gap / 2, hi[other] - 0.3 - gap / 2)
    segments = [(lo[other], c - gap / 2, 0.0, hi[1]), (c + gap / 2, hi[other], 0.0, hi[1])]
    if not opening:
      segments.append((c - gap / 2, c + gap / 2, top, hi[1]))
    for a, b, y0, y1 in segments:
      centre, half = np.zeros(3), np.zeros(3)
      centre[axis], half[axis] = pos, t
      centre[other], half[other] = (a + b) / 2, (b - a) / 2
      centre[1], half[1] = (y0 + y1) / 2, (y1 - y0) / 2
      parts.box(centre, half, 0.0, wall_mat)
  return lo, hi


def _against_wall(rng, lo, hi, depth):
  """(x, z, yaw) of an object whose back is on a random wall of the room's box."""
  wall = int(rng.integers(4))
  yaw = (0.0, np.pi, -np.pi / 2, np.pi / 2)[wall]  # its back (+z local) towards that wall
  if wall < 2:
    x = rng.uniform(lo[0] + 0.6, hi[0] - 0.6)
    z = hi[2] - depth if wall == 0 else lo[2] + depth
  else:
    z = rng.uniform(lo[2] + 0.6, hi[2] - 0.6)
    x = lo[0] + depth if wall == 2 else hi[0] - depth
  return x, z, yaw


def _objects(rng, parts, lo, hi, num_mats):
  area = (hi[0] - lo[0]) * (hi[2] - lo[2])
  names = list(furniture.FLOOR_OBJECTS)
  pick = lambda k: [int(m) for m in rng.integers(6, num_mats, k)]  # noqa: E731
  for _ in range(int(rng.integers(2, 4 + area // 6))):
    name = names[int(rng.integers(len(names)))]
    if name in furniture.AGAINST_WALLS and rng.uniform() < 0.75:
      x, z, yaw = _against_wall(rng, lo, hi, rng.uniform(0.35, 1.1))
    else:
      x, z = rng.uniform(lo[0] + 0.4, hi[0] - 0.4), rng.uniform(lo[2] + 0.4, hi[2] - 0.4)
      yaw = rng.uniform(0, 2 * np.pi)
    top = furniture.FLOOR_OBJECTS[name](parts, rng, x, z, yaw, pick(3))
    if name == "table" and rng.uniform() < 0.6:
      furniture.clutter(parts, rng, x, z, yaw, pick(2), floor=top)
  for _ in range(int(rng.integers(0, 3))):
    furniture.pole(
      parts, rng, rng.uniform(lo[0], hi[0]), rng.uniform(lo[2], hi[2]), 0.0, pick(1), hi[1]
    )
  for _ in range(int(rng.integers(0, 4))):
    furniture.clutter(
      parts, rng, rng.uniform(lo[0], hi[0]), rng.uniform(lo[2], hi[2]), rng.uniform(0, 6), pick(2)
    )
  for _ in range(int(rng.integers(0, 4))):  # frames on the walls: a panel and its border
    x, z, yaw = _against_wall(rng, lo, hi, 0.02)
    w, h, y = rng.uniform(0.3, 1.4), rng.uniform(0.3, 1.0), rng.uniform(1.0, 1.9)
    mats = pick(2)
    parts.box((x, y, z), (w / 2, h / 2, 0.015), yaw, mats[0])
    for lx, hx, hy in ((0.0, w / 2 + 0.03, 0.03), (0.0, w / 2 + 0.03, -0.03)):
      fx, fz = furniture._at(x, z, yaw, lx, -0.01)
      parts.box((fx, y + np.sign(hy) * h / 2, fz), (hx, abs(hy), 0.02), yaw, mats[1])


def _materials(rng, num):
  """(colours [num, 2, 3], tex [num, 4], family [num]) of `num` random materials."""
  family = rng.choice(materials.TRAINING, num, p=[0.3, 0.2, 0.2, 0.1, 0.2])
  hue = rng.uniform(0.0, 1.0, (num, 3))
  albedo = rng.uniform(0.15, 0.95, (num, 1))
  base = np.clip(albedo * (0.35 + 0.65 * hue), 0.02, 1.0)
  contrast = rng.uniform(0.15, 0.95, (num, 1))
  other = np.where(
    rng.uniform(size=(num, 1)) < 0.3,
    np.clip(rng.uniform(0.05, 0.95, (num, 3)), 0.02, 1.0),
    np.clip(base * (1 - contrast) + rng.uniform(-0.05, 0.05, (num, 3)), 0.02, 1.0),
  )
  spacing = np.exp(rng.uniform(np.log(0.02), np.log(0.5), num))  # fine detail to large
  tex = np.stack(
    [spacing, *rng.uniform(0, materials.TILE, (2, num)), rng.uniform(0, np.pi, num)], 1
  )
  return np.stack([base, other], 1), tex, family


def _lights(rng, lo, hi):
  n = int(rng.integers(1, 5))
  warm_to_cool = rng.uniform(0, 1, (n, 1))
  colours = (1 - warm_to_cool) * np.array([1.0, 0.82, 0.62]) + warm_to_cool * np.array(
    [0.78, 0.88, 1.0]
  )
  colours = np.clip(colours * rng.uniform(0.85, 1.15, (n, 3)), 0.3, 1.2)
  lights = np.stack(
    [
      rng.uniform(lo[0] + 0.2, hi[0] - 0.2, n),
      rng.uniform(hi[1] * 0.5, hi[1] - 0.1, n),
      rng.uniform(lo[2] + 0.2, hi[2] - 0.2, n),
      rng.uniform(0.3, 1.4, n),
    ],
    1,
  )
  suns = np.zeros((0, 7))
  if rng.uniform() < 0.5:
    direction = rng.normal(size=3)
    direction[1] = abs(direction[1]) + 0.3
    direction /= np.linalg.norm(direction)
    suns = np.array([[*direction, rng.uniform(0.15, 0.7), *rng.uniform(0.7, 1.0, 3)]])
  ambient = np.repeat(rng.uniform(0.05, 0.45) * rng.uniform(0.8, 1.0, (1, 3)), 2, axis=0)
  return lights, colours, suns, ambient


def make_scene(seed: int, index: int) -> Scene:
  """The varied world's scene of (seed, index)."""
  rng = np.random.default_rng([int(seed), int(index), 2])
  parts = furniture.Parts()
  num_mats = 6 + int(rng.integers(6, 14))  # the room's six faces, then the objects' palette
  walls = rng.uniform() < 0.7  # one paint for the four walls
  lo, hi = _layout(rng, parts, 0)
  _objects(rng, parts, lo, hi, num_mats)
  colours, tex, family = _materials(rng, num_mats)
  if walls:
    for k in (1, 4, 5):
      colours[k], tex[k], family[k] = colours[0], tex[0], family[0]
  boxes = np.array(parts.boxes, np.float64).reshape(-1, 7)
  cylinders = np.array(parts.cylinders, np.float64).reshape(-1, 5)
  spheres = np.array(parts.spheres, np.float64).reshape(-1, 4)
  # A surface per room face, then one per primitive, in the ray caster's order.
  mats = np.array(list(range(6)) + parts.box_mats + parts.cylinder_mats + parts.sphere_mats)
  lights, light_colours, suns, ambient = _lights(rng, lo, hi)
  noise = rng.uniform(0.0, 1.0, (materials.TILE, materials.TILE)).astype(np.float32)
  scene = Scene(
    lo,
    hi,
    np.zeros(3),
    boxes,
    cylinders,
    spheres,
    colours[mats],
    tex[mats],
    lights,
    noise,
    family=family[mats],
    light_colours=light_colours,
    suns=suns,
    ambient=ambient,
    yaw=float(rng.uniform(0, 2 * np.pi)),
  )
  best, best_clear = None, -np.inf
  need = CAMERA_CLEARANCE if rng.uniform() < 0.3 else 0.6  # at times near a wall or furniture
  for _ in range(400):  # the camera: anywhere with room around it
    c = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(0.8, 1.9), rng.uniform(lo[2], hi[2])])
    clear = min(clearance(scene, c + (0.0, dy, 0.0)) for dy in CAMERA_OFFSETS)
    if clear > best_clear:
      best, best_clear = c, clear
    if clear >= need:
      break
  return Scene(**{**scene.__dict__, "camera": best})
