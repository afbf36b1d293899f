"""PanoDepth: coarse depth -> DIBR novel views -> spherical stereo -> final depth, end to end.

Modes, so that every one-stage/two-stage row of the paper is a switch:
  two_stage   the paper's pipeline; the stereo loss's gradient flows back through DIBR into
              the coarse network.
  coarse      CoordNet alone (the one-stage baseline).
  refine      "CoordNet with refinement": a second CoordNet on RGB + coarse depth.
  stereo      stereo only, on real extra views given with the batch (3D60 Up, synthetic GT
              renders), for the stereo ablations.
`views` are the translations of the extra cameras (metres, [M, 3]); when all are vertical the
stereo net gets scalar baselines and any warp mode works, otherwise warp must be "exact".
"""

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from panojax import dibr, ops
from panojax.models import coordnet, layers
from panojax.models.stereo import SphericalStereo


@dataclasses.dataclass(frozen=True)
class Mode:
  """What a mode has, for everything that depends on it (the model, the loss, the training
  stages, the evaluation, the checks): `MODES[config.model.mode]`."""

  coarse: bool  # a CoordNet, and a "coarse" output
  stereo: bool  # the stereo network
  refined: bool  # a final depth beyond the coarse one (the stereo's or the refinement's)
  staged: bool  # trains the CoordNet alone first, for train.coarse_only_steps
  given_views: bool  # the batch brings real extra views (else none, or synthesised ones)


MODES = {
  "two_stage": Mode(coarse=True, stereo=True, refined=True, staged=True, given_views=False),
  "coarse": Mode(coarse=True, stereo=False, refined=False, staged=False, given_views=False),
  "refine": Mode(coarse=True, stereo=False, refined=True, staged=True, given_views=False),
  "stereo": Mode(coarse=False, stereo=True, refined=True, staged=False, given_views=True),
}
DTYPES = ("float32", "bfloat16")


def _unit_range(images, dtype):
  """Images as `dtype` in [0, 1]: uint8 ones (a training batch's, 0-255) are scaled."""
  images = jnp.asarray(images)
  if images.dtype == jnp.uint8:
    return images.astype(dtype) / 255
  return images.astype(dtype)


def view_baselines(views: Sequence[Sequence[float]]) -> tuple[float, ...]:
  """[M, 3] translations -> [M] vertical baselines if all are vertical, else [M, 3]."""
  t = np.asarray(views, np.float32).reshape(-1, 3)
  if np.all(t[:, 0] == 0) and np.all(t[:, 2] == 0):
    return t[:, 1]
  return t


class PanoDepth(nnx.Module):
  """The whole model. `PanoDepth.from_config(config.model, rngs=...)` builds it from a config.

  Args:
    mode: one of `MODES` (see the module docstring).
    coarse: CoordNet's keyword arguments (`coordnet.CoordNet`); unused in stereo mode.
    stereo: SphericalStereo's keyword arguments but the depth range; unused in the coarse and
      refine modes.
    views: [M, 3] translations of the novel (two_stage) or given (stereo) views, metres.
    tau, min_splat_weight: DIBR's soft z-buffer temperature and hole threshold.
    d_min, d_max: metres, the depth range of DIBR and the stereo sweep.
    kernels: the kernel policy the forward is traced with (`panojax.ops.policy`).
    dtype: the networks' compute dtype. Parameters (and the optimizer) stay float32. Under
      "bfloat16" the convolutions run in it; float32 stays where the numerics need it:
      BatchNorm statistics (sums of 10^5-10^7 values), the cost volume (its one-pass variance
      cancels), the warp's row coordinates (bf16 steps by 2 above row 256), the plane softmax
      and depth regression, DIBR (splat weights and depths) and the losses (the outputs are
      float32).
    remat: "blocks" recomputes each residual block's and hourglass's activations in the
      backward pass instead of keeping them (less memory, about one more forward of compute);
      "none" keeps them.
  """

  def __init__(
    self,
    *,
    mode: str,
    coarse: Mapping,
    stereo: Mapping,
    views: Sequence[Sequence[float]],
    tau: float,
    min_splat_weight: float,
    d_min: float,
    d_max: float,
    kernels: str,
    dtype: str,
    remat: str,
    rngs: nnx.Rngs,
  ):
    if mode not in MODES:
      raise ValueError(f"mode: expected one of {tuple(MODES)}, got {mode!r}")
    if dtype not in DTYPES:
      raise ValueError(f"dtype: expected one of {DTYPES}, got {dtype!r}")
    self.dtype = dtype
    self.remat = layers.check_remat(remat)
    self.mode, self.has = mode, MODES[mode]
    self.kernels = ops.policy.check(kernels)
    self.d_min, self.d_max = float(d_min), float(d_max)
    self.tau, self.min_splat_weight = float(tau), float(min_splat_weight)
    self.translations = np.asarray(views, np.float32).reshape(-1, 3)
    self.baselines = view_baselines(self.translations)
    has = self.has
    if has.coarse:
      self.coarse = coordnet.CoordNet(**coarse, rngs=rngs)
    if has.refined and not has.stereo:
      self.refine = coordnet.CoordNet(**coarse, in_channels=4, rngs=rngs)
    if has.stereo:
      warp = stereo["warp"]
      if self.baselines.ndim == 2 and warp != "exact":
        raise ValueError(
          f"views: non-vertical views {self.translations.tolist()} need "
          f"stereo.warp='exact', got {warp!r}"
        )
      if not has.coarse and stereo["level1"] == "prior":
        raise ValueError(
          "stereo.level1='prior' centres the stereo on the coarse depth; the "
          "stereo-only mode has none (use level1='sweep')"
        )
      self.stereo = SphericalStereo(**stereo, d_min=d_min, d_max=d_max, rngs=rngs)

  @classmethod
  def from_config(cls, config: Mapping, *, rngs: nnx.Rngs) -> "PanoDepth":
    """From a `config.model` ConfigDict (or dict) as configs/models.py writes it."""
    c = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    return cls(**c, rngs=rngs)

  def __call__(
    self, images: jax.Array, views: jax.Array | None = None, *, coarse_only: bool = False
  ) -> dict[str, Any]:
    """images [B, H, W, 3] in [0, 1], or uint8 in [0, 255]; views [B, M, H, W, 3] (stereo mode
    only), likewise. They are cast to the parameters' dtype (float32; float64 with x64 enabled),
    and the networks' inputs to `dtype`; the outputs are in the parameters' dtype.

    `coarse_only` runs the first stage alone (the paper's first training stage).

    Returns a dict: "depth" [B, H, W] (final), and where the mode has them "coarse",
    "levels" (list per cascade level), "intermediates" (per level, per hourglass), "synth"
    [B, M, H, W, 3] and "synth_masks" [B, M, H, W], "confidence" [B, H, W].
    """
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"images: expected [B, H, W, 3], got {images.shape}")
    dtype = jax.tree.leaves(nnx.state(self, nnx.Param))[0].dtype
    images = _unit_range(images, dtype)
    views = None if views is None else _unit_range(views, dtype)
    with ops.use(self.kernels), layers.rematerialise(self.remat):
      if not self.has.coarse:
        return self._stereo(images, self._given_views(views))
      coarse = self._net(self.coarse, images)
      out = {"coarse": coarse, "depth": coarse}
      if coarse_only or not self.has.refined:
        return out
      if not self.has.stereo:  # a refinement
        rel = coordnet.clamped_depth(coarse, self.d_min, self.d_max) / self.d_max
        return {
          **out,
          "depth": self._net(self.refine, jnp.concatenate([images, rel[..., None]], -1)),
        }
      return {**out, **self._two_stage(images, coarse)}

  def _net(self, net, x):
    """A CoordNet in the compute dtype, its depth back in x's."""
    return net(x.astype(self.dtype)).astype(x.dtype)

  def _two_stage(self, images, coarse):
    """Novel views by DIBR from the coarse depth, then stereo on them."""
    d = coordnet.clamped_depth(coarse, self.d_min, self.d_max)
    render = lambda im, dd: dibr.render_views(
      im, dd, self.translations, tau=self.tau, min_weight=self.min_splat_weight
    )
    views, masks = jax.vmap(render)(images, d)
    prior = d if self.stereo.use_prior else None
    return {"synth": views, "synth_masks": masks, **self._stereo(images, views, prior)}

  def _stereo(self, images, views, prior=None):
    out = self.stereo(images.astype(self.dtype), views.astype(self.dtype), self.baselines, prior)
    return {**out, "depth": out["levels"][-1]}

  def _given_views(self, views):
    if views is None:
      raise ValueError(
        "views: stereo mode needs the extra views [B, M, H, W, 3] (in "
        "training: config.data.with_views = True, and data.views = "
        "model.views)"
      )
    if views.shape[1] != len(self.translations):
      raise ValueError(f"views: expected {len(self.translations)} views, got {views.shape}")
    return views


def num_params(module: nnx.Module) -> int:
  return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(module, nnx.Param)))
