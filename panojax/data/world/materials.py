"""Texture families: how a surface mixes its two albedos, as a function of the 3D point only
(so every view sees the same surface), faded to the colours' mean where the pattern is finer
than the pixel footprint (so renders do not alias).

Families: NOISE (value noise, 4 octaves), STRIPES (planks: a value per plank, grain along it),
TILES (checkers, with grout), GRADIENT (a smooth ramp), FLAT (one colour), and two that only
the held-out transfer world uses: CELLS (Voronoi) and RINGS (concentric bands). A surface's
`tex` row is (spacing in metres, u offset, v offset, angle).
"""

import numpy as np

TILE = 256  # the value-noise lattice's size
NOISE, STRIPES, TILES, GRADIENT, FLAT, CELLS, RINGS = range(7)
FAMILIES = ("noise", "stripes", "tiles", "gradient", "flat", "cells", "rings")
TRAINING = (NOISE, STRIPES, TILES, GRADIENT, FLAT)  # what the training world samples
HELD_OUT = (CELLS, RINGS)  # the transfer world's own


def _lattice(noise, x, y):
  """The lattice's value at integer coordinates (wrapped)."""
  return noise[y.astype(np.int64) % TILE, x.astype(np.int64) % TILE]


def _value_noise(noise, x, y):
  x0, y0 = np.floor(x), np.floor(y)
  fx, fy = x - x0, y - y0
  fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
  x0 = x0.astype(np.int64) % TILE
  y0 = y0.astype(np.int64) % TILE
  x1, y1 = (x0 + 1) % TILE, (y0 + 1) % TILE
  return (noise[y0, x0] * (1 - fx) + noise[y0, x1] * fx) * (1 - fy) + (
    noise[y1, x0] * (1 - fx) + noise[y1, x1] * fx
  ) * fy


def _noise_mix(noise, u, v, spacing, off_u, off_v, footprint):
  signal = np.zeros(len(u))
  total = np.zeros(len(u))
  for octave in range(4):
    s = spacing * 2.0 ** (2 - octave)  # lattice spacing, coarse to fine
    fade = np.clip(s / footprint - 1.0, 0.0, 1.0)
    amp = 0.8**octave * fade
    x = u / s + off_u + 37 * octave
    y = v / s + off_v + 91 * octave
    signal += amp * (_value_noise(noise, x, y) - 0.5)
    total += amp
  return np.clip(0.5 + signal / np.maximum(total, 1e-6) * 1.6, 0.0, 1.0)


def _pattern_mix(family, noise, u, v, s, off_u, off_v):
  """The unfaded mix in [0, 1] of the periodic families at planar coordinates (u, v)."""
  if family == STRIPES:
    plank = np.floor(u / s + off_u)
    grain = _value_noise(noise, plank * 7.0 + u / s, v / (0.15 * s) + off_v)
    return np.clip(0.8 * _lattice(noise, plank, np.full_like(plank, off_v)) + 0.25 * grain, 0, 1)
  if family == TILES:
    x, y = u / s + off_u, v / s + off_v
    parity = (np.floor(x) + np.floor(y)) % 2
    fx, fy = x - np.floor(x), y - np.floor(y)
    grout = (np.minimum(fx, 1 - fx) < 0.04) | (np.minimum(fy, 1 - fy) < 0.04)
    return np.where(grout, 0.5, 0.15 + 0.7 * parity)
  if family == GRADIENT:
    return np.clip(0.5 + 0.5 * np.sin(v / (8.0 * s) + off_u), 0, 1)
  if family == CELLS:  # the nearest of the jittered lattice points of the 3 x 3 neighbourhood
    x, y = u / s + off_u, v / s + off_v
    best, value = np.full(len(u), np.inf), np.zeros(len(u))
    for ix in (-1, 0, 1):
      for iy in (-1, 0, 1):
        cx, cy = np.floor(x) + ix, np.floor(y) + iy
        px = cx + _lattice(noise, cx, cy)
        py = cy + _lattice(noise, cx + 101, cy + 57)
        dist = (px - x) ** 2 + (py - y) ** 2
        closer = dist < best
        best = np.where(closer, dist, best)
        value = np.where(closer, _lattice(noise, cx + 13, cy + 29), value)
    return np.where(best > 0.2, value * 0.6, value)
  if family == RINGS:
    r = np.hypot(u - off_u * s, v - off_v * s) / s
    return 0.5 + 0.5 * np.sin(2 * np.pi * r + 2.0 * _value_noise(noise, u / s, v / s))
  raise ValueError(f"texture family {family}: not a periodic family")


def albedo(scene, points, normals, ids, footprint) -> np.ndarray:
  """Albedo [N, 3] of hit points: each surface's two colours mixed by its family's pattern."""
  spacing, off_u, off_v, angle = (scene.tex[ids, k] for k in range(4))
  # Planar coordinates on the plane most facing the normal (consistent across views: they are
  # a function of the 3D point only).
  major = np.argmax(np.abs(normals), axis=1)
  u = np.where(major == 0, points[:, 2], points[:, 0])
  v = np.where(major == 1, points[:, 2], points[:, 1])
  cu, su = np.cos(angle), np.sin(angle)
  u, v = cu * u - su * v, su * u + cu * v
  mix = _noise_mix(scene.noise, u, v, spacing, off_u, off_v, footprint)
  if scene.family is not None:
    family = scene.family[ids]
    mix = np.where(family == FLAT, 0.0, mix)
    for f in (STRIPES, TILES, GRADIENT, CELLS, RINGS):
      sel = family == f
      if sel.any():
        pattern = _pattern_mix(f, scene.noise, u[sel], v[sel], spacing[sel], off_u[sel], off_v[sel])
        scale = 8.0 if f == GRADIENT else 1.0  # a ramp is resolved at any distance
        fade = np.clip(scale * spacing[sel] / (2 * footprint[sel]) - 1.0, 0.0, 1.0)
        mix[sel] = 0.5 + (pattern - 0.5) * fade
  mix = mix[:, None]
  # Far away, where every octave has faded, the surface tends to the mean of its colours.
  return scene.colours[ids, 0] * (1 - mix) + scene.colours[ids, 1] * mix
