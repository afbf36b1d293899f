"""Today's embedded world ("basic"): one rectangular room, boxes, cylinders and spheres.

A scene is a room (floor, ceiling, four walls) with furniture-like boxes (yaw-rotated),
cylinders and spheres, and sometimes an interior wall with a doorway (for occlusions). Every
surface has its own multi-scale value-noise texture and is lit by a few white point lights.
The committed ablation results train on it; `varied.py` is the broader world.
"""

import numpy as np

from panojax.data.world.materials import TILE as _TILE
from panojax.data.world.raycast import Scene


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
