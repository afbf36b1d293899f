"""The model settings: the paper's (section 5.2 and the appendix) and the tiny test model.

Each function returns a ConfigDict whose fields are the keyword arguments of the module it
names (`PanoDepth.from_config(config.model)`); these are the only copies of the defaults.

`width="paper"` has the paper's capacity (its text: CoordNet 6.1M, PanoDepth 16.6M parameters):
CoordNet 6.07M, stereo 10.40M, 16.47M in all. `width="table"` is the appendix table's CoordNet
as printed (1.68M) with PSMNet's aggregation widths (5.67M stereo, 7.35M in all), the size of
the reference-equivalent benchmark model. docs/design.md (section 7) says how the two differ.
"""

import ml_collections

WIDTHS = ("paper", "table")


def _check(width):
  if width not in WIDTHS:
    raise ValueError(f"width: expected one of {WIDTHS}, got {width!r}")


def coordnet(width="paper"):
  """CoordNet with ASPP: the table's layers, at the paper's capacity (6.07M parameters: twice
  the table's channels, ASPP 384 wide) or as the table prints it ("table", 1.68M)."""
  _check(width)
  c = ml_collections.ConfigDict()
  c.width = 32 if width == "paper" else 16  # first stage; the later stages 2x and 4x
  c.pairs = (1, 3, 13)  # residual pairs at full, 1/2 and 1/4 resolution
  c.aspp_width = 384 if width == "paper" else 256
  c.aspp_dilations = (6, 12, 18)
  c.init_depth = 2.5  # metres, the untrained net's depth
  c.coords = True  # False drops the coordinate channels (yaw-equivariant net)
  return c


def stereo(width="paper"):
  """PSMNet's layer settings, two cascade levels with D1 = 48, D2 = 24; the 3D aggregation
  56 / 28 channels wide at the paper's capacity (10.40M parameters), PSMNet's 32 / 16 for
  "table" (5.67M)."""
  _check(width)
  c = ml_collections.ConfigDict()
  c.width = 32  # PSMNet's firstconv width; layers use 1x, 2x, 4x
  c.blocks = (3, 16, 3, 3)  # BasicBlocks in layer1..layer4
  c.feature_channels = (32, 16, 8)  # cost-volume features at 1/4, 1/2 and full resolution
  c.spp_scales = (64, 32, 16, 8)
  # The 3D aggregation's width per resolution.
  c.volume_channels = (56, 28, 14) if width == "paper" else (32, 16, 8)
  c.hourglasses = (3, 3, 3)  # stacked hourglasses per resolution (PSMNet: 3)
  c.planes = (48, 24)  # D_l; len = number of levels (1 to 3)
  c.first_scale = 4  # level 1 at 1/4 resolution (paper); 2: at 1/2
  c.interval_ratio = (0.5, 0.25)  # level l > 1 interval / level-1 spacing (inverse depth)
  c.plane_mode = "inverse"  # inverse | uniform | random (level 1)
  c.plane_seed = 0  # for plane_mode = random
  c.level1 = "sweep"  # sweep (paper) | prior (planes around the coarse depth)
  c.prior_interval_ratio = 0.25  # level1 = prior: its interval / the sweep's spacing
  c.warp = "linear"  # linear (paper) | exact | disparity
  return c


def panodepth(width="paper"):
  """The paper's two-stage model (16.47M parameters; "table": 7.35M)."""
  c = ml_collections.ConfigDict()
  c.mode = "two_stage"  # two_stage | coarse | refine | stereo
  c.coarse = coordnet(width)
  c.stereo = stereo(width)
  c.views = ((0.0, -0.24, 0.0), (0.0, 0.24, 0.0), (0.0, 0.4, 0.0))  # metres
  c.tau = 0.1  # DIBR soft z-buffer temperature, metres
  c.min_splat_weight = 0.25  # DIBR: less splat weight than this is a hole
  c.d_min = 0.2
  c.d_max = 8.0
  c.kernels = "auto"  # auto | xla | cpu (panojax.ops.policy)
  c.dtype = "float32"  # float32 | bfloat16: the networks' compute dtype
  c.remat = "none"  # none | blocks: recompute blocks' activations for the gradient
  return c


def tiny(mode="two_stage"):
  """A few-thousand-parameter PanoDepth for tests and smoke runs (64x128 inputs)."""
  c = panodepth()
  c.mode = mode
  c.coarse.update(dict(width=4, pairs=(1, 1, 1), aspp_width=8, aspp_dilations=(2, 4, 6)))
  c.stereo.update(
    dict(
      width=4,
      blocks=(1, 1, 1, 1),
      feature_channels=(8, 4, 4),
      spp_scales=(8, 4),
      volume_channels=(4, 4, 4),
      hourglasses=(1, 1, 1),
      planes=(16, 8),
    )
  )
  return c
