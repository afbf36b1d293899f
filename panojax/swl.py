"""The Spherical Warping Layer: hypothesis planes, cascade windows, warps and the cost volume.

Planes are ordered far to near (inverse depth increasing), as paper eq. 1 indexes them.
Warps resample a *source* view, whose camera sits at `baseline` relative to the reference
camera, onto the reference pixels for each hypothesised depth (docs/design.md, section 2):
  linear (paper eq. 3): source row = i + cos(lat) b / d * H / pi,    column unchanged;
  exact:                the reference point P = d r seen from the source camera at angles(P - t);
  disparity (the paper's "no SWL" ablation, plain PSMNet): row = i + b / d * H / pi for every lat.
"""

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from panojax import geometry, ops, sampling, validate

PLANE_MODES = ("inverse", "uniform", "random")
WARP_MODES = ("linear", "exact", "disparity")


def hypothesis_planes(
  d_min: float,
  d_max: float,
  num: int,
  mode: str = "inverse",
  *,
  key: jax.Array | None = None,
  noise: float = 0.25,
) -> jax.Array:
  """Depth hypotheses [num], far (d_max) to near (d_min).

  Args:
    d_min, d_max: metres, 0 < d_min < d_max.
    num: number of planes D >= 2.
    mode: "inverse" (paper eq. 1, uniform in 1/d), "uniform" (uniform in d), or "random"
      (the appendix ablation: inverse-uniform planes perturbed by Gaussian noise of `noise`
      plane spacings; the two end planes stay, interior noise is clipped to +-0.45 spacing, so
      the planes remain strictly ordered). "random" needs a PRNG `key`.
  """
  if not 0 < d_min < d_max:
    raise ValueError(f"d_min, d_max: need 0 < d_min < d_max, got {d_min}, {d_max}")
  if int(num) < 2:
    raise ValueError(f"num: need at least 2 planes, got {num}")
  if mode not in PLANE_MODES:
    raise ValueError(f"mode: expected one of {PLANE_MODES}, got {mode!r}")
  t = jnp.arange(num, dtype=jnp.float32) / (num - 1)
  if mode == "uniform":
    return d_max + (d_min - d_max) * t
  lo, hi = 1.0 / d_max, 1.0 / d_min
  inv = lo + (hi - lo) * t
  if mode == "random":
    if key is None:
      raise ValueError("key: mode='random' needs a jax.random key")
    spacing = (hi - lo) / (num - 1)
    jitter = jnp.clip(noise * jax.random.normal(key, (num,)), -0.45, 0.45) * spacing
    inv = inv + jitter.at[0].set(0.0).at[-1].set(0.0)
  return 1.0 / inv


def cascade_planes(
  prev_depth: ArrayLike, num: int, interval: float, d_min: float, d_max: float
) -> jax.Array:
  """Per-pixel planes of a cascade level around the previous level's depth (appendix eq.).

  The window is [1/d~ - num * interval / 2, 1/d~ + num * interval / 2] in inverse depth, clipped
  to [1/d_max, 1/d_min], with `num` planes evenly spread over it. The previous depth is first
  clipped into [d_min, d_max], so the window always contains it.

  Args:
    prev_depth: [H, W] metres, the previous level's prediction (callers stop its gradient).
    num: planes D_l >= 2.
    interval: inverse-depth spacing v_l (1/m) that sets the window's half-width.
    d_min, d_max: metres.
  Returns:
    [num, H, W] depths, far to near per pixel.
  """
  if int(num) < 2:
    raise ValueError(f"num: need at least 2 planes, got {num}")
  lo_bound, hi_bound = 1.0 / d_max, 1.0 / d_min
  centre = jnp.clip(1.0 / jnp.maximum(prev_depth, 1e-6), lo_bound, hi_bound)
  half = num * interval / 2
  lo = jnp.maximum(centre - half, lo_bound)
  hi = jnp.minimum(centre + half, hi_bound)
  t = (jnp.arange(num, dtype=jnp.float32) / (num - 1))[:, None, None]
  return 1.0 / (lo + (hi - lo) * t)


def _inverse(depth):
  """1/d with invalid (<= 0) depth mapped to 0, i.e. no displacement."""
  safe = jnp.where(depth > 0, depth, 1.0)
  return jnp.where(depth > 0, 1.0 / safe, 0.0)


def _vertical_source_rows(depth, baseline, mode, lat, rows, h):
  """Source rows for a vertical baseline (scalar metres).

  `depth`, the latitudes `lat` and the reference `rows` broadcast against each other; `h` is
  the map height.
  """
  if mode == "exact":
    lat_src = geometry.atan2(depth * jnp.sin(lat) - baseline, depth * jnp.cos(lat))
    exact = (jnp.pi / 2 - lat_src) * h / jnp.pi - 0.5
    return jnp.where(depth > 0, exact, rows)
  inv = _inverse(depth)
  scale = jnp.cos(lat) if mode == "linear" else 1.0
  return rows + scale * baseline * inv * h / jnp.pi


def spherical_warp(
  source: ArrayLike,
  depth: ArrayLike,
  baseline: ArrayLike,
  *,
  mode: str = "linear",
  poles: str = "clamp",
) -> jax.Array:
  """Resamples a source view (camera at `baseline`) onto the reference pixels.

  Args:
    source: [H, W, C] source-view image or features.
    depth: [..., H, W] metres; one map, or a stack of hypothesis planes. Depth 0 = no shift.
    baseline: metres. A scalar is a vertical baseline (source camera that far above the
      reference). A 3-vector translation is allowed with mode="exact" (horizontal, oblique).
    mode: "linear" (paper eq. 3), "exact" (atan2 of the moved point) or "disparity"
      (latitude-independent shift: the paper's PSMNet baseline without the SWL).
    poles: "clamp" or "zeros" for rows beyond the poles.
  Returns:
    [..., H, W, C].
  """
  validate.check_image(source, "source")
  validate.check_depth(depth, "depth", allow_stack=True)
  validate.check_same_hw(source, depth, "source", "depth")
  if mode not in WARP_MODES:
    raise ValueError(f"mode: expected one of {WARP_MODES}, got {mode!r}")
  baseline = jnp.asarray(baseline, jnp.float32)
  if baseline.ndim == 0:
    h = depth.shape[-2]
    lat = geometry.erp_grid(h, depth.shape[-1])[0]
    rows = _vertical_source_rows(
      depth, baseline, mode, lat, jnp.arange(h, dtype=jnp.float32)[:, None], h
    )
    return sampling.sample_rows(source, rows, poles=poles)
  if baseline.shape != (3,):
    raise ValueError(f"baseline: expected a scalar or a 3-vector, got shape {baseline.shape}")
  if mode != "exact":
    raise ValueError(f"baseline: a 3-vector translation needs mode='exact', got mode={mode!r}")
  h, w = depth.shape[-2:]
  points = geometry.erp_rays(h, w) * depth[..., None] - baseline
  i, j, _ = geometry.points_to_pixel(points, h, w)
  grid_i, grid_j = jnp.meshgrid(
    jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij"
  )
  valid = depth > 0
  return sampling.sample_bilinear(
    source, jnp.where(valid, i, grid_i), jnp.where(valid, j, grid_j), poles=poles
  )


def variance_cost_volume(
  ref: ArrayLike,
  sources: ArrayLike,
  baselines: ArrayLike,
  planes: ArrayLike,
  *,
  mode: str = "linear",
) -> jax.Array:
  """MVSNet variance over the reference and M warped source views.

  Args:
    ref: [H, W, C] reference features.
    sources: [M, H, W, C] source-view features.
    baselines: [M] vertical baselines (metres) or [M, 3] translations (mode="exact").
    planes: [D] depths shared by every pixel, or [D, H, W] per-pixel depths.
    mode: warp mode, see `spherical_warp`.
  Returns:
    [D, H, W, C] variance across the M + 1 views at each plane.
  """
  validate.check_image(ref, "ref")
  validate.check_rank(sources, "sources", 4)
  if sources.shape[1:] != ref.shape:
    raise ValueError(
      f"sources: expected [M, {', '.join(map(str, ref.shape))}], got {tuple(sources.shape)}"
    )
  baselines = jnp.asarray(baselines, jnp.float32)
  if baselines.shape[:1] != sources.shape[:1] or baselines.ndim not in (1, 2):
    raise ValueError(
      f"baselines: expected [M] or [M, 3] with M={sources.shape[0]}, got {tuple(baselines.shape)}"
    )
  h, w = ref.shape[:2]
  planes = jnp.asarray(planes, jnp.float32)
  if planes.ndim not in (1, 3) or (planes.ndim == 3 and planes.shape[1:] != (h, w)):
    raise ValueError(f"planes: expected [D] or [D, {h}, {w}], got {tuple(planes.shape)}")
  if mode not in WARP_MODES:
    raise ValueError(f"mode: expected one of {WARP_MODES}, got {mode!r}")
  shared = planes.ndim == 1 and baselines.ndim == 1
  if not shared and planes.ndim == 1:
    planes = jnp.broadcast_to(planes[:, None, None], (planes.shape[0], h, w))
  total = jnp.broadcast_to(ref, (planes.shape[0],) + ref.shape)
  total_sq = total * total
  lat_rows = geometry.erp_grid(h, w)[0][:, 0][None]  # [1, H]
  row_index = jnp.arange(h, dtype=jnp.float32)[None]
  for m in range(sources.shape[0]):
    if shared:
      # Planes shared by every pixel and a vertical baseline: the shift depends on (plane, row)
      # only, so whole rows are blended (same values as the per-pixel warp, much faster).
      rows = _vertical_source_rows(planes[:, None], baselines[m], mode, lat_rows, row_index, h)
      warped = sampling.sample_whole_rows(sources[m], rows)
    else:
      warped = spherical_warp(sources[m], planes, baselines[m], mode=mode)
    total = total + warped
    total_sq = total_sq + warped * warped
  n = sources.shape[0] + 1
  mean = total / n
  return total_sq / n - mean * mean


def _shifted_exp(cost_logits):
  """exp(logits - max over planes), the max held constant (as jax.nn.softmax does)."""
  peak = jax.lax.stop_gradient(ops.reduce_leading(jnp.maximum, cost_logits))
  return jnp.exp(cost_logits - peak)


def peak_probability(cost_logits: ArrayLike) -> jax.Array:
  """[H, W]: the largest plane probability of [D, H, W] logits (the softmax's max)."""
  return 1.0 / ops.reduce_leading(jnp.add, _shifted_exp(cost_logits))


def regress_depth(cost_logits: ArrayLike, planes: ArrayLike) -> jax.Array:
  """Softmax expectation in inverse depth (paper eq. 4), returned as depth.

  Args:
    cost_logits: [D, H, W]; larger = more likely.
    planes: [D] or [D, H, W] depths (metres).
  Returns:
    [H, W] depth in metres: sum(e) / sum(e / planes) with e = exp(logits - max), the
    reciprocal of the softmax-weighted inverse depth.
  """
  planes = jnp.asarray(planes, jnp.float32)
  if planes.ndim == 1:
    planes = planes[:, None, None]
  e = _shifted_exp(cost_logits)
  return ops.reduce_leading(jnp.add, e) / ops.reduce_leading(jnp.add, e / planes)
