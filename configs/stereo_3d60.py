"""The stereo network alone on 3D60 up-down pairs (the paper's Table 2), for GPUs.

  panojax-train --config stereo_3d60 --workdir runs/stereo \
      --config.data.root=/data/3d60 --config.data.train_list=... --config.data.val_list=...

Stereo-only mode: the reference is Left_Down, the source the real Up view 0.26 m above it (no
synthesised views). Two levels, D1 = 48, D2 = 24. Paper (Table 2, row 5): Abs Rel 0.0178,
Sq Rel 0.0064, RMSE 0.1415, RMSElog 0.0519, delta1 0.9928. Variants: `one_level` (D = 64,
row 4: Abs Rel 0.0229) and `disparity` (PSMNet-style sampling on disparity, row 1: 0.0433).
"""

from panojax.configs.base import base_config

STEPS_PER_EPOCH = 7_964 // 8


def get_config(arg=None):
  c = base_config()
  c.model.mode = "stereo"
  c.model.views = ((0.0, 0.26, 0.0),)
  c.data.name = "3d60"
  c.data.extra_views = ("Up",)
  c.data.height = 256
  c.data.augment.roll = True
  c.train.batch_size = 8
  c.train.num_steps = 100 * STEPS_PER_EPOCH
  c.optim.decay_every = 30 * STEPS_PER_EPOCH
  c.train.checkpoint_every = STEPS_PER_EPOCH
  c.eval.every = 5 * STEPS_PER_EPOCH
  c.eval.d_min, c.eval.d_max = 0.3, 8.0
  if arg == "one_level":
    c.model.stereo.planes = (64,)
  elif arg == "disparity":
    c.model.stereo.planes = (64,)
    c.model.stereo.warp = "disparity"
  elif arg not in (None, ""):
    raise ValueError(f"unknown variant {arg!r} (none, one_level, disparity)")
  return c
