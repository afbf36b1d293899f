"""Differentiable bilinear sampling of ERP maps, wrapping at the seam, never over the poles.

Positions are continuous pixel coordinates with the centre of pixel (i, j) at (i, j).
Columns wrap modulo W (the image is a sphere). Rows outside [0, H - 1] are either clamped to the
edge row ("clamp") or read as zeros ("zeros"). Everything is gathers on a flattened map, so
gradients flow to the values and, through the interpolation weights, to the positions.
"""

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from panojax import validate

POLE_MODES = ("clamp", "zeros")


def _row_taps(rows, height, poles):
  """Two row indices, their weights and validity for linear interpolation along rows."""
  if poles not in POLE_MODES:
    raise ValueError(f"poles: expected one of {POLE_MODES}, got {poles!r}")
  r0 = jnp.floor(rows)
  fr = rows - r0
  r0 = r0.astype(jnp.int32)
  r1 = r0 + 1
  w0, w1 = 1.0 - fr, fr
  if poles == "zeros":
    w0 = jnp.where((r0 >= 0) & (r0 < height), w0, 0.0)
    w1 = jnp.where((r1 >= 0) & (r1 < height), w1, 0.0)
  return jnp.clip(r0, 0, height - 1), jnp.clip(r1, 0, height - 1), w0, w1


def sample_bilinear(
  image: ArrayLike, rows: ArrayLike, cols: ArrayLike, *, poles: str = "clamp"
) -> jax.Array:
  """Samples `image` at continuous (rows, cols).

  Args:
    image: [H, W, C].
    rows, cols: [...] continuous pixel coordinates (broadcastable to one shape).
    poles: "clamp" (edge rows repeat) or "zeros" (outside rows read 0).
  Returns:
    [..., C].
  """
  h, w, c = image.shape
  rows, cols = jnp.broadcast_arrays(validate.as_float(rows), validate.as_float(cols))
  r0, r1, wr0, wr1 = _row_taps(rows, h, poles)
  c0f = jnp.floor(cols)
  fc = cols - c0f
  c0 = c0f.astype(jnp.int32) % w
  c1 = (c0 + 1) % w
  flat = image.reshape(h * w, c)

  def tap(r, col):
    return jnp.take(flat, r * w + col, axis=0, mode="clip")

  top = tap(r0, c0) * (1.0 - fc)[..., None] + tap(r0, c1) * fc[..., None]
  bottom = tap(r1, c0) * (1.0 - fc)[..., None] + tap(r1, c1) * fc[..., None]
  return top * wr0[..., None] + bottom * wr1[..., None]


def sample_rows(image: ArrayLike, rows: ArrayLike, *, poles: str = "clamp") -> jax.Array:
  """Samples each column of `image` at its own continuous rows (no horizontal displacement).

  This is the vertical-baseline warp: half the taps of `sample_bilinear`.

  Args:
    image: [H, W, C].
    rows: [..., H, W] source row for every (stack entry, reference pixel); column j reads column j.
  Returns:
    [..., H, W, C].
  """
  h, w, c = image.shape
  rows = validate.as_float(rows)
  r0, r1, wr0, wr1 = _row_taps(rows, h, poles)
  col = jnp.arange(w, dtype=jnp.int32)
  flat = image.reshape(h * w, c)
  a = jnp.take(flat, r0 * w + col, axis=0, mode="clip")
  b = jnp.take(flat, r1 * w + col, axis=0, mode="clip")
  return a * wr0[..., None] + b * wr1[..., None]


def sample_whole_rows(image: ArrayLike, rows: ArrayLike, *, poles: str = "clamp") -> jax.Array:
  """Samples whole image rows at continuous positions shared by every column.

  The vertical warp at depth planes shared by all pixels: the source row depends on the
  reference row and the plane only, so each output row is a blend of two whole input rows (a
  gather of contiguous rows, whose gradient is a scatter of whole rows: both fast on CPU).

  Args:
    image: [H, W, C].
    rows: [..., H] source row for each (stack entry, reference row).
  Returns:
    [..., H, W, C].
  """
  h = image.shape[0]
  rows = validate.as_float(rows)
  r0, r1, wr0, wr1 = _row_taps(rows, h, poles)
  a = jnp.take(image, r0, axis=0, mode="clip")
  b = jnp.take(image, r1, axis=0, mode="clip")
  return a * wr0[..., None, None] + b * wr1[..., None, None]
