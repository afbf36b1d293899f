"""A tiny, seconds-per-step configuration for tests and smoke runs (64x128, ~10k params).

panojax-train --config tiny --workdir /tmp/tiny
panojax-train --config tiny:stereo --workdir /tmp/tiny_stereo   # or coarse, refine
"""

from panojax.configs import models
from panojax.configs.base import base_config


def get_config(arg=None):
  c = base_config()
  mode = arg or "two_stage"
  c.model = models.tiny(mode)
  c.data.views = c.model.get_ref("views")
  c.data.height = 64
  c.data.num_train = 16
  c.data.num_val = 4
  c.data.num_test = 4
  c.data.with_views = mode == "stereo"
  c.train.batch_size = 2
  c.train.num_steps = 6
  c.train.log_every = 2
  c.train.checkpoint_every = 2
  c.eval.every = 3
  c.eval.batch_size = 2
  return c
