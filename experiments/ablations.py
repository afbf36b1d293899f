"""The paper's ablations at CPU scale, one named variant per table row (synthetic scenes).

  python bin/ablate.py --suite swl --workdir runs/ablations          # a whole table
  python bin/train.py --config experiments/ablations.py:row=swl_1level --workdir runs/one_row
  python bin/report.py runs/ablations                                # -> REPORT.md

Every row: 64x128 panoramas, the same 2000 training scenes, the same held-out test split
(64 scenes after the train and val ranges), the same seeds, and the same number of steps as
the other rows of its table. The stereo suites (swl, cascade, directions, sampling, warp) train
the stereo network alone on exact synthetic views, as the paper's stereo ablations use GT
views; `stages` trains the whole pipeline. `SUITES` (experiments/suites.py) names each table's
rows, the paper's own row for each, the orderings the paper claims and the seeds it runs (each
seed sets the initialisation and the data order; the scenes are the same). Each suite's time
is in docs/ablations/REPORT.md.
"""

from panojax.configs.base import base_config

STEREO_STEPS = 160
STAGES_STEPS = 240
LONG_PRETRAIN_STEPS, LONG_STEPS = 1000, 3000  # the long end-to-end phase, from a trained CoordNet
JOINT_STEREO_STEPS, JOINT_STEPS = 500, 500  # the stereo net's pretraining; the joint phase
STEREO_SEEDS = (0, 1, 2, 3, 4)  # the stereo rows are cheap: 5 seeds
STAGES_SEEDS = (0, 1, 2)
LONG_SEEDS = (0, 1, 2, 3, 4)
VERTICAL = ((0.0, -0.24, 0.0), (0.0, 0.24, 0.0))
PIPELINE_VIEWS = ((0.0, -0.24, 0.0), (0.0, 0.24, 0.0), (0.0, 0.4, 0.0))  # the paper's M = 3

# name -> (description, field overrides on top of the suite's base)
STEREO_ROWS = {
  "stereo_base": ("two-level SWL (linear), D1=24, D2=12, inverse depth, V ±0.24 m", {}),
  "disparity_1level": (
    "PSMNet-style sampling on disparity, one level, D=24",
    {"warp": "disparity", "planes": (24,)},
  ),
  "swl_1level": ("SWL (linear), one level, D=24", {"planes": (24,)}),
  "swl_1level_half": (
    "SWL (linear), one level at 1/2 resolution (the two-level output's), D=24",
    {"planes": (24,), "first_scale": 2},
  ),
  "planes_1x16": ("one level, D=16", {"planes": (16,)}),
  "planes_1x32": ("one level, D=32", {"planes": (32,)}),
  "planes_2x16_8": ("two levels, D1=16, D2=8", {"planes": (16, 8)}),
  "planes_2x32_16": ("two levels, D1=32, D2=16", {"planes": (32, 16)}),
  "sampling_uniform": ("uniform depth planes", {"plane_mode": "uniform"}),
  "sampling_random": (
    "random planes: the inverse-depth planes jittered by N(0, 0.25) "
    "spacings (clipped to ±0.45), one fixed draw",
    {"plane_mode": "random"},
  ),
  "warp_exact": ("exact spherical warp, V ±0.24 m", {"warp": "exact"}),
  "warp_exact_fixed": (
    "exact spherical warp, V ±0.24 m, without roll and flip (as the other rigs train)",
    {"warp": "exact", "roll_flip": False},
  ),
  "views_horizontal": (
    "H ±0.24 m (exact warp)",
    {"warp": "exact", "views": ((-0.24, 0.0, 0.0), (0.24, 0.0, 0.0))},
  ),
  "views_mixed": (
    "H +0.24 m, V +0.24 m (exact warp)",
    {"warp": "exact", "views": ((0.24, 0.0, 0.0), (0.0, 0.24, 0.0))},
  ),
}
STAGES_ROWS = {
  "coarse_only": ("CoordNet (one stage)", {"mode": "coarse"}),
  "coarse_refine": (
    "CoordNet with refinement (a second CoordNet on RGB + coarse depth)",
    {"mode": "refine"},
  ),
  "panodepth": (
    "PanoDepth: CoordNet -> DIBR (3 views) -> two-level SWL stereo",
    {"mode": "two_stage"},
  ),
  "panodepth_prior": (
    "PanoDepth with the stereo's level 1 centred on the coarse depth "
    "(panojax's level1='prior', not in the paper)",
    {"mode": "two_stage", "level1": "prior"},
  ),
  "views_1": (
    "PanoDepth with 1 synthesised view (+0.24 m)",
    {"mode": "two_stage", "views": ((0.0, 0.24, 0.0),)},
  ),
  "views_2": (
    "PanoDepth with 2 synthesised views (±0.24 m)",
    {"mode": "two_stage", "views": VERTICAL},
  ),
  "views_4": (
    "PanoDepth with 4 synthesised views (±0.24 m, ±0.4 m)",
    {
      "mode": "two_stage",
      "views": ((0.0, -0.4, 0.0), (0.0, -0.24, 0.0), (0.0, 0.24, 0.0), (0.0, 0.4, 0.0)),
    },
  ),
  "panodepth_disparity": (
    "PanoDepth with PSMNet-style sampling on disparity instead of the SWL",
    {"mode": "two_stage", "warp": "disparity"},
  ),
  "panodepth_w1": (
    "PanoDepth with stereo loss weight 1 (paper: 0.02)",
    {"mode": "two_stage", "stereo_weight": 1.0},
  ),
  "upper_exact_views": (
    "the stereo stage alone, fed exact renders of the pipeline's 3 views "
    "(a bound: needs the scene)",
    {"mode": "stereo"},
  ),
  "upper_dibr_gt": (
    "the stereo stage alone, fed DIBR of the ground-truth depth at the "
    "pipeline's 3 views (a bound: needs the depth)",
    {"mode": "stereo", "views_from": "dibr"},
  ),
}
# A trained CoordNet, then a long phase from it (each `from` row starts from that row's latest
# checkpoint at the same seed, several rows joined by commas: the runner sets train.init_from).
LONG_ROWS = {
  "long_pretrain": ("CoordNet alone, the long rows' starting point", {"mode": "coarse"}),
  "long_coarse": (
    "CoordNet continued alone",
    {"mode": "coarse", "from": "long_pretrain"},
  ),
  "long_panodepth": (
    "PanoDepth end to end from the trained CoordNet (full-range sweep)",
    {"mode": "two_stage", "from": "long_pretrain"},
  ),
  "long_prior": (
    "PanoDepth end to end from the trained CoordNet, level1='prior'",
    {"mode": "two_stage", "level1": "prior", "from": "long_pretrain"},
  ),
  "long_refine": (
    "CoordNet with refinement (a second CoordNet on RGB + coarse depth) from the trained "
    "CoordNet: the second stage without DIBR or stereo",
    {"mode": "refine", "from": "long_pretrain"},
  ),
  "long_panodepth_w1": (
    "PanoDepth end to end from the trained CoordNet (full-range sweep), stereo loss weight 1 "
    "(paper: 0.02), so the stereo loss's gradient reaches the CoordNet as strongly as its own",
    {"mode": "two_stage", "stereo_weight": 1.0, "from": "long_pretrain"},
  ),
}
# Both stages pretrained, then joint: the long rows' CoordNet and a stereo net trained alone on
# exact renders of the pipeline's views, then end to end; against the CoordNet continued alone
# for as many steps, and for as long (`wall_time_of`: its steps are set by the runner from the
# two rows' times, measured in the same piece of work).
JOINT_ROWS = {
  "joint_stereo_pre": (
    "the stereo stage alone on exact renders of the pipeline's 3 views (the joint row's start)",
    {"mode": "stereo"},
  ),
  "joint_panodepth": (
    "PanoDepth end to end from the trained CoordNet and the trained stereo net",
    {"mode": "two_stage", "from": "long_pretrain,joint_stereo_pre"},
  ),
  "joint_coarse": (
    "CoordNet continued alone, as many steps",
    {"mode": "coarse", "from": "long_pretrain"},
  ),
  "joint_coarse_time": (
    "CoordNet continued alone for the joint row's training time",
    {"mode": "coarse", "from": "long_pretrain", "wall_time_of": "joint_panodepth"},
  ),
}


def _vertical(*ys):
  return tuple((0.0, y, 0.0) for y in ys)


# The paper's views ablation as the paper ran it: the stereo stage alone, fed DIBR of the
# ground-truth depth at each rig (its appendix table of synthesised views and baselines).
GT_VIEWS_RIGS = {
  "gtdibr_1_b12": _vertical(0.12),
  "gtdibr_1_b24": _vertical(0.24),
  "gtdibr_2_b12": _vertical(-0.12, 0.12),
  "gtdibr_2_b24": _vertical(-0.24, 0.24),
  "gtdibr_3_b12": _vertical(-0.12, 0.12, 0.24),
  "gtdibr_3_b24": _vertical(-0.24, 0.24, 0.4),
  "gtdibr_4_b12": _vertical(-0.24, -0.12, 0.12, 0.24),
  "gtdibr_4_b24": _vertical(-0.4, -0.24, 0.24, 0.4),
}
GT_VIEWS_ROWS = {
  row: (
    f"the stereo stage alone on DIBR of the ground-truth depth, {len(rig)} view"
    f"{'s' * (len(rig) > 1)} at V {', '.join(f'{y:+.2f}' for _, y, _ in rig)} m",
    {"views": rig, "views_from": "dibr"},
  )
  for row, rig in GT_VIEWS_RIGS.items()
}
STEREO_ROWS |= GT_VIEWS_ROWS
ROWS = {**STEREO_ROWS, **STAGES_ROWS, **LONG_ROWS, **JOINT_ROWS}


def with_steps(c, steps):
  """`c` trained for `steps`: the learning rates halved and a checkpoint at half the run,
  validation once at the end (the test evaluation follows)."""
  c.optim.decay_every = max(steps // 2, 1)
  c.train.num_steps = steps
  c.train.checkpoint_every = max(steps // 2, 1)
  c.eval.every = steps
  return c


def _cpu_base(steps):
  c = base_config()
  m = c.model
  m.coarse.width, m.coarse.pairs = 8, (1, 2, 3)
  m.coarse.aspp_width, m.coarse.aspp_dilations = 32, (3, 6, 9)
  s = m.stereo
  s.width, s.blocks = 8, (1, 2, 1, 1)
  s.feature_channels, s.spp_scales = (16, 8, 4), (16, 8, 4)
  s.volume_channels, s.hourglasses = (8, 8, 4), (1, 1, 1)
  s.planes = (24, 12)
  c.data.height = 64
  c.data.num_train, c.data.num_val, c.data.num_test = 2000, 16, 64
  c.optim.lr_coarse = c.optim.lr_stereo = 1e-3
  c.train.batch_size = 4
  c.train.log_every = 25
  c.train.keep_best = 1
  c.eval.batch_size = 8
  return with_steps(c, steps)


def _stereo_stage_alone(c):
  """The pipeline's stereo stage alone, on given views (the exact renders, or DIBR of the
  ground truth where data.views_from says so)."""
  c.model.views = PIPELINE_VIEWS
  c.data.with_views = True
  c.loss.stereo_weight = 1.0
  return c


def row_config(row):
  """The training config of one ablation row (a key of `ROWS`)."""
  if row not in ROWS:
    raise ValueError(f"experiments/ablations.py: unknown row {row!r}; rows: {', '.join(ROWS)}")
  _, overrides = ROWS[row]
  if row in LONG_ROWS:
    steps = LONG_PRETRAIN_STEPS if row == "long_pretrain" else LONG_STEPS
    c = _cpu_base(steps)
    c.model.mode = overrides["mode"]
    if "level1" in overrides:
      c.model.stereo.level1 = overrides["level1"]
    if "stereo_weight" in overrides:
      c.loss.stereo_weight = overrides["stereo_weight"]
    c.train.coarse_only_steps = 0
    c.eval.every = 250  # the curves: validation every 250 steps
    c.train.checkpoint_every = 500
    c.ablation_from = overrides.get("from", "")
    return c
  if row in STAGES_ROWS:
    c = _cpu_base(STAGES_STEPS)
    c.model.mode = overrides["mode"]
    for k, v in overrides.items():
      if k == "views":
        c.model.views = v
      elif k == "stereo_weight":
        c.loss.stereo_weight = v
      elif k == "views_from":
        c.data.views_from = v
      elif k != "mode":
        c.model.stereo[k] = v
    c.train.coarse_only_steps = STAGES_STEPS // 4 if c.model.mode == "two_stage" else 0
    return _stereo_stage_alone(c) if c.model.mode == "stereo" else c
  if row in JOINT_ROWS:
    c = _cpu_base(JOINT_STEREO_STEPS if row == "joint_stereo_pre" else JOINT_STEPS)
    c.model.mode = overrides["mode"]
    c.train.coarse_only_steps = 0
    c.ablation_from = overrides.get("from", "")
    c.ablation_wall_time_of = overrides.get("wall_time_of", "")
    return _stereo_stage_alone(c) if c.model.mode == "stereo" else c
  c = _cpu_base(STEREO_STEPS)
  c.model.mode = "stereo"
  c.model.views = VERTICAL
  c.data.with_views = True
  c.loss.stereo_weight = 1.0  # the stereo loss alone: omega_2 only rescales it
  for k, v in overrides.items():
    if k == "views":
      c.model.views = v
    elif k == "roll_flip":
      c.data.augment.roll = c.data.augment.flip = v
    elif k == "views_from":
      c.data.views_from = v
    else:
      c.model.stereo[k] = v
  return c


def get_config(arg=None):
  """`row=NAME` (big_vision style) or just `NAME`; see `ROWS`."""
  if not arg:
    raise ValueError(
      "experiments/ablations.py needs a row: experiments/ablations.py:row=NAME; "
      "rows: " + ", ".join(ROWS)
    )
  row = arg.split("=", 1)[1] if arg.startswith("row=") else arg
  c = row_config(row)
  c.ablation_row = row
  return c
