"""Checks of a training config, run before the run writes anything."""

import threading

import ml_collections

from panojax.models import panodepth


def check_loop_config(config: ml_collections.ConfigDict) -> None:
  """Raises ValueError naming the first bad field of the loop's settings (config.train,
  config.eval).

  Checked before anything is written: a zero interval would stop the run with a
  ZeroDivisionError after its first step, and a misspelt on_nonfinite would skip bad steps.
  """
  tc, ev = config.train, config.eval
  fields = (
    ("train.batch_size", tc.batch_size, 1),
    ("train.num_steps", tc.num_steps, 0),
    ("train.coarse_only_steps", tc.coarse_only_steps, 0),
    ("train.log_every", tc.log_every, 1),
    ("train.checkpoint_every", tc.checkpoint_every, 1),
    # 0 would delete the very checkpoint a run just saved (a signal's, or the last).
    ("train.keep_latest", tc.keep_latest, 1),
    ("train.keep_best", tc.keep_best, 1),
    ("eval.every", ev.every, 1),
    ("eval.batch_size", ev.batch_size, 1),
  )
  if ev.max_batches is not None:
    fields += (("eval.max_batches", ev.max_batches, 1),)
  for name, value, least in fields:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
      raise ValueError(f"{name}: need an integer >= {least}, got {value!r}")
  timeout = tc.get("save_on_signal_timeout")
  if timeout is not None and (
    isinstance(timeout, bool)
    or not isinstance(timeout, (int, float))
    or not 0 < timeout <= threading.TIMEOUT_MAX
  ):
    raise ValueError(
      f"train.save_on_signal_timeout: need seconds in (0, {threading.TIMEOUT_MAX:.0f}] or None, "
      f"got {timeout!r}"
    )
  if tc.on_nonfinite not in ("stop", "skip"):
    raise ValueError(f"train.on_nonfinite: expected 'stop' or 'skip', got {tc.on_nonfinite!r}")
  if not 0 <= ev.d_min < ev.d_max:
    raise ValueError(f"eval.d_min, eval.d_max: need 0 <= d_min < d_max, got {ev.d_min}, {ev.d_max}")


def check_config(config: ml_collections.ConfigDict) -> None:
  """Raises ValueError naming the first bad field of `config`, before a run writes anything:
  the loop's settings (`check_loop_config`), the batch against the devices, the model (built
  abstractly, so every constructor's check runs) and the input size the network can take."""
  import jax

  from panojax import inference

  check_loop_config(config)
  m, tc, h = config.model, config.train, config.data.height
  if config.data.name == "synthetic":
    from panojax.data import sources

    sources.check_world(config.data)
  if tc.batch_size % jax.device_count():
    raise ValueError(
      f"train.batch_size {tc.batch_size} must be divisible by the {jax.device_count()} devices"
    )
  try:
    inference.abstract_model(m)
  except (ValueError, TypeError) as e:
    raise ValueError(f"config.model: {e}") from None
  has = panodepth.MODES[m.mode]  # a known mode: abstract_model checked it
  if has.stereo and h % 16:
    raise ValueError(f"data.height: the stereo network needs a multiple of 16, got {h}")
  if has.coarse:
    if h % 4:
      raise ValueError(f"data.height: CoordNet needs a multiple of 4, got {h}")
    if max(m.coarse.aspp_dilations) > h // 2:  # wider than the 1/4-resolution map's width
      raise ValueError(
        f"model.coarse.aspp_dilations: {tuple(m.coarse.aspp_dilations)} need a "
        f"1/4-resolution map at least {max(m.coarse.aspp_dilations)} pixels "
        f"wide; data.height {h} gives {h // 2} (use a larger height or smaller "
        "dilations)"
      )
  if has.staged and 0 < tc.num_steps <= tc.coarse_only_steps:
    raise ValueError(
      f"train.coarse_only_steps ({tc.coarse_only_steps}) >= train.num_steps "
      f"({tc.num_steps}): the run would train the coarse stage only; lower "
      "train.coarse_only_steps, or train model.mode='coarse'"
    )
