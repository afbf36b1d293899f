"""Depth-image-based rendering by forward splatting with a soft z-buffer (docs/design.md, 2).

Each source pixel is lifted to 3D with its depth, moved into the novel camera at `translation`,
projected to continuous ERP coordinates and splatted bilinearly into its four neighbours
(columns wrap at the seam, rows never wrap over a pole) with `jax.ops.segment_sum`. A splat of
distance r' in the novel view has weight w_bilinear * exp(-r' / tau); the output is the weighted
mean. For numerical range the exponent is taken relative to the nearest splat that reaches each
target pixel (stop-gradient): this cancels exactly in the weighted mean, and unlike a global
offset it cannot underflow for small tau. The mask is 1 where a pixel received at least
`min_weight` of bilinear splat mass (a fronto-parallel surface delivers about 1), 0 in the holes.
"""

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from panojax import geometry, validate


def render_view(
  image: ArrayLike,
  depth: ArrayLike,
  translation: ArrayLike,
  *,
  tau: float = 0.1,
  min_weight: float = 0.25,
) -> tuple[jax.Array, jax.Array]:
  """Renders the panorama seen from a camera moved by `translation`.

  Args:
    image: [H, W, C] float, source colours (or features).
    depth: [H, W] metres; 0 (or less) = invalid, splats nothing.
    translation: [3] metres, the novel camera centre relative to the source camera.
    tau: soft z-buffer temperature in metres (smaller = harder occlusion).
    min_weight: bilinear splat mass below which a target pixel is a hole.
  Returns:
    (image [H, W, C], mask [H, W] float32: 1 = valid, 0 = hole). Holes are 0 in the image.
  """
  validate.check_image(image)
  validate.check_rank(depth, "depth", 2)
  validate.check_same_hw(image, depth, "image", "depth")
  validate.check_translation(translation)
  validate.check_positive(tau, "tau")
  validate.check_positive(min_weight, "min_weight")  # 0 would make every hole a valid pixel
  h, w, c = image.shape
  valid = depth > 0
  points = geometry.erp_rays(h, w) * jnp.where(valid, depth, 1.0)[..., None]
  rows, cols, radius = geometry.points_to_pixel(points - translation, h, w)
  # One value of each coordinate for both its floor and its fraction: XLA may otherwise
  # recompute `rows` in two fusions whose rounding differs (jaxlib 0.11+ at O0 did), and at a
  # pixel centre floor and fraction then disagree by a whole pixel.
  rows, cols = jax.lax.optimization_barrier((rows, cols))
  r0 = jnp.floor(rows)
  c0 = jnp.floor(cols)
  fr, fc = rows - r0, cols - c0
  r0, c0 = r0.astype(jnp.int32), c0.astype(jnp.int32)
  # Four taps per source pixel: [4, H, W].
  tap_rows = jnp.stack([r0, r0, r0 + 1, r0 + 1])
  tap_cols = jnp.stack([c0, c0 + 1, c0, c0 + 1]) % w
  tap_w = jnp.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc])
  inside = (tap_rows >= 0) & (tap_rows < h) & valid[None]
  tap_w = jnp.where(inside, tap_w, 0.0)
  target = (jnp.clip(tap_rows, 0, h - 1) * w + tap_cols).reshape(-1)
  tap_w = tap_w.reshape(-1)
  tap_r = jnp.broadcast_to(radius, (4, h, w)).reshape(-1)
  live = tap_w > 0

  nearest = jax.ops.segment_min(jnp.where(live, tap_r, jnp.inf), target, num_segments=h * w)
  nearest = jax.lax.stop_gradient(jnp.where(jnp.isfinite(nearest), nearest, 0.0))
  z_w = tap_w * jnp.exp(-jnp.where(live, tap_r - nearest[target], 0.0) / tau)
  colours = jnp.broadcast_to(image.reshape(1, h * w, c), (4, h * w, c)).reshape(-1, c)
  payload = jnp.concatenate([colours * z_w[:, None], z_w[:, None], tap_w[:, None]], axis=1)
  payload = jax.lax.optimization_barrier(payload)
  acc = jax.ops.segment_sum(payload, target, num_segments=h * w).reshape(h, w, c + 2)
  z_total, splat_mass = acc[..., c], acc[..., c + 1]
  mask = (splat_mass >= min_weight).astype(jnp.float32)
  out = acc[..., :c] / jnp.where(z_total > 0, z_total, 1.0)[..., None]
  return out * mask[..., None], mask


def render_views(
  image: ArrayLike,
  depth: ArrayLike,
  translations: ArrayLike,
  *,
  tau: float = 0.1,
  min_weight: float = 0.25,
) -> tuple[jax.Array, jax.Array]:
  """`render_view` for M translations [M, 3] -> (images [M, H, W, C], masks [M, H, W])."""
  translations = jnp.asarray(translations, jnp.float32)
  if translations.ndim != 2 or translations.shape[-1] != 3:
    raise ValueError(f"translations: expected [M, 3], got {tuple(translations.shape)}")
  # An unrolled loop, not vmap or lax.map: on CPU a batched scatter, or one inside a loop, ran
  # about twice as slow as M scatters in sequence (bin/bench.py).
  views = [render_view(image, depth, t, tau=tau, min_weight=min_weight) for t in translations]
  return jnp.stack([v[0] for v in views]), jnp.stack([v[1] for v in views])


def vertical_translations(baselines: ArrayLike) -> jax.Array:
  """[M] vertical baselines (metres, + = up) -> [M, 3] translations."""
  b = jnp.asarray(baselines, jnp.float32)
  return jnp.stack([jnp.zeros_like(b), b, jnp.zeros_like(b)], axis=-1)
