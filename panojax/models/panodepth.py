"""PanoDepth: coarse depth -> DIBR novel views -> spherical stereo -> final depth, end to end.

Modes (config `mode`), so that every one-stage/two-stage row of the paper is a switch:
  two_stage   the paper's pipeline; the stereo loss's gradient flows back through DIBR into
              the coarse network.
  coarse      CoordNet alone (the one-stage baseline).
  refine      "CoordNet with refinement": a second CoordNet on RGB + coarse depth.
  stereo      stereo only, on real extra views given with the batch (3D60 Up, synthetic GT
              renders), for the stereo ablations.
`views` are the translations of the extra cameras (metres, [M, 3]); when all are vertical the
stereo net gets scalar baselines and any warp mode works, otherwise warp must be "exact".
"""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from panojax import dibr
from panojax.models import coordnet, stereo

MODES = ("two_stage", "coarse", "refine", "stereo")


def paper_config():
  c = ml_collections.ConfigDict()
  c.mode = "two_stage"
  c.coarse = coordnet.paper_config()
  c.stereo = stereo.paper_config()
  c.views = ((0.0, -0.24, 0.0), (0.0, 0.24, 0.0), (0.0, 0.4, 0.0))
  c.tau = 0.1
  c.min_splat_weight = 0.25
  c.d_min = 0.2
  c.d_max = 8.0
  return c


def view_baselines(views):
  """[M, 3] translations -> [M] vertical baselines if all are vertical, else [M, 3]."""
  t = np.asarray(views, np.float32).reshape(-1, 3)
  if np.all(t[:, 0] == 0) and np.all(t[:, 2] == 0):
    return t[:, 1]
  return t


class PanoDepth(nnx.Module):
  def __init__(self, config=None, *, impl=None, rngs: nnx.Rngs):
    c = config or paper_config()
    if c.mode not in MODES:
      raise ValueError(f"mode: expected one of {MODES}, got {c.mode!r}")
    self.mode = c.mode
    self.d_min, self.d_max = float(c.d_min), float(c.d_max)
    self.tau, self.min_splat_weight = float(c.tau), float(c.min_splat_weight)
    self.translations = np.asarray(c.views, np.float32).reshape(-1, 3)
    self.baselines = view_baselines(self.translations)
    if self.mode != "stereo":
      self.coarse = coordnet.CoordNet(c.coarse, rngs=rngs)
    if self.mode == "refine":
      self.refine = coordnet.CoordNet(c.coarse, in_channels=4, rngs=rngs)
    if self.mode in ("two_stage", "stereo"):
      if self.baselines.ndim == 2 and c.stereo.warp != "exact":
        raise ValueError(f"views: non-vertical views {self.translations.tolist()} need "
                         f"stereo.warp='exact', got {c.stereo.warp!r}")
      s = ml_collections.ConfigDict(c.stereo.to_dict())
      s.d_min, s.d_max = c.d_min, c.d_max
      self.stereo = stereo.SphericalStereo(s, impl=impl, rngs=rngs)
      if self.stereo.use_prior and self.mode == "stereo":
        raise ValueError("stereo.level1='prior' centres the stereo on the coarse depth; the "
                         "stereo-only mode has none (use level1='sweep')")

  def __call__(self, images, views=None, *, coarse_only=False):
    """images [B, H, W, 3] in [0, 1]; views [B, M, H, W, 3] (stereo mode only). They are
    cast to the parameters' dtype (float32; float64 inputs appear with x64 enabled).

    `coarse_only` runs the first stage alone (the paper's first training stage).

    Returns a dict: "depth" [B, H, W] (final), and where the mode has them "coarse",
    "levels" (list per cascade level), "intermediates" (per level, per hourglass), "synth"
    [B, M, H, W, 3] and "synth_masks" [B, M, H, W], "confidence" [B, H, W].
    """
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"images: expected [B, H, W, 3], got {images.shape}")
    dtype = jax.tree.leaves(nnx.state(self, nnx.Param))[0].dtype
    images = jnp.asarray(images, dtype)
    views = None if views is None else jnp.asarray(views, dtype)
    out = {}
    if self.mode != "stereo":
      coarse = self.coarse(images)
      out["coarse"] = coarse
      out["depth"] = coarse
      if coarse_only:
        return out
    if self.mode == "refine":
      rel = coordnet.clamped_depth(coarse, self.d_min, self.d_max) / self.d_max
      out["depth"] = self.refine(jnp.concatenate([images, rel[..., None]], axis=-1))
    if self.mode in ("two_stage", "stereo"):
      if self.mode == "two_stage":
        d = coordnet.clamped_depth(coarse, self.d_min, self.d_max)
        render = lambda im, dd: dibr.render_views(im, dd, self.translations, tau=self.tau,
                                                  min_weight=self.min_splat_weight)
        views, masks = jax.vmap(render)(images, d)
        out["synth"], out["synth_masks"] = views, masks
      elif views is None:
        raise ValueError("views: stereo mode needs the extra views [B, M, H, W, 3] (in "
                         "training: config.data.with_views = True, and data.views = "
                         "model.views)")
      elif views.shape[1] != len(self.translations):
        raise ValueError(f"views: expected {len(self.translations)} views, got {views.shape}")
      prior = d if self.stereo.use_prior else None       # two_stage only (see __init__)
      st = self.stereo(images, views, self.baselines, prior)
      out.update(st)
      out["depth"] = st["levels"][-1]
    return out


def tiny_config(mode="two_stage"):
  """A few-thousand-parameter PanoDepth for tests and smoke runs (64x128 inputs)."""
  c = paper_config()
  c.mode = mode
  c.coarse.width = 4
  c.coarse.pairs = (1, 1, 1)
  c.coarse.aspp_width = 8
  c.coarse.aspp_dilations = (2, 4, 6)
  s = c.stereo
  s.width = 4
  s.blocks = (1, 1, 1, 1)
  s.feature_channels = (8, 4, 4)
  s.spp_scales = (8, 4)
  s.volume_channels = (4, 4, 4)
  s.hourglasses = (1, 1, 1)
  s.planes = (16, 8)
  return c


def num_params(module):
  return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(module, nnx.Param)))
