"""Runs the ablations' rows over seeds, resumably, and keeps each result as a small JSON file.

A suite (experiments/ablations.py `SUITES`) names its rows and seeds. One row at one seed
trains in `workdir/rows/ROW/seedS/` (a bin/train.py workdir, resumed if cut off), is evaluated
on the test split, and leaves `results/ROW/seedS.json`: the per-image test metrics (both
protocols, the final and the coarse depth), the median protocol pooled over pairs of images as
the paper's code computes it, the training curve, the steps, the seconds, the machine and the
share of its CPU time that a virtual machine's host stole. A row/seed whose result exists is
never run again, so the suites run in pieces; a row shared by several suites is trained once.
`python bin/report.py` builds REPORT.md from the results alone.
"""

import importlib.metadata
import json
import os
import pathlib
import platform
import time

import numpy as np

from experiments.ablations import with_steps

PAIR = 2  # the paper's evaluation batch: the median scale is shared by 2 images
PIECE = f"{platform.node()}-{os.getpid()}-{int(time.time())}"  # this run of the suites


def result_path(results, row, seed):
  return pathlib.Path(results) / row / f"seed{seed}.json"


def load_result(results, row, seed):
  path = result_path(results, row, seed)
  return json.loads(path.read_text()) if path.is_file() else None


def machine():
  """The CPU model, core count and the versions that decide which XLA:CPU kernels run."""
  cpu = platform.processor() or platform.machine()
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("model name"):
        cpu = line.split(":", 1)[1].strip()
        break
  except OSError:
    pass
  versions = {}
  for name in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "grain", "numpy"):
    try:
      versions[name] = importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
      versions[name] = None
  return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), **versions}


def cpu_ticks():
  """(steal, total) clock ticks of all CPUs since boot (Linux /proc/stat), or None elsewhere.
  Steal is the time a virtual machine's host ran something else: it stretches wall time
  without the run doing less work, so the results record its share."""
  try:
    fields = pathlib.Path("/proc/stat").read_text().split("\n", 1)[0].split()
  except OSError:
    return None
  if fields[:1] != ["cpu"] or len(fields) < 9:
    return None
  ticks = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
  return ticks[7], sum(ticks)


def steal_share(before, after):
  """The share of CPU time stolen by the host between two `cpu_ticks()` (None if unknown)."""
  if before is None or after is None or after[1] <= before[1]:
    return None
  return round((after[0] - before[0]) / (after[1] - before[1]), 3)


def _rounded(values):
  return [float(f"{v:.7g}") for v in np.asarray(values, np.float64).ravel()]


def test_metrics(row_workdir):
  """{"per_image": {key: [N]}, "pair_median": {metric: [N / 2]}} of a row's latest checkpoint
  on the test split. Keys as the eval step's ("metric/abs_rel", "coarse/median/rmse", ...);
  pair_median scales each consecutive pair of test images by one median ratio and averages
  over their valid pixels together (a pair's two images stacked into one image)."""
  import jax.numpy as jnp

  from panojax import metrics
  from panojax.training import evaluation
  from panojax.training import step as step_lib

  run = evaluation.open_for_eval(row_workdir)
  config = run.config
  if config.eval.batch_size % PAIR:
    raise ValueError(
      f"eval.batch_size {config.eval.batch_size}: the pair protocol needs a multiple of {PAIR}"
    )
  per_image, pairs = {}, {}
  for inputs, outputs, values in run.batches("test"):
    for k, v in values.items():
      per_image.setdefault(k, []).extend(_rounded(v))
    out = outputs()
    n = len(inputs["rgb"]) // PAIR * PAIR
    for key, prefix in step_lib.scored_outputs(config.model.mode).items():
      for i in range(0, n, PAIR):
        stack = lambda x, i=i: jnp.concatenate(list(x[i : i + PAIR]), axis=0)
        mask = inputs.get("mask")
        m = metrics.image_metrics(
          stack(out[key]),
          stack(inputs["depth"]),
          mask=None if mask is None else stack(mask),
          d_min=config.eval.d_min,
          d_max=config.eval.d_max,
          protocol="median",
        )
        for name, value in m.items():
          pairs.setdefault(f"{prefix}{name}", []).extend(_rounded(value))
  return {"per_image": per_image, "pair_median": pairs}


def training_curve(row_workdir):
  """{"train": [[step, loss, seconds]], "val": [[step, abs_rel, coarse abs_rel or None]]}
  from metrics.jsonl; seconds count training only (the steps' rates)."""
  train, val, seconds, last = [], [], 0.0, 0
  path = pathlib.Path(row_workdir) / "metrics.jsonl"
  for line in path.read_text().splitlines():
    rec = json.loads(line)
    if rec.get("kind") == "train":
      seconds += (rec["step"] - last) / max(rec["steps_per_s"], 1e-12)
      last = rec["step"]
      train.append([rec["step"], float(f"{rec['loss']:.6g}"), round(seconds, 2)])
    elif rec.get("kind") == "eval":
      coarse = rec.get("coarse/metric/abs_rel")
      val.append(
        [
          int(rec["step"]),
          float(f"{rec['metric/abs_rel']:.6g}"),
          None if coarse is None else float(f"{coarse:.6g}"),
        ]
      )
  return {"train": train, "val": val}


def step_seconds(result):
  """The training time of a result's steps (from its curve; evaluations left out)."""
  return result["curve"]["train"][-1][2]


def wall_time_steps(row, seed, other, results):
  """The steps that give `row` the training time of row `other` at `seed`: its time over the
  step time of the row that `row` equals but for its length (`row` less its "_time" suffix).
  Both results must come from this piece of work (this process), so the pair is timed on one
  machine with nothing between; otherwise ValueError says which results to remove."""
  base = row.removesuffix("_time")
  found = {r: load_result(results, r, seed) for r in (other, base)}
  stale = [r for r, res in found.items() if res is None or res.get("piece") != PIECE]
  if stale:
    raise ValueError(
      f"{row} seed {seed}: an equal-wall-time row needs {' and '.join(found)} timed in the "
      f"same run of the suite; remove "
      + ", ".join(str(result_path(results, r, seed)) for r in stale)
      + " and run the suite again"
    )
  per_step = step_seconds(found[base]) / found[base]["steps"]
  return max(1, round(step_seconds(found[other]) / per_step))


def run_row(row, seed, config, workdir, results, *, progress=True):
  """Trains `row` at `seed` (resuming a partial run), evaluates it on the test split and
  writes its result file; returns the result."""
  from flax import nnx

  from panojax import checkpoint, inference, io, training
  from panojax.models import panodepth

  config = config.copy_and_resolve_references()
  config.seed = seed  # the initialisation and the data order
  d = pathlib.Path(workdir) / "rows" / row / f"seed{seed}"
  start = config.get("ablation_from")
  if start:  # a row that continues other rows' runs at the same seed
    rows = pathlib.Path(workdir) / "rows"
    config.train.init_from = ",".join(str(rows / r / f"seed{seed}") for r in start.split(","))
  if config.get("ablation_wall_time_of"):
    with_steps(config, wall_time_steps(row, seed, config.ablation_wall_time_of, results))
  # A resumed run's steps up to its checkpoint count too (their time from its log).
  saved = checkpoint.saved_steps(d / "checkpoints")
  log = (d / "metrics.jsonl").is_file()
  earlier = [r for r in training_curve(d)["train"] if r[0] <= saved[-1]] if saved and log else []
  t0 = time.perf_counter() - (earlier[-1][2] if earlier else 0.0)
  ticks = cpu_ticks()
  training.train(config, d, progress=progress)
  t1 = time.perf_counter()
  steal = steal_share(ticks, cpu_ticks())
  test = test_metrics(d)
  t2 = time.perf_counter()
  model = nnx.merge(*inference.abstract_model(config.model))
  result = {
    "row": row,
    "seed": seed,
    "steps": int(config.train.num_steps),
    "params": panodepth.num_params(model),
    "train_seconds": round(t1 - t0, 1),
    "eval_seconds": round(t2 - t1, 1),
    "machine": machine(),
    "cpu_steal": steal,  # of this run's training (after a resume: of its last part)
    "piece": PIECE,
    "curve": training_curve(d),
    **test,
  }
  io.write_json(result_path(results, row, seed), result)
  return result


def run_suite(
  name,
  suite,
  row_config,
  workdir,
  results,
  *,
  run=None,
  log=print,
  skip=(),
  max_runs=None,
  progress=True,
):
  """Runs every row/seed of `suite` that has no result yet (but the rows in `skip`), in the
  order seed-major (every row at the first seed, then the second, ...), so that a suite cut
  off early has paired seeds; returns the number of row/seeds run. `run(row, seed)` runs
  one (default: `run_row`); `max_runs` stops after that many."""
  run = run or (
    lambda row, seed: run_row(row, seed, row_config(row), workdir, results, progress=progress)
  )
  done = 0
  for seed in suite["seeds"]:
    for row in suite["rows"]:
      if row in skip or load_result(results, row, seed) is not None:
        continue
      if max_runs is not None and done >= max_runs:
        return done
      log(f"[{name}] {row} seed {seed}: training ...")
      t0 = time.perf_counter()
      res = run(row, seed)
      done += 1
      abs_rel = np.mean(res["per_image"]["metric/abs_rel"])
      log(f"[{name}] {row} seed {seed}: Abs Rel {abs_rel:.4f} ({time.perf_counter() - t0:.0f} s)")
  return done
