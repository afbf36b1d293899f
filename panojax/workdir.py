"""A training run's workdir (panojax-train's output): finding and reading one (what
inference, evaluation and export use), and claiming and writing one (the training loop).

  workdir/config.json      the resolved config (what the predictor and evaluation build from)
  workdir/checkpoints/     orbax, `panojax.checkpoint`
  workdir/metrics.jsonl    one object per log step and per evaluation
  workdir/samples/         a panel per evaluation
  workdir/summary.md       the last evaluation's tables
  workdir/train.lock       held by the one panojax-train that owns the workdir (`owned`)
"""

import contextlib
import datetime
import fcntl
import json
import os
import pathlib
import socket
from collections.abc import Iterator
from typing import TextIO

import jax.numpy as jnp
import ml_collections
import numpy as np

from panojax import checkpoint, io, metrics
from panojax.configs.base import base_config
from panojax.data import sources


def find_workdir(path: str | pathlib.Path) -> pathlib.Path:
  """The workdir holding config.json, given it or its checkpoints/ folder."""
  path = pathlib.Path(path)
  for cand in (path, path.parent):
    if (cand / "config.json").is_file() and (cand / "checkpoints").is_dir():
      return cand
  raise FileNotFoundError(
    f"{path}: not a panojax workdir (expected config.json and checkpoints/ from panojax-train)"
  )


def saved_config(path: pathlib.Path) -> dict:
  """A run's config.json as a dict, with the fields panojax gained since the run was made at
  their defaults (a new field's default keeps the behaviour from before it)."""

  def fill(saved, defaults):
    for k, v in defaults.items():
      if k not in saved:
        saved[k] = v
      elif isinstance(v, dict) and isinstance(saved[k], dict):
        fill(saved[k], v)
    return saved

  try:
    saved = json.loads(path.read_text())
  except (UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(
      f"{path}: not a readable config ({e}); restore it from the run's start"
    ) from None
  if not isinstance(saved, dict):
    raise ValueError(f"{path}: not a config (a JSON object of settings)")
  return fill(saved, json.loads(base_config().to_json_best_effort()))


def load_config(workdir: str | pathlib.Path) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(saved_config(pathlib.Path(workdir) / "config.json"))


def eval_record(workdir: str | pathlib.Path, step: int) -> dict:
  """The validation metrics ("metric/..." and the other protocols' keys) that the run logged
  at `step` in metrics.jsonl; {} if it logged none there."""
  path = find_workdir(workdir) / "metrics.jsonl"
  found = {}
  if path.is_file():
    for line in path.read_text().splitlines():
      try:
        rec = json.loads(line)
      except json.JSONDecodeError:  # a line cut by a kill
        continue
      if rec.get("kind") == "eval" and rec.get("step") == step:
        found = {k: v for k, v in rec.items() if "/" in k}
  return found


@contextlib.contextmanager
def open_run(
  path: str | pathlib.Path,
  step: int | str | None = None,
  *,
  config: ml_collections.ConfigDict | None = None,
) -> Iterator[tuple[ml_collections.ConfigDict, checkpoint.Checkpoints, int]]:
  """Yields (config, Checkpoints, the chosen step) of a workdir (or its checkpoints/ folder);
  `step` as `Checkpoints.choose` takes it, checked before anything is read. `config`: the
  run's config as the caller already read it (`load_config`), else read here. The manager is
  closed after the block."""
  step = checkpoint.step_choice(step)
  workdir = find_workdir(path)
  config = load_config(workdir) if config is None else config
  ck = checkpoint.Checkpoints(
    workdir / "checkpoints", save_every=1, model_config=config.model.to_dict()
  )
  try:
    yield config, ck, ck.choose(step)
  finally:
    ck.close()


def jsonable(d: dict) -> dict:
  return {
    k: (
      float(v)
      if isinstance(v, (np.floating, np.integer, float, int, jnp.ndarray, np.ndarray))
      else v
    )
    for k, v in d.items()
  }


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
  changed = resume_changes(saved_config(saved), config) if steps_there and saved.is_file() else []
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


def kept_log_bytes(path: pathlib.Path, start: int) -> int:
  """The length of metrics.jsonl's first part that a run resumed at step `start` keeps: the
  whole records up to that step, which a run writes in step order. What follows (steps an
  interrupted run logged after its last checkpoint, which the resumed run logs again, and a
  line a kill cut short) is dropped."""
  if not start or not path.is_file():
    return 0
  kept = 0
  with path.open("rb") as f:
    for line in f:
      try:
        whole = line.endswith(b"\n") and json.loads(line)["step"] <= start
      except (ValueError, KeyError, TypeError):
        whole = False
      if not whole:
        break
      kept += len(line)
  return kept


def open_log(path: pathlib.Path, start: int) -> TextIO:
  """metrics.jsonl for appending, holding only the records up to step `start` (none at a
  fresh start). The file is cut at the end of its kept part and appended to, never rewritten:
  a kill, a signal or a full disk at any point leaves every record that was kept."""
  kept = kept_log_bytes(path, start)
  log = path.open("a" if kept else "w")
  log.truncate(kept)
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


LOCK = "train.lock"


class WorkdirInUse(RuntimeError):
  """Another training run holds the workdir."""


@contextlib.contextmanager
def owned(workdir: pathlib.Path) -> Iterator[None]:
  """Holds an exclusive `flock` on workdir/train.lock for the block: one training run per
  workdir. A second is refused (WorkdirInUse) naming the holder: its pid, host and start
  time, which the holder wrote into the file. The kernel drops the lock with its process,
  kill -9 included, so a killed run's lock never needs clearing. Readers (predict, evaluate,
  export) take no lock."""
  path = pathlib.Path(workdir) / LOCK
  fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
  try:
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      holder = os.pread(fd, 1024, 0).decode(errors="replace").strip() or "a process"
      raise WorkdirInUse(
        f"{workdir} is in use by another training run ({holder}); one run per workdir: wait "
        "for it, stop it, or train in another workdir"
      ) from None
    since = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}, since {since}\n".encode(), 0)
    yield
  finally:
    os.close(fd)  # releases the lock
