"""The shipped model, `panodepth-synthetic`: two-stage PanoDepth on the varied embedded world.

  panojax-train --config panodepth_synthetic --workdir runs/panodepth_synthetic
  python bin/ship_model.py runs/panodepth_synthetic      # the packaged file and its card

128x256 panoramas of the varied world (`data.world = "varied"`: layouts, furniture, five
texture families, coloured lights) with a camera's imperfections in the augmentation (white
balance, blur, noise, JPEG). A CoordNet of width 16 and the quickstart's stereo stage, whose
level 1 searches around the coarse depth. 10500 steps at batch 4: the CoordNet alone for 9000,
then both stages end to end for 1500, about 2.5 h on 2 CPU cores (docs/models.md has the
time, what it reaches and the seed spread). The run goes in resumable pieces (run the command
again). Where the workdir is gone, continue from the committed model file with a fresh
optimizer state: `--config.train.init_from=panojax/weights/panodepth-synthetic.safetensors`,
with `train.num_steps` and `train.coarse_only_steps` lowered by the step the file holds (the
card then says so).
"""

from panojax.configs import quickstart


def get_config(arg=None):
  c = quickstart.get_config()
  m = c.model
  m.coarse.width = 16
  m.coarse.aspp_width = 64
  m.coarse.aspp_dilations = (3, 6, 12)
  c.data.world = "varied"
  c.data.height = 128
  c.data.num_train = 200_000  # procedural: more scenes than the run draws
  c.data.num_val = 64
  c.data.num_test = 64
  c.data.num_transfer = 64
  c.data.num_workers = 2
  a = c.data.augment
  a.white_balance, a.blur, a.noise, a.jpeg = 0.1, 0.3, 0.02, 0.3
  c.train.batch_size = 4
  c.train.num_steps = 10_500
  c.train.coarse_only_steps = 9_000
  c.optim.decay_every = 6_000
  c.train.log_every = 100
  c.train.checkpoint_every = 1_000
  c.eval.every = 2_000
  c.eval.batch_size = 8
  if arg not in (None, ""):
    raise ValueError(f"configs/panodepth_synthetic.py: no variant {arg!r}")
  return c
