"""Fields shared by every experiment (the paper's training settings, section 5.2)."""

import ml_collections

from panojax.configs import models


def base_config():
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.model = models.panodepth()

  c.data = ml_collections.ConfigDict()
  c.data.name = "synthetic"
  # synthetic: "basic" (one room of boxes; what the committed ablations train on) or "varied"
  # (layouts, furniture, texture families, coloured lights: data/world/varied.py). The
  # "transfer" split is the held-out world, num_transfer scenes (0: as many as num_test).
  c.data.world = "basic"
  c.data.num_transfer = 0
  c.data.root = ""
  c.data.height = 256
  c.data.seed = 0
  c.data.num_train = 2000
  c.data.num_val = 64
  c.data.num_test = 64
  c.data.views = c.model.get_ref("views")
  c.data.with_views = False  # extra GT views in each example (stereo-only mode)
  c.data.views_from = "render"  # synthetic views: exact renders, or "dibr" of the GT depth
  c.data.train_list = ""
  c.data.val_list = ""
  c.data.test_list = ""
  c.data.extra_views = ()
  c.data.on_error = "raise"  # raise | skip (count, and serve another example)
  c.data.num_workers = 0
  c.data.cache_dir = ""  # real datasets: keep examples there at the training size
  c.data.augment = ml_collections.ConfigDict(
    dict(
      enabled=True,
      roll=True,
      flip=True,
      brightness=0.1,
      contrast=0.1,
      saturation=0.1,
      gamma=0.1,
      # a camera's imperfections (off here; the varied world's configs turn them on)
      white_balance=0.0,
      blur=0.0,
      noise=0.0,
      jpeg=0.0,
    )
  )

  c.optim = ml_collections.ConfigDict()
  c.optim.lr_coarse = 2e-4
  c.optim.lr_stereo = 5e-4
  c.optim.decay_every = 30_000  # paper: x0.5 every 30 epochs (set per dataset, in steps)
  c.optim.clip_norm = 0.0  # 0 = no clipping

  c.loss = ml_collections.ConfigDict()
  c.loss.coarse_weight = 1.0  # omega_1
  c.loss.stereo_weight = 0.02  # omega_2
  c.loss.level_weights = (1.0, 1.0, 1.0)  # lambda_l
  c.loss.intermediate_weights = (0.5, 0.7, 1.0)  # PSMNet's weights of the hourglass outputs

  c.train = ml_collections.ConfigDict()
  c.train.batch_size = 8
  c.train.num_steps = 100_000
  c.train.coarse_only_steps = 0  # paper: 10 epochs of the coarse net alone first
  c.train.log_every = 50
  c.train.checkpoint_every = 1000
  c.train.keep_latest = 2
  c.train.keep_best = 3
  c.train.on_nonfinite = "stop"  # stop | skip
  c.train.tensorboard = False  # also TensorBoard event files in workdir/tensorboard/
  # Seconds a SIGTERM/SIGINT's checkpoint save may take before the run exits without it (the
  # previous checkpoint then stands); None waits for it.
  c.train.save_on_signal_timeout = None
  # A workdir or a model file, or several joined by commas (later ones win): start from their
  # latest checkpoints' matching arrays (e.g. a coarse-only run's CoordNet), or a model file's
  # variables with a fresh optimizer state; not on resume.
  c.train.init_from = ""

  c.eval = ml_collections.ConfigDict()
  c.eval.every = 5000
  c.eval.batch_size = 8
  c.eval.d_min = 0.1  # UniFuse protocol 0.1-10 m; the paper's code 0.3-8 m
  c.eval.d_max = 10.0
  c.eval.max_batches = None
  return c


def paper_schedule(c, steps_per_epoch, *, checkpoint_epochs=1):
  """The paper's monocular schedule in steps: batch 8, 10 epochs of the coarse net alone, then
  200 end to end, both learning rates halved every 30 epochs; evaluation every 5 epochs with
  the paper code's 0.3-8 m range."""
  c.data.height = 256
  c.train.batch_size = 8
  c.train.coarse_only_steps = 10 * steps_per_epoch
  c.train.num_steps = 210 * steps_per_epoch
  c.optim.decay_every = 30 * steps_per_epoch
  c.train.checkpoint_every = checkpoint_epochs * steps_per_epoch
  c.eval.every = 5 * steps_per_epoch
  c.eval.d_min, c.eval.d_max = 0.3, 8.0
  # Decoding in 4 grain workers: Stanford2D3D's 4096x2048 PNGs decode slower than a GPU step
  # consumes them (`bin/bench.py --suite input`; data.cache_dir keeps them at training size).
  c.data.num_workers = 4
  return c
