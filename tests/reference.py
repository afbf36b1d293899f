"""Independent float64 numpy references, written from the formulas of docs/design.md (not the code)."""

import numpy as np


def pixel_to_angles(i, j, h, w):
  return np.pi / 2 - np.pi * (np.asarray(i, np.float64) + 0.5) / h, 2 * np.pi * (
    np.asarray(j, np.float64) + 0.5
  ) / w - np.pi


def rays(lat, lon):
  return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)


def grid(h, w):
  i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  return pixel_to_angles(i, j, h, w)


def bilinear(image, rows, cols, poles="clamp"):
  """Loop-free but plainly written bilinear interpolation with seam wrap."""
  image = np.asarray(image, np.float64)
  h, w, _ = image.shape
  rows, cols = np.broadcast_arrays(np.asarray(rows, np.float64), np.asarray(cols, np.float64))
  out = np.zeros(rows.shape + image.shape[-1:])
  r0, c0 = np.floor(rows).astype(int), np.floor(cols).astype(int)
  for dr in (0, 1):
    for dc in (0, 1):
      r, c = r0 + dr, c0 + dc
      wgt = (1 - np.abs(rows - r)) * (1 - np.abs(cols - c))
      if poles == "zeros":
        wgt = np.where((r >= 0) & (r < h), wgt, 0.0)
      out += wgt[..., None] * image[np.clip(r, 0, h - 1), c % w]
  return out


def warp_rows_linear(h, w, depth, b):
  lat, _ = grid(h, w)
  return np.arange(h)[:, None] + np.cos(lat) * b / depth * h / np.pi


def warp_exact(h, w, depth, t):
  """Source (row, col) of each reference pixel for depth [..., H, W] and translation t [3]."""
  lat, lon = grid(h, w)
  p = rays(lat, lon) * np.asarray(depth, np.float64)[..., None] - np.asarray(t, np.float64)
  lat2 = np.arctan2(p[..., 1], np.hypot(p[..., 0], p[..., 2]))
  lon2 = np.arctan2(p[..., 0], p[..., 2])
  return (np.pi / 2 - lat2) * h / np.pi - 0.5, (lon2 + np.pi) * w / (2 * np.pi) - 0.5
