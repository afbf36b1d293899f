"""The transfer world: a held-out family of scenes, for evaluation only (the `transfer` split).

It shares no sampling code with the training worlds (`basic.py`, `varied.py`) and samples what
they never do: round rooms, pillared halls and rooms with a raised platform and steps; stools
and stacks of balls; the CELLS and RINGS texture families; spot lights and a sky-to-ground
ambient hemisphere. Only the ray caster and its primitives are shared: a transfer score
measures what a model learned of geometry, not of one generator's habits.
"""

import numpy as np

from panojax.data.world import materials
from panojax.data.world.raycast import Scene, clearance

KINDS = ("round", "hall", "platform")


def _shell(rng, kind):
  """(lo, hi, round_room or None, solid boxes, cylinders) of a layout."""
  boxes, cylinders = [], []
  if kind == "round":
    r, h = rng.uniform(2.0, 4.5), rng.uniform(2.4, 3.4)
    return np.array([-r, 0.0, -r]), np.array([r, h, r]), np.array([0.0, 0.0, r]), boxes, cylinders
  size = np.array([rng.uniform(5.0, 10.0), rng.uniform(2.6, 4.0), rng.uniform(5.0, 10.0)])
  lo, hi = np.array([-size[0] / 2, 0.0, -size[2] / 2]), None
  hi = lo + size
  if kind == "hall":  # a regular grid of pillars
    n = int(rng.integers(2, 4))
    radius = rng.uniform(0.12, 0.3)
    for gx in np.linspace(lo[0], hi[0], n + 2)[1:-1]:
      for gz in np.linspace(lo[2], hi[2], n + 2)[1:-1]:
        cylinders.append([gx, gz, radius, 0.0, hi[1]])
  else:  # a raised platform along one side, reached by steps
    depth, rise = rng.uniform(1.2, 2.5), rng.uniform(0.3, 0.7)
    boxes.append([hi[0] - depth / 2, rise / 2, 0.0, depth / 2, rise / 2, size[2] / 2, 0.0])
    steps = int(rng.integers(2, 5))
    for k in range(steps):
      y = rise * (k + 1) / (steps + 1)
      x = hi[0] - depth - 0.3 * (steps - k) + 0.15
      boxes.append([x, y / 2, 0.0, 0.15, y / 2, rng.uniform(0.6, 1.2), 0.0])
  return lo, hi, None, boxes, cylinders


def _free_point(rng, lo, hi, round_room):
  if round_room is not None:
    a, d = rng.uniform(0, 2 * np.pi), round_room[2] * np.sqrt(rng.uniform(0, 0.8))
    return d * np.cos(a), d * np.sin(a)
  return rng.uniform(lo[0] + 0.3, hi[0] - 0.3), rng.uniform(lo[2] + 0.3, hi[2] - 0.3)


def make_scene(seed: int, index: int) -> Scene:
  """The transfer world's scene of (seed, index)."""
  rng = np.random.default_rng([int(seed), int(index), 7])
  kind = KINDS[int(rng.integers(3))]
  lo, hi, round_room, boxes, cylinders = _shell(rng, kind)
  spheres = []
  for _ in range(int(rng.integers(2, 6))):  # stools
    x, z = _free_point(rng, lo, hi, round_room)
    cylinders.append([x, z, rng.uniform(0.15, 0.35), 0.0, rng.uniform(0.35, 0.8)])
  for _ in range(int(rng.integers(1, 4))):  # stacks of balls on a plinth
    x, z = _free_point(rng, lo, hi, round_room)
    y = rng.uniform(0.3, 1.0)
    cylinders.append([x, z, 0.12, 0.0, y])
    for _ in range(int(rng.integers(1, 4))):
      r = rng.uniform(0.1, 0.25)
      spheres.append([x, y + r, z, r])
      y += 2 * r
  boxes = np.array(boxes, np.float64).reshape(-1, 7)
  cylinders = np.array(cylinders, np.float64).reshape(-1, 5)
  spheres = np.array(spheres, np.float64).reshape(-1, 4)
  n = 6 + len(boxes) + len(cylinders) + len(spheres)
  family = rng.choice(materials.HELD_OUT, n)
  base = rng.uniform(0.1, 0.9, (n, 3))
  colours = np.stack([base, np.clip(base[::-1] * rng.uniform(0.3, 1.0, (n, 1)), 0.02, 1)], 1)
  tex = np.stack(
    [rng.uniform(0.15, 0.8, n), *rng.uniform(-2, 2, (2, n)), rng.uniform(0, np.pi, n)], 1
  )
  k = int(rng.integers(2, 5))  # spot lights under the ceiling, aimed down and outwards
  lights = np.zeros((k, 4))
  spots = np.zeros((k, 4))
  for i in range(k):
    x, z = _free_point(rng, lo, hi, round_room)
    lights[i] = [x, hi[1] - 0.05, z, rng.uniform(1.0, 2.5)]
    axis = np.array([rng.normal(0, 0.4), -1.0, rng.normal(0, 0.4)])
    spots[i] = [*axis / np.linalg.norm(axis), rng.uniform(0.45, 0.85)]
  light_colours = rng.uniform(0.6, 1.0, (k, 3))
  sky, ground = rng.uniform(0.25, 0.5, 3), rng.uniform(0.03, 0.15, 3)
  scene = Scene(
    lo,
    hi,
    np.zeros(3),
    boxes,
    cylinders,
    spheres,
    colours,
    tex,
    lights,
    rng.uniform(0.0, 1.0, (materials.TILE, materials.TILE)).astype(np.float32),
    family=family,
    light_colours=light_colours,
    spots=spots,
    ambient=np.stack([ground, sky]),
    yaw=float(rng.uniform(0, 2 * np.pi)),
    round_room=round_room,
  )
  for _ in range(300):
    x, z = _free_point(rng, lo, hi, round_room)
    camera = np.array([x, rng.uniform(1.0, 1.7), z])
    if clearance(scene, camera) > 0.4 and clearance(scene, camera + (0, 0.4, 0)) > 0.2:
      break
  return Scene(**{**scene.__dict__, "camera": camera})
