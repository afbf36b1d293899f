"""The training loop: `train(config, workdir)`.

A step whose loss or gradient is not finite leaves the state unchanged; the loop then stops
with a clear message (the last checkpoint on disk is the last good one), or counts and goes on
if `config.train.on_nonfinite == "skip"`. With several processes
(`parallel.maybe_initialize_distributed`), each host reads its own shard of the training data,
every host evaluates the whole validation split, and process 0 writes the run's files.

SIGTERM or SIGINT stops the run after the step in flight with a checkpoint of that exact state
(`training.preemption`): `train` then raises `Preempted`, a KeyboardInterrupt.

Between logs, evaluations and checkpoint saves the loop reads nothing back from the device:
steps are dispatched asynchronously, so the next batch is read, augmented and transferred
while a step runs; the steps' metrics are read at the next of those points.
"""

import contextlib
import dataclasses
import functools
import math
import pathlib
import time
from collections.abc import Callable

import jax
import ml_collections
from flax import nnx

from panojax import checkpoint, parallel, viz
from panojax import workdir as wd
from panojax.data import pipeline, sources
from panojax.models import panodepth
from panojax.training import checks, evaluation, preemption, writers
from panojax.training import state as state_lib
from panojax.training import step as step_lib


class NonFiniteLossError(FloatingPointError):
  pass


@dataclasses.dataclass(frozen=True)
class Schedule:
  """When the loop reads the device after step `done` (1-based): to log, to evaluate, or to
  save (`should_save`, the checkpoints' interval policy). The last step does all three."""

  total: int
  log_every: int
  eval_every: int
  should_save: Callable[..., bool]

  def last(self, done: int) -> bool:
    return done == self.total

  def log(self, done: int) -> bool:
    return done % self.log_every == 0 or self.last(done)

  def evaluate(self, done: int) -> bool:
    return done % self.eval_every == 0 or self.last(done)

  def save(self, done: int) -> bool:
    return self.should_save(done, force=self.last(done))

  def reads(self, done: int) -> bool:
    return self.log(done) or self.evaluate(done) or self.save(done)


class StepMetrics:
  """The dispatched steps' metrics, still on the device until `read` copies them in one
  transfer. It counts the skipped (non-finite) steps, and under `on_nonfinite="stop"` notes
  the first one in `stop_at`."""

  def __init__(self, on_nonfinite: str):
    self.on_nonfinite, self.pending, self.skipped, self.stop_at = on_nonfinite, [], 0, None

  def add(self, metrics: dict) -> None:
    self.pending.append(metrics)

  def read(self, done: int) -> dict | None:
    """The host metrics of step `done`, the last one dispatched (None if none is pending)."""
    first = done - len(self.pending) + 1
    host = jax.device_get(self.pending)
    self.pending = []
    for i, m in enumerate(host):
      if int(m["skipped"]):
        self.skipped += 1
        if self.on_nonfinite == "stop" and self.stop_at is None:
          self.stop_at = (first + i, float(m["loss"]))
    return host[-1] if host else None


def _read_finite(pending: StepMetrics, done: int, ckpt) -> dict | None:
  """`pending.read(done)`; raises NonFiniteLossError where it found a stopping step. Called
  before anything is logged, evaluated or saved, so no checkpoint follows such a step."""
  m = pending.read(done)
  if pending.stop_at:
    step, loss = pending.stop_at
    raise NonFiniteLossError(
      f"non-finite loss or gradient at step {step} (loss={loss}); the state was not updated "
      f"and the run stops. Last good checkpoint: step {ckpt.latest_step()} in "
      f"{ckpt.directory}. Set train.on_nonfinite='skip' to skip such steps instead."
    )
  return m


def _checkpoints(
  workdir: pathlib.Path, config: ml_collections.ConfigDict
) -> checkpoint.Checkpoints:
  tc = config.train
  return checkpoint.Checkpoints(
    workdir / "checkpoints",
    save_every=tc.checkpoint_every,
    keep_latest=tc.keep_latest,
    keep_best=tc.keep_best,
    writer=True,
    model_config=config.model.to_dict(),
  )


@dataclasses.dataclass
class RunResult:
  step: int
  final_eval: dict
  history: list
  workdir: pathlib.Path
  skipped_steps: int


def _train_data(config, proc, nproc):
  """(train iterator, validation source), checked before the run's first step."""
  src = sources.make_source(config.data, "train")
  if panodepth.MODES[config.model.mode].given_views and "views" not in src[0]:
    raise ValueError(
      f"model.mode='stereo' takes real extra views, and data {config.data.name!r}"
      " gives none: data.with_views=True for synthetic scenes, "
      "data.extra_views=('Up',) for 3D60"
    )
  ds = pipeline.train_dataset(
    src,
    batch_size=config.train.batch_size // nproc,
    seed=config.seed,
    augment=pipeline.augment_from_config(config.data.augment),
    shard_index=proc,
    shard_count=nproc,
  )
  return pipeline.to_iterator(ds, num_workers=config.data.num_workers), sources.make_source(
    config.data, "val"
  )


def _initial_state(config, ckpt, it, resume):
  """(graphdef, state, start step): the latest checkpoint's when resuming, else a fresh state
  (with `train.init_from`'s matching arrays)."""
  graphdef, state = state_lib.create_state(config)
  latest = ckpt.latest_step()
  if resume and latest is not None:
    state, data_state = ckpt.restore(latest, state_lib.abstract_state(config))
    it.set_state(data_state)
    return graphdef, state, latest
  for source_path in filter(None, config.train.init_from.split(",")):  # later ones win
    source, source_step = state_lib.warm_start_source(source_path)
    state, copied, n = state_lib.warm_start(state, source)
    print(
      f"init_from: {copied} of {n} state arrays from {source_path} (step {source_step})",
      flush=True,
    )
  return graphdef, state, 0


def _evaluate(config, eval_step, val_src, mesh, report, variables, step) -> dict:
  """The validation split's averaged metrics at `step`, logged with a panel of its first
  batch."""
  ds = pipeline.eval_dataset(val_src, batch_size=config.eval.batch_size)
  t0 = time.perf_counter()
  res, first = evaluation.evaluate(
    eval_step,
    variables,
    ds,
    mesh,
    config.eval.batch_size,
    max_batches=config.eval.max_batches,
    keep_first=True,
  )
  res = {"kind": "eval", "step": step, "seconds": time.perf_counter() - t0, **res}
  panel = None
  if first is not None and report.write:
    out, inp = first
    panel = viz.training_panel(inp, out, d_max=config.model.d_max)
  report.evaluation(res, panel)
  return res


def _save_and_stop(stop, ckpt, done, state, it, saved, timeout, notify):
  """Saves the state after step `done` (unless that step saved it), waits for the save (at
  most `timeout` seconds) and raises `preemption.Preempted`."""
  stop.stopping = True
  if not saved:
    ckpt.save(done, state, it.get_state(), force=True)  # no metrics: never a "best"
    notify("save", done)
  finished = preemption.wait_with_timeout(ckpt.wait, timeout)
  raise preemption.Preempted(stop.signum, done if finished else None, ckpt.directory)


def train(
  config: ml_collections.ConfigDict,
  workdir: str | pathlib.Path,
  *,
  resume: bool | None = None,
  max_steps: int | None = None,
  progress: bool = True,
  callback: Callable[[str, int], None] | None = None,
) -> RunResult:
  """Trains `config` in `workdir` (created); resumes from its latest checkpoint by default.

  resume: None resumes where there are checkpoints; False refuses a workdir that has some;
  True resumes if there are any. A resumed run may change any setting but config.model
  (`workdir.resume_changes`). Writes the files `panojax.workdir` lists. Each evaluation prints
  one line; without `progress` (a tqdm bar) so does each log step. `callback(event, step)` is
  called with "step" after each step is dispatched, "eval" as an evaluation starts and "save"
  after a save is started (it may still be writing). On SIGTERM or SIGINT the run saves the
  state after the step in flight, waits for the save (at most `train.save_on_signal_timeout`
  seconds, if set) and raises `preemption.Preempted`; running `train` again resumes there.
  The handlers are in place from start-up to the summary: a signal after the last step lets
  the run finish its evaluation, save and summary, then raises `Preempted` at that step.
  Process 0 owns the workdir while it trains (`workdir.owned`): a second run is refused.
  """
  stop = preemption.StopSignals()
  with stop:
    checks.check_config(config)  # nothing is written before the config and data are checked
    proc, nproc = jax.process_index(), jax.process_count()
    it, val_src = _train_data(config, proc, nproc)
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    with wd.owned(workdir) if proc == 0 else contextlib.nullcontext():
      result = _run(config, workdir, it, val_src, stop, resume, max_steps, progress, callback)
    if stop.signum is not None and nproc == 1:  # a signal after the last step: all is saved
      raise preemption.Preempted(stop.signum, result.step, workdir / "checkpoints")
  return result


def _run(config, workdir, it, val_src, stop, resume, max_steps, progress, callback) -> RunResult:
  """`train` in its owned workdir, under its signal handlers."""
  tc, proc = config.train, jax.process_index()
  resume = wd.claim(workdir, config, resume, write=proc == 0)
  mesh, ckpt = parallel.make_mesh(), _checkpoints(workdir, config)
  graphdef, state, start = _initial_state(config, ckpt, it, resume)
  state = parallel.replicate(state, mesh)
  steps = step_lib.train_steps(graphdef, config)
  eval_step = step_lib.eval_step(nnx.graphdef(nnx.merge(graphdef, state)[0]), config)
  coarse_steps = step_lib.coarse_only_steps(config)
  total = tc.num_steps if max_steps is None else min(tc.num_steps, max_steps)
  schedule = Schedule(total, tc.log_every, config.eval.every, ckpt.should_save)
  report = writers.RunReport(config, workdir, start, total, write=proc == 0, progress=progress)
  notify = callback or (lambda event, step: None)
  evaluate = functools.partial(_evaluate, config, eval_step, val_src, mesh, report)
  pending, history, last_eval, abandoned = StepMetrics(tc.on_nonfinite), [], {}, False
  try:
    for step in range(start, total):
      train_step = steps.coarse_only if step < coarse_steps else steps.full
      state, m = train_step(state, parallel.shard_batch(evaluation.model_inputs(next(it)), mesh))
      pending.add(m)
      done, saved = step + 1, False
      notify("step", done)
      if schedule.reads(done):  # else nothing is read: the next batch loads as this step runs
        m = _read_finite(pending, done, ckpt)
        if schedule.log(done):
          stage = "coarse" if step < coarse_steps else "full"
          rates = state_lib.learning_rates(config.optim, step, coarse_steps)
          history.append(report.train(done, m, skipped=pending.skipped, stage=stage, rates=rates))
        score = None
        if schedule.evaluate(done):
          notify("eval", done)
          last_eval = evaluate(state[0], done)
          score = {"abs_rel": float(last_eval.get("metric/abs_rel", math.inf))}
        saved = ckpt.save(done, state, it.get_state(), metrics=score, force=schedule.last(done))
        if saved:
          notify("save", done)
      report.advance()
      if done < total and stop.requested(done):
        _read_finite(pending, done, ckpt)  # a non-finite step still stops as one
        timeout = tc.get("save_on_signal_timeout")
        _save_and_stop(stop, ckpt, done, state, it, saved, timeout, notify)
    if not last_eval and start >= total:  # a finished run, resumed: evaluated again
      notify("eval", total)
      last_eval = evaluate(state[0], total)
  except preemption.Preempted as e:
    abandoned = e.step is None  # a save that outlived save_on_signal_timeout: not waited for
    raise
  finally:
    try:
      if not abandoned:
        ckpt.close()
    finally:
      report.close()
  if proc == 0:
    wd.write_summary(workdir, config, last_eval, history, pending.skipped)
  return RunResult(total, last_eval, history, workdir, pending.skipped)
