"""The default run: full two-stage PanoDepth on the embedded synthetic scenes, CPU-sized.

  panojax-train                                         # = --config quickstart
  panojax-train --config quickstart:coarse_only --workdir runs/qs_coarse
  panojax-train --config quickstart:sweep --workdir runs/qs_sweep

64x128 panoramas, a narrow CoordNet (width 8) and stereo net (width 8, D = 24 / 12 planes,
one hourglass per level), batch 4, the paper's two training stages (coarse alone for the first
900 steps, then 180 steps end to end), 1080 steps (its time: docs/results.md). The
stereo's level 1 searches around the coarse depth (`stereo.level1 = "prior"`, a panojax option;
`:sweep` is the paper's full-range level 1): a stereo stage that has had only a few hundred
steps then refines the coarse depth instead of replacing it with a worse one. The
`coarse_only` variant trains the one-stage baseline (same CoordNet) for about the same
wall-clock time (it runs more, cheaper steps). What each reached is in docs/results.md.
"""

from panojax.configs.base import base_config


def get_config(arg=None):
  c = base_config()
  m = c.model
  m.coarse.width = 8
  m.coarse.pairs = (1, 2, 3)
  m.coarse.aspp_width = 32
  m.coarse.aspp_dilations = (3, 6, 9)
  s = m.stereo
  s.width = 8
  s.blocks = (1, 2, 1, 1)
  s.feature_channels = (16, 8, 4)
  s.spp_scales = (16, 8, 4)
  s.volume_channels = (8, 8, 4)
  s.hourglasses = (1, 1, 1)
  s.planes = (24, 12)
  s.level1 = "prior"  # level 1 searches around the coarse depth (see below)
  s.prior_interval_ratio = 0.1
  c.data.height = 64
  c.data.num_train = 4000
  c.data.num_val = 32
  c.data.num_test = 64
  c.optim.lr_coarse = 1e-3
  c.optim.lr_stereo = 1e-3
  c.optim.decay_every = 500
  c.train.batch_size = 4
  c.train.num_steps = 1080
  c.train.coarse_only_steps = 900
  c.train.log_every = 20
  c.train.checkpoint_every = 270
  c.eval.every = 540
  c.eval.batch_size = 8
  if arg == "sweep":  # the paper's level 1: planes over [d_min, d_max]
    s.level1 = "sweep"
  elif arg == "coarse_only":
    m.mode = "coarse"
    c.train.coarse_only_steps = 0
    c.train.num_steps = 4000  # a coarse step is cheaper: more of them in a comparable time
    c.optim.decay_every = 2000  # the same schedule shape over the run
    c.train.checkpoint_every = 1000
    c.eval.every = 2000
  elif arg not in (None, ""):
    raise ValueError(f"configs/quickstart.py: unknown variant {arg!r} (none, sweep or coarse_only)")
  return c
