"""Composite objects of the varied world, built from the ray caster's primitives.

A `Parts` collects solid boxes [cx, cy, cz, hx, hy, hz, yaw], vertical cylinders
[cx, cz, r, y0, y1] and spheres [x, y, z, r], each with a material index. Every builder takes a
floor position (x, z), a yaw (radians; its local x is the object's width, local z its depth,
the back at +z) and its sizes from the random generator, and adds the object's parts.
"""

import dataclasses

import numpy as np


@dataclasses.dataclass
class Parts:
  boxes: list = dataclasses.field(default_factory=list)
  cylinders: list = dataclasses.field(default_factory=list)
  spheres: list = dataclasses.field(default_factory=list)
  box_mats: list = dataclasses.field(default_factory=list)
  cylinder_mats: list = dataclasses.field(default_factory=list)
  sphere_mats: list = dataclasses.field(default_factory=list)

  def box(self, centre, half, yaw, mat):
    self.boxes.append([*centre, *half, yaw])
    self.box_mats.append(mat)

  def cylinder(self, x, z, r, y0, y1, mat):
    self.cylinders.append([x, z, r, y0, y1])
    self.cylinder_mats.append(mat)

  def sphere(self, centre, r, mat):
    self.spheres.append([*centre, r])
    self.sphere_mats.append(mat)


def _at(x, z, yaw, lx, lz):
  """The world (x, z) of the local offset (lx, lz) of an object at (x, z) turned by `yaw`
  (the ray caster's box rotation)."""
  c, s = np.cos(yaw), np.sin(yaw)
  return x + c * lx + s * lz, z - s * lx + c * lz


def _legs(parts, x, z, yaw, w, d, h, thin, round_legs, mat):
  for sx in (-1, 1):
    for sz in (-1, 1):
      lx, lz = _at(x, z, yaw, sx * (w / 2 - thin), sz * (d / 2 - thin))
      if round_legs:
        parts.cylinder(lx, lz, thin, 0.0, h, mat)
      else:
        parts.box((lx, h / 2, lz), (thin, h / 2, thin), yaw, mat)


def table(parts, rng, x, z, yaw, mats):
  w, d, h = rng.uniform(0.6, 1.8), rng.uniform(0.5, 1.0), rng.uniform(0.45, 0.8)
  top = rng.uniform(0.015, 0.04)
  parts.box((x, h - top, z), (w / 2, top, d / 2), yaw, mats[0])
  _legs(parts, x, z, yaw, w, d, h - 2 * top, rng.uniform(0.02, 0.04), rng.uniform() < 0.5, mats[1])
  return h


def chair(parts, rng, x, z, yaw, mats):
  w, h = rng.uniform(0.38, 0.5), rng.uniform(0.42, 0.48)
  parts.box((x, h, z), (w / 2, 0.025, w / 2), yaw, mats[0])
  _legs(parts, x, z, yaw, w, w, h, 0.02, rng.uniform() < 0.5, mats[1])
  bx, bz = _at(x, z, yaw, 0.0, w / 2 - 0.02)
  back = rng.uniform(0.3, 0.5)
  parts.box((bx, h + back / 2, bz), (w / 2, back / 2, 0.02), yaw, mats[0])


def shelf(parts, rng, x, z, yaw, mats):
  w, d, h = rng.uniform(0.6, 1.6), rng.uniform(0.25, 0.45), rng.uniform(0.8, 2.2)
  t = 0.02
  for sx in (-1, 1):
    px, pz = _at(x, z, yaw, sx * (w / 2 - t), 0.0)
    parts.box((px, h / 2, pz), (t, h / 2, d / 2), yaw, mats[0])
  bx, bz = _at(x, z, yaw, 0.0, d / 2 - t / 2)
  parts.box((bx, h / 2, bz), (w / 2, h / 2, t / 2), yaw, mats[1])
  for y in np.linspace(0.05, h - t, int(rng.integers(3, 6))):
    parts.box((x, y, z), (w / 2, t, d / 2), yaw, mats[0])
    for _ in range(int(rng.integers(0, 4))):  # things on the board
      size = rng.uniform(0.04, 0.12)
      cx, cz = _at(x, z, yaw, rng.uniform(-w / 2 + 0.1, w / 2 - 0.1), rng.uniform(-0.05, 0.05))
      parts.box((cx, y + t + size, cz), (size * 0.6, size, size * 0.8), yaw, mats[2])


def bed(parts, rng, x, z, yaw, mats):
  w, d, h = rng.uniform(0.9, 1.9), rng.uniform(1.9, 2.2), rng.uniform(0.35, 0.6)
  parts.box((x, h / 2, z), (w / 2, h / 2, d / 2), yaw, mats[0])
  hx, hz = _at(x, z, yaw, 0.0, d / 2 + 0.03)
  head = rng.uniform(0.8, 1.3)
  parts.box((hx, head / 2, hz), (w / 2 + 0.03, head / 2, 0.04), yaw, mats[1])
  px, pz = _at(x, z, yaw, 0.0, d / 2 - 0.3)
  parts.box((px, h + 0.06, pz), (w / 2 - 0.1, 0.06, 0.2), yaw, mats[2])


def sofa(parts, rng, x, z, yaw, mats):
  w, d, h = rng.uniform(1.2, 2.4), rng.uniform(0.75, 1.0), rng.uniform(0.35, 0.5)
  parts.box((x, h / 2, z), (w / 2, h / 2, d / 2), yaw, mats[0])
  bx, bz = _at(x, z, yaw, 0.0, d / 2 - 0.1)
  back = rng.uniform(0.35, 0.5)
  parts.box((bx, h + back / 2, bz), (w / 2, back / 2, 0.1), yaw, mats[0])
  for sx in (-1, 1):
    ax, az = _at(x, z, yaw, sx * (w / 2 - 0.08), 0.0)
    parts.box((ax, (h + 0.2) / 2, az), (0.08, (h + 0.2) / 2, d / 2), yaw, mats[1])


def cabinet(parts, rng, x, z, yaw, mats):
  w, d, h = rng.uniform(0.4, 1.4), rng.uniform(0.35, 0.6), rng.uniform(0.5, 1.9)
  parts.box((x, h / 2, z), (w / 2, h / 2, d / 2), yaw, mats[0])
  fx, fz = _at(x, z, yaw, 0.0, -d / 2 - 0.01)  # a door panel on its front
  parts.box((fx, h / 2, fz), (w / 2 - 0.04, h / 2 - 0.04, 0.012), yaw, mats[1])


def lamp(parts, rng, x, z, yaw, mats):
  h = rng.uniform(1.2, 1.8)
  parts.cylinder(x, z, rng.uniform(0.12, 0.2), 0.0, 0.03, mats[1])
  parts.cylinder(x, z, rng.uniform(0.01, 0.02), 0.0, h, mats[1])
  if rng.uniform() < 0.5:
    parts.sphere((x, h + 0.12, z), rng.uniform(0.1, 0.2), mats[0])
  else:
    parts.cylinder(x, z, rng.uniform(0.12, 0.22), h - 0.1, h + 0.15, mats[0])
  return h


def pole(parts, rng, x, z, yaw, mats, ceiling):
  parts.cylinder(x, z, rng.uniform(0.015, 0.07), 0.0, ceiling, mats[0])


def clutter(parts, rng, x, z, yaw, mats, floor=0.0):
  """A few small things on the floor (or on a top at height `floor`)."""
  for _ in range(int(rng.integers(1, 4))):
    px, pz = x + rng.uniform(-0.3, 0.3), z + rng.uniform(-0.3, 0.3)
    size = rng.uniform(0.04, 0.2)
    kind = rng.integers(3)
    mat = mats[int(rng.integers(len(mats)))]
    if kind == 0:
      parts.box((px, floor + size, pz), (size, size, size * rng.uniform(0.5, 1.5)), yaw, mat)
    elif kind == 1:
      parts.cylinder(px, pz, size * 0.6, floor, floor + 2.5 * size, mat)
    else:
      parts.sphere((px, floor + size, pz), size, mat)


FLOOR_OBJECTS = {
  "table": table,
  "chair": chair,
  "shelf": shelf,
  "bed": bed,
  "sofa": sofa,
  "cabinet": cabinet,
  "lamp": lamp,
}
AGAINST_WALLS = ("shelf", "bed", "sofa", "cabinet")  # placed with their backs to a wall
