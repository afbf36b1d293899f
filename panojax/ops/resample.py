"""Resampling feature maps on the sphere: bilinear upsampling that wraps at the seam, and
average pooling over whole windows."""

import jax

from panojax.ops.conv import pad_erp


def upsample_bilinear(x: jax.Array, height: int, width: int) -> jax.Array:
  """Upsamples [B, H, W, C] by an integer factor with half-pixel centres, wrapping in longitude
  (so the seam columns interpolate with their true neighbours)."""
  b, h, w, c = x.shape
  if (h, w) == (height, width):
    return x
  if width % w or height % h or width // w != height // h:
    raise ValueError(f"upsample_bilinear: {h}x{w} -> {height}x{width} is not an integer x-factor")
  xp = pad_erp(x, 0, 1)
  pad_out = width // w
  y = jax.image.resize(xp, (b, height, width + 2 * pad_out, c), "linear")
  return y[:, :, pad_out : pad_out + width]


def avg_pool(x: jax.Array, kh: int, kw: int) -> jax.Array:
  """Average pooling of [B, H, W, C] over non-overlapping kh x kw windows (VALID, stride = the
  window): [B, H // kh, W // kw, C], as a reshape and a mean. (The same pool as
  `lax.reduce_window` has a far slower gradient: a window sum over a dilated cotangent.)"""
  if x.ndim != 4 or not (1 <= kh <= x.shape[1] and 1 <= kw <= x.shape[2]):
    raise ValueError(
      f"avg_pool: expected x [B, H, W, C] and a window of 1..H x 1..W, got x "
      f"{x.shape}, window {kh}x{kw}"
    )
  b, h, w, c = x.shape
  oh, ow = h // kh, w // kw
  return x[:, : oh * kh, : ow * kw].reshape(b, oh, kh, ow, kw, c).mean(axis=(2, 4))
