"""The multi-view spherical stereo network (paper section 4.2 and appendix): PSMNet features
with SPP, shared over the M + 1 views; per cascade level an SWL cost volume (variance over the
views), PSMNet's stacked 3D hourglass and softmax regression in inverse depth.

Levels run coarse to fine at 1/4, 1/2 and full resolution (an FPN-style upsampling path gives
the finer features); `first_scale=2` starts them at 1/2 instead (a one-level cascade at the
two-level one's output resolution, the control of the paper's level ablation). Level 1 sweeps
`planes[0]` hypothesis planes over [d_min, d_max]; level l > 1 re-centres `planes[l-1]`
per-pixel planes on the previous level's (upsampled, stop-gradient) depth with
`swl.cascade_planes`, at an inverse-depth interval of `interval_ratio[l-2]` times level 1's
plane spacing.

`level1="prior"` (a panojax option, not the paper's) treats a given depth map -- in PanoDepth
the coarse network's -- as level 0 of the cascade: level 1's planes are re-centred on it
(stop-gradient) at `prior_interval_ratio` times the sweep's spacing, later levels on the
estimate before them, and each level's output is that estimate plus the upsampled
inverse-depth correction the level found. The prior's full resolution survives; the final
cost convolutions start at zero, so the untrained net (flat logits) returns the prior exactly.
"""

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from panojax import ops, swl
from panojax.models import aggregation, features

LEVEL1_MODES = ("sweep", "prior")


class SphericalStereo(nnx.Module):
  """Reference + M source views -> per-level depths at full resolution.

  Call with images [B, H, W, 3], sources [B, M, H, W, 3] and the sources' baselines: [M]
  vertical (metres, + = up) or [M, 3] translations (needs warp="exact"); with
  `level1="prior"` also `prior` [B, H, W], metres. The networks compute in the images' dtype
  (float32 or bfloat16), the cost volumes and the regression in float32; depths are float32.

  Args (the paper's values are in configs/models.py):
    width, blocks: PSMNet's first width (its layers use 1x, 2x, 4x) and BasicBlocks per layer.
    feature_channels, volume_channels, hourglasses: per resolution (1/4, 1/2, full), the cost
      volume's features, the 3D aggregation's width and its stacked hourglasses.
    first_scale: level 1's resolution, 1/4 (4, paper) or 1/2 (2).
    spp_scales: SPP pooling windows (pixels of the 1/4-resolution map).
    planes: D_l per level (1 to 3 levels from 1/4, 1 or 2 from 1/2; each divisible by 4).
    interval_ratio: level l > 1's inverse-depth interval over level 1's plane spacing.
    d_min, d_max: metres, the sweep's range.
    plane_mode, plane_seed: level 1's planes ("inverse", "uniform" or "random").
    level1, prior_interval_ratio: "sweep" (paper) or "prior" (see the module docstring).
    warp: "linear" (paper), "exact" or "disparity" (`swl.spherical_warp`).
  """

  def __init__(
    self,
    *,
    width: int,
    blocks: Sequence[int],
    feature_channels: Sequence[int],
    spp_scales: Sequence[int],
    volume_channels: Sequence[int],
    hourglasses: Sequence[int],
    planes: Sequence[int],
    interval_ratio: Sequence[float],
    d_min: float,
    d_max: float,
    plane_mode: str,
    plane_seed: int,
    level1: str,
    prior_interval_ratio: float,
    warp: str,
    first_scale: int,
    rngs: nnx.Rngs,
  ):
    self.planes = tuple(int(d) for d in planes)
    self.num_levels = len(self.planes)
    if first_scale not in (4, 2):
      raise ValueError(f"first_scale: level 1 at 1/4 (4) or 1/2 (2), got {first_scale!r}")
    self.skipped = {4: 0, 2: 1}[first_scale]  # resolutions coarser than level 1's
    if not 1 <= self.num_levels <= 3 - self.skipped:
      raise ValueError(
        f"planes: 1 to {3 - self.skipped} cascade levels from 1/{first_scale} resolution, "
        f"got {self.planes}"
      )
    if warp not in swl.WARP_MODES:
      raise ValueError(f"warp: expected one of {swl.WARP_MODES}, got {warp!r}")
    if level1 not in LEVEL1_MODES:
      raise ValueError(f"level1: expected one of {LEVEL1_MODES}, got {level1!r}")
    for d in self.planes:
      if d % 4:
        raise ValueError(f"planes: each D_l must be divisible by 4 (hourglass), got {d}")
    self.use_prior = level1 == "prior"
    self.interval_ratio = tuple(float(r) for r in interval_ratio)
    self.prior_interval_ratio = float(prior_interval_ratio)
    self.warp = warp
    self.d_min, self.d_max = float(d_min), float(d_max)
    self.features = features.FeatureExtractor(
      width=width,
      blocks=blocks,
      spp_scales=spp_scales,
      feature_channels=feature_channels,
      num_levels=self.skipped + self.num_levels,
      rngs=rngs,
    )
    # With the prior, zero final cost convolutions: flat logits, so the untrained net returns
    # the prior and the corrections grow from there (their gradients are not zero).
    self.aggregations = nnx.List(
      [
        aggregation.Aggregation(
          feature_channels[r],
          volume_channels[r],
          hourglasses[r],
          zero_heads=self.use_prior,
          rngs=rngs,
        )
        for r in range(self.skipped, self.skipped + self.num_levels)
      ]
    )
    key = jax.random.key(plane_seed)
    self.level1_planes = nnx.Variable(
      swl.hypothesis_planes(self.d_min, self.d_max, self.planes[0], plane_mode, key=key)
    )

  def __call__(
    self,
    images: jax.Array,
    sources: jax.Array,
    baselines: jax.Array,
    prior: jax.Array | None = None,
  ) -> dict[str, Any]:
    b, h, w, _ = images.shape
    m = sources.shape[1]
    baselines = self._check_inputs(images, sources, baselines, prior)
    views = jnp.concatenate([images[:, None], sources], 1).reshape(-1, h, w, 3)
    feats = self.features(views)[self.skipped :]
    spacing = (1 / self.d_min - 1 / self.d_max) / (self.planes[0] - 1)
    estimate = None  # with the prior: the inverse depth so far, full resolution
    if self.use_prior:
      spacing *= self.prior_interval_ratio
      estimate = 1.0 / jax.lax.stop_gradient(jnp.clip(prior, self.d_min, self.d_max))
    levels, intermediates, prev, last = [], [], None, None
    for l in range(self.num_levels):
      f = feats[l].reshape((b, m + 1) + feats[l].shape[1:])
      planes = self._planes(l, f.shape[2:4], (h, w), spacing, prev, estimate)
      logits, depths = self._match(l, f, baselines, planes)
      prev, last = depths[-1], logits[-1]
      if self.use_prior:
        full = self._corrected(depths, planes, estimate, h, w)
        estimate = jax.lax.stop_gradient(1.0 / full[-1])
      else:
        full = [ops.upsample_bilinear(d[..., None], h, w)[..., 0] for d in depths]
      levels.append(full[-1])
      intermediates.append(full)
    peak = jax.vmap(swl.peak_probability)(last)
    confidence = ops.upsample_bilinear(peak[..., None], h, w)[..., 0]
    return {"levels": levels, "intermediates": intermediates, "confidence": confidence}

  def _check_inputs(self, images, sources, baselines, prior):
    """The baselines as float32, once every input's shape is checked."""
    b, h, w, _ = images.shape
    m = sources.shape[1]
    if h % 16 or w != 2 * h:
      raise ValueError(f"images: stereo needs W == 2H with H divisible by 16, got {h}x{w}")
    if sources.shape != (b, m, h, w, 3):
      raise ValueError(f"sources: expected [{b}, M, {h}, {w}, 3], got {sources.shape}")
    baselines = jnp.asarray(baselines, jnp.float32)
    if baselines.shape not in ((m,), (m, 3)):
      raise ValueError(f"baselines: expected [{m}] or [{m}, 3], got {baselines.shape}")
    if baselines.ndim == 2 and self.warp != "exact":
      raise ValueError(f"baselines: 3-vector translations need warp='exact', got {self.warp!r}")
    if self.use_prior and (prior is None or prior.shape != (b, h, w)):
      raise ValueError(
        f"prior: level1='prior' needs a depth map [{b}, {h}, {w}], got "
        f"{None if prior is None else prior.shape}"
      )
    return baselines

  def _planes(self, l, level_size, size, spacing, prev, estimate):
    """Level l's depth planes: the full sweep [D] (level 1 without the prior), or per-pixel
    windows [B, D, fh, fw] around the previous level's depth or the prior's estimate."""
    (fh, fw), (h, w) = level_size, size
    if l == 0 and estimate is None:
      return self.level1_planes[...]
    if estimate is not None:  # centred on the estimate so far (its block mean, inverse depth)
      b = estimate.shape[0]
      centre = 1.0 / estimate.reshape(b, fh, h // fh, fw, w // fw).mean(axis=(2, 4))
    else:
      centre = ops.upsample_bilinear(jax.lax.stop_gradient(prev)[..., None], fh, fw)[..., 0]
    interval = spacing * (self.interval_ratio[l - 1] if l else 1.0)
    return jax.vmap(
      lambda p, n=self.planes[l], iv=interval: swl.cascade_planes(p, n, iv, self.d_min, self.d_max)
    )(centre)

  def _match(self, l, f, baselines, planes):
    """(logits, depths) of level l, each a list over its hourglasses: the variance cost volume
    of features f [B, M + 1, fh, fw, C] over `planes`, aggregated, regressed."""
    f32 = f.astype(jnp.float32)  # the cost volume's variance cancels in bfloat16
    volume = functools.partial(swl.variance_cost_volume, mode=self.warp)
    shared = planes.ndim == 1  # one sweep for every pixel and example
    cost = jax.vmap(volume, in_axes=(0, 0, None, None if shared else 0))(
      f32[:, 0], f32[:, 1:], baselines, planes
    )
    logits = self.aggregations[l](cost.astype(f.dtype))  # float32 logits
    regress = jax.vmap(swl.regress_depth, in_axes=(0, None if shared else 0))
    return logits, [regress(lg, planes) for lg in logits]

  def _corrected(self, depths, planes, estimate, h, w):
    """Full-resolution depths of the prior's estimate plus the level's correction: its
    expected inverse depth minus that of flat logits (so an untrained level changes nothing,
    even where the window is clipped at a bound)."""
    flat = jnp.mean(1.0 / planes, axis=1)
    return [
      1.0
      / jnp.clip(
        estimate + ops.upsample_bilinear((1.0 / d - flat)[..., None], h, w)[..., 0],
        1 / self.d_max,
        1 / self.d_min,
      )
      for d in depths
    ]
