"""A training run's workdir: claiming it (fresh or resumed, consistent with its checkpoints),
the loop's settings checked before anything is written, metrics.jsonl and summary.md.

  workdir/config.json      the resolved config (what the predictor and evaluation build from)
  workdir/checkpoints/     orbax, `panojax.checkpoint`
  workdir/metrics.jsonl    one object per log step and per evaluation
  workdir/samples/         a panel per evaluation
  workdir/summary.md       the last evaluation's tables
"""

import json
import pathlib
from typing import TextIO

import jax.numpy as jnp
import ml_collections
import numpy as np

from panojax import checkpoint, io, metrics
from panojax.data import sources
from panojax.models import panodepth


def jsonable(d: dict) -> dict:
  return {
    k: (
      float(v)
      if isinstance(v, (np.floating, np.integer, float, int, jnp.ndarray, np.ndarray))
      else v
    )
    for k, v in d.items()
  }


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
    isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not timeout > 0
  ):
    raise ValueError(f"train.save_on_signal_timeout: need seconds > 0 or None, got {timeout!r}")
  if tc.on_nonfinite not in ("stop", "skip"):
    raise ValueError(f"train.on_nonfinite: expected 'stop' or 'skip', got {tc.on_nonfinite!r}")
  if not 0 <= ev.d_min < ev.d_max:
    raise ValueError(f"eval.d_min, eval.d_max: need 0 <= d_min < d_max, got {ev.d_min}, {ev.d_max}")


def check_config(config: ml_collections.ConfigDict) -> None:
  """Raises ValueError naming the first bad field of `config`, before a run writes anything:
  the loop's settings (`check_loop_config`), the model (built abstractly, so every
  constructor's check runs) and the input size the network can take."""
  from panojax import inference

  check_loop_config(config)
  m, tc, h = config.model, config.train, config.data.height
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


def flat_keys(d: dict, prefix: str = "") -> dict:
  """{"a.b": value} of a nested dict."""
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(flat_keys(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


def resume_changes(saved: dict, config: ml_collections.ConfigDict) -> list[tuple]:
  """[(key, saved value, new value)] where `config` differs from a run's saved config.json dict.

  Raises ValueError if config.model differs: the checkpoints hold that model's parameters, and
  the run's config.json must go on describing them (the predictor and the evaluation build the
  model from it). Other settings (the number of steps, learning rates, evaluation) may change.
  """
  old, new = flat_keys(saved), flat_keys(json.loads(config.to_json_best_effort()))
  changed = [
    (k, old.get(k), new.get(k)) for k in sorted(old.keys() | new.keys()) if old.get(k) != new.get(k)
  ]
  model = [c for c in changed if c[0].startswith("model.")]
  if model:
    listed = "; ".join(f"{k}: {a!r} in config.json, {b!r} now" for k, a, b in model[:5])
    raise ValueError(
      f"resume: the workdir's checkpoints are of another model ({listed}). Use "
      "a new workdir (train.init_from copies the parameters that match)"
    )
  return changed


def claim(
  workdir: pathlib.Path, config: ml_collections.ConfigDict, resume: bool | None, *, write: bool
) -> bool:
  """Whether the run resumes; writes `config` as the workdir's config.json where `write` (the
  run's files are process 0's; checkpoints are orbax's). Raises ValueError before anything is
  written where the workdir's files would no longer match its checkpoints (`train`'s resume)."""
  steps_there = checkpoint.saved_steps(workdir / "checkpoints")
  if resume is None:
    resume = bool(steps_there)
  if steps_there and not resume:
    raise ValueError(
      f"resume=False, but {workdir / 'checkpoints'} holds checkpoints at steps "
      f"{steps_there}: a new run there would mix with them (and stop at the "
      "first step that exists). Use a new workdir, or delete that folder to "
      "start over"
    )
  if resume and steps_there and steps_there[-1] > config.train.num_steps:
    raise ValueError(
      f"train.num_steps: {config.train.num_steps}, but {workdir / 'checkpoints'} "
      f"already holds step {steps_there[-1]}: the run is past it. Give "
      "num_steps beyond it to train on, or evaluate that checkpoint"
    )
  saved = workdir / "config.json"
  changed = (
    resume_changes(json.loads(saved.read_text()), config) if steps_there and saved.is_file() else []
  )
  if write:
    if changed:
      print(
        "resuming with changed settings: "
        + "; ".join(f"{k} {a!r} -> {b!r}" for k, a, b in changed),
        flush=True,
      )
    with io.atomic_path(saved) as tmp:  # replaced whole: other processes read it
      tmp.write_text(config.to_json_best_effort(indent=2))
  return resume


def open_log(path: pathlib.Path, start: int) -> TextIO:
  """metrics.jsonl for appending, holding only the records up to step `start` (all of them at a
  fresh start are dropped): an interrupted run logged steps after its last checkpoint, which the
  resumed run logs again."""
  kept = []
  if start and path.is_file():
    for line in path.read_text().splitlines():
      try:
        if json.loads(line)["step"] <= start:
          kept.append(line + "\n")
      except (ValueError, KeyError, TypeError):  # a line cut off by the interruption
        continue
  log = path.open("w")
  log.writelines(kept)
  log.flush()
  return log


def write_summary(
  workdir: pathlib.Path,
  config: ml_collections.ConfigDict,
  final_eval: dict,
  history: list,
  skipped: int,
) -> None:
  lines = [
    f"# Run summary: {workdir}",
    "",
    f"mode `{config.model.mode}`, data `{config.data.name}`, "
    f"{config.train.num_steps} steps, batch {config.train.batch_size}, "
    f"skipped steps {skipped}",
    "",
  ]
  lines += [
    f"Checkpoints are chosen (`best`) on the validation split: "
    f"{sources.describe_validation(config.data)}.",
    "",
  ]
  if final_eval:
    lines += [
      f"Validation at step {final_eval.get('step')} ({final_eval.get('num_images')} images):",
      "",
      "Final depth:",
      "",
      metrics.table(final_eval),
      "",
    ]
    if "coarse/metric/abs_rel" in final_eval:
      lines += ["Coarse depth:", "", metrics.table(final_eval, prefix="coarse/"), ""]
  if history:
    lines += [
      f"Last training loss: {history[-1]['loss']:.4f} ({history[-1]['steps_per_s']:.2f} steps/s)"
    ]
  with io.atomic_path(pathlib.Path(workdir) / "summary.md") as tmp:
    tmp.write_text("\n".join(lines) + "\n")
