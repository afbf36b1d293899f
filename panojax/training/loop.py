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

import dataclasses
import json
import math
import os
import pathlib
import time
from collections.abc import Callable

import jax
import ml_collections
from flax import nnx

from panojax import checkpoint, io, parallel, viz
from panojax import workdir as wd
from panojax.data import pipeline, sources
from panojax.models import panodepth
from panojax.training import checks, evaluation, preemption, writers
from panojax.training import state as state_lib
from panojax.training import step as step_lib


class NonFiniteLossError(FloatingPointError):
  pass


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
  for source_dir in filter(None, config.train.init_from.split(",")):  # later ones win
    _, _, source, source_step = state_lib.load_state(source_dir)
    state, copied, n = state_lib.warm_start(state, source)
    print(
      f"init_from: {copied} of {n} state arrays from {source_dir} (step {source_step})", flush=True
    )
  return graphdef, state, 0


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

  resume: None resumes where there are checkpoints; False refuses a workdir that has some (a
  fresh run would mix with them); True resumes if there are any. A resumed run may change any
  setting but config.model (see `workdir.resume_changes`). Writes the files `panojax.workdir`
  lists; returns a `RunResult`. Each evaluation prints one summary line; without `progress`
  (a tqdm bar) each log step prints a plain line. `callback(event, step)`, if given, is
  called with "step" after each step is dispatched, "eval" as an evaluation starts and "save"
  after a checkpoint save is started (it may still be writing).

  On SIGTERM or SIGINT (in the main thread) the run saves the state after the step in flight,
  waits for the save (at most `train.save_on_signal_timeout` seconds, if set) and raises
  `preemption.Preempted`; running `train` again resumes from that step.
  """
  checks.check_config(config)  # nothing is written before the config and data are checked
  tc = config.train
  if tc.batch_size % jax.device_count():
    raise ValueError(
      f"train.batch_size {tc.batch_size} must be divisible by the {jax.device_count()} devices"
    )
  proc, nproc = jax.process_index(), jax.process_count()
  it, val_src = _train_data(config, proc, nproc)
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  resume = wd.claim(workdir, config, resume, write=proc == 0)
  mesh = parallel.make_mesh()
  ckpt = checkpoint.Checkpoints(
    workdir / "checkpoints",
    save_every=tc.checkpoint_every,
    keep_latest=tc.keep_latest,
    keep_best=tc.keep_best,
    writer=True,
  )
  graphdef, state, start = _initial_state(config, ckpt, it, resume)
  state = parallel.replicate(state, mesh)
  steps = step_lib.train_steps(graphdef, config)
  eval_step = step_lib.eval_step(nnx.graphdef(nnx.merge(graphdef, state)[0]), config)
  coarse_steps = tc.coarse_only_steps if panodepth.MODES[config.model.mode].staged else 0
  total = tc.num_steps if max_steps is None else min(tc.num_steps, max_steps)
  history, skipped, last_eval = [], 0, {}
  log = wd.open_log(workdir / "metrics.jsonl", start) if proc == 0 else open(os.devnull, "w")
  writer = writers.make_writer(config, workdir, write=proc == 0)
  writer.hparams(config.to_dict())

  def say(line):
    (bar.write if bar is not None else print)(line)

  def notify(event, step):
    if callback is not None:
      callback(event, step)

  def run_eval(step):
    notify("eval", step)
    ds = pipeline.eval_dataset(val_src, batch_size=config.eval.batch_size)
    t0 = time.perf_counter()
    res, first = evaluation.evaluate(
      eval_step,
      state[0],
      ds,
      mesh,
      config.eval.batch_size,
      max_batches=config.eval.max_batches,
      keep_first=True,
    )
    res = {"kind": "eval", "step": step, "seconds": time.perf_counter() - t0, **res}
    log.write(json.dumps(wd.jsonable(res)) + "\n")
    log.flush()
    if proc == 0:
      say(evaluation.summary_line(res))
    writer.scalars(step, {f"val/{k}": v for k, v in res.items() if "/" in k})
    if first is not None and proc == 0:
      out, inp = first
      panel = viz.training_panel(inp, out, d_max=config.model.d_max)
      io.write_image(workdir / "samples" / f"step_{step:07d}.png", panel)
      writer.image(step, "val/sample", panel)
    return res

  bar = None
  if progress and proc == 0:
    from tqdm import tqdm

    bar = tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
  t_last, n_last = time.perf_counter(), start
  pending = []  # the steps' metrics still on the device, read at the next flush

  def flush(done):
    """Reads the pending steps' metrics (one transfer); stops at the first non-finite step
    under on_nonfinite="stop". Called before anything is logged, evaluated or saved, so no
    checkpoint is written after a stopping step."""
    nonlocal skipped
    first = done - len(pending) + 1
    host = jax.device_get(pending)
    pending.clear()
    for i, m in enumerate(host):
      if int(m["skipped"]):
        skipped += 1
        if tc.on_nonfinite == "stop":
          raise NonFiniteLossError(
            f"non-finite loss or gradient at step {first + i} (loss={float(m['loss'])}); "
            f"the state was not updated and the run stops. Last good checkpoint: step "
            f"{ckpt.latest_step()} in {ckpt.directory}. Set train.on_nonfinite='skip' to "
            "skip such steps instead."
          )
    return host[-1] if host else None

  stop = preemption.StopSignals()
  abandoned = False  # a save on a signal that outlived save_on_signal_timeout

  def stop_after(done, saved):
    """Saves the state after step `done` (unless this step saved it), waits, raises."""
    nonlocal abandoned
    flush(done)  # a non-finite step still stops the run as a non-finite step
    stop.stopping = True
    if not saved:
      ckpt.save(done, state, it.get_state(), force=True)  # no metrics: never a "best"
      notify("save", done)
    finished = preemption.wait_with_timeout(ckpt.wait, tc.get("save_on_signal_timeout"))
    abandoned = not finished
    raise preemption.Preempted(stop.signum, done if finished else None, ckpt.directory)

  try:
    with stop:
      for step in range(start, total):
        batch = evaluation.model_inputs(next(it))
        state, m = steps[step < coarse_steps](state, parallel.shard_batch(batch, mesh))
        pending.append(m)
        done = step + 1
        notify("step", done)
        log_now = done % tc.log_every == 0 or done == total
        eval_now = done % config.eval.every == 0 or done == total
        saved = False
        if log_now or eval_now or ckpt.should_save(done, force=done == total):
          m = flush(done)
          if log_now:
            now = time.perf_counter()
            rate = (done - n_last) / max(now - t_last, 1e-9)
            t_last, n_last = now, done
            rec = {
              "kind": "train",
              "step": done,
              "steps_per_s": rate,
              "skipped_total": skipped,
              "stage": "coarse" if step < coarse_steps else "full",
              **{k: float(v) for k, v in m.items()},
            }
            history.append(rec)
            log.write(json.dumps(rec) + "\n")
            log.flush()
            rates = state_lib.learning_rates(config.optim, step, coarse_steps)
            writer.scalars(
              done,
              {**{f"train/{k}": v for k, v in m.items()}, "train/steps_per_s": rate}
              | {f"train/lr_{k}": v for k, v in rates.items()},
            )
            if bar is not None:
              bar.set_postfix(loss=f"{rec['loss']:.4f}", sps=f"{rate:.2f}")
            elif proc == 0:
              print(f"step {done}/{total}: loss {rec['loss']:.4f}, {rate:.2f} steps/s", flush=True)
          metrics_for_ckpt = None
          if eval_now:
            last_eval = run_eval(done)
            metrics_for_ckpt = {"abs_rel": float(last_eval.get("metric/abs_rel", math.inf))}
          saved = ckpt.save(
            done, state, it.get_state(), metrics=metrics_for_ckpt, force=done == total
          )
          if saved:
            notify("save", done)
        if bar is not None:
          bar.update(1)
        if done < total and stop.requested(done):
          stop_after(done, saved)
        # else nothing was read from the device: the next batch loads while this step runs
    if not last_eval and start >= total:  # a finished run, resumed: evaluated again
      last_eval = run_eval(total)
  finally:
    if bar is not None:
      bar.close()
    if not abandoned:
      ckpt.close()
    log.close()
    writer.close()
  if proc == 0:
    wd.write_summary(workdir, config, last_eval, history, skipped)
  return RunResult(total, last_eval, history, workdir, skipped)
