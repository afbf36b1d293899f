"""The training-side suites: train steps, checkpoint writes, data parallelism, and the real
datasets' input pipeline on fake trees of real-sized files."""

import json
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import Result


def time_train_step(step, state, batch, *, repeat):
  """Median ms of a donated `step(state, batch) -> (state, metrics)` after one warm-up call."""
  state, m = step(state, batch)
  jax.block_until_ready(m)
  times = []
  for _ in range(repeat):
    t = time.perf_counter()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t)
  return 1e3 * float(np.median(times))


def training_suite(quick=False):
  """Training throughput (examples/s) of the quickstart config, the input pipeline, and
  checkpoint saves (the quickstart and the paper models' train states)."""
  from panojax.configs import panodepth_3d60, quickstart, tiny

  qs = tiny.get_config("coarse") if quick else quickstart.get_config()
  spec = "tiny:coarse" if quick else "quickstart"
  out = _input_rows(qs, spec, batches=1 if quick else 10)
  out += _train_step_rows(qs, spec, repeat=1 if quick else 5)
  out += data_parallel_speedup(config=spec, repeat=1 if quick else 4)
  states = {spec: qs} if quick else {spec: qs, "paper": panodepth_3d60.get_config()}
  out += checkpoint_rows(states, repeat=1 if quick else 3)
  return out


def seconds_per_batch(ds, workers, batches):
  """Seconds per batch of a grain dataset through `workers` processes, after the first batch
  (workers started), over `batches` more (beyond those decoded ahead)."""
  from panojax.data import pipeline

  it = pipeline.to_iterator(ds, num_workers=workers)
  next(it)
  t0 = time.perf_counter()
  for _ in range(batches):
    next(it)
  dt = time.perf_counter() - t0
  it.close()  # the workers, before their files go with the caller's folder
  return dt / batches


def _input_rows(qs, name, batches):
  """The training pipeline's time per batch of `qs`'s data, with 0 and 2 grain workers."""
  from panojax.data import pipeline, sources

  out = []
  src = sources.make_source(qs.data, "train")
  for workers in (0, 2):
    ds = pipeline.train_dataset(
      src, batch_size=qs.train.batch_size, seed=0, augment=pipeline.Augment()
    )
    dt = seconds_per_batch(ds, workers, batches)
    out.append(
      Result(
        f"input pipeline {name} ({workers} workers)",
        1e3 * dt,
        extra={"examples_per_s": round(qs.train.batch_size / dt, 1)},
      )
    )
  return out


def _train_step_rows(qs, name, repeat):
  from panojax.data import pipeline, sources
  from panojax.training import state as state_lib
  from panojax.training import step as step_lib

  src = sources.make_source(qs.data, "train")
  graphdef, state = state_lib.create_state(qs)
  step = step_lib.make_train_step(graphdef, qs)
  batch = next(
    pipeline.to_iterator(pipeline.train_dataset(src, batch_size=qs.train.batch_size, seed=0))
  )
  batch = {k: jnp.asarray(v) for k, v in batch.items() if k in ("rgb", "depth", "mask")}
  ms = time_train_step(step, state, batch, repeat=repeat)
  h, b = qs.data.height, qs.train.batch_size
  return [
    Result(
      f"train step {name} ({qs.model.mode}, {h}x{2 * h}, batch {b})",
      ms,
      extra={"examples_per_s": round(b / (ms / 1e3), 2)},
    )
  ]


def checkpoint_rows(configs, repeat=3):
  """Synchronous saves (median of `repeat`, after one) and a restore of each config's fresh
  train state as `panojax.checkpoint` writes it (packed), and the saves with one orbax array
  per leaf (orbax's StandardCheckpointHandler) for comparison."""
  from panojax.training import state as state_lib

  return [
    r
    for name, config in configs.items()
    for r in _checkpoint_rows(name, state_lib.create_state(config)[1], repeat)
  ]


def _checkpoint_rows(name, state, repeat):
  import pathlib
  import tempfile

  import orbax.checkpoint as ocp

  from panojax import checkpoint

  def timed(save):  # seconds of each of the repeat + 1 calls save(i)
    times = []
    for i in range(repeat + 1):
      t = time.perf_counter()
      save(i)
      times.append(time.perf_counter() - t)
    return times

  leaves = jax.tree.leaves(state)
  size = {"arrays": len(leaves), "MB": round(sum(np.asarray(x).nbytes for x in leaves) / 1e6, 1)}

  def row(label, times, **extra):  # the median and fastest after the first call
    return Result(
      label,
      1e3 * float(np.median(times[1:])),
      min_ms=1e3 * min(times[1:]),
      extra={**size, "first_save_s": round(times[0], 2), **extra},
    )

  with tempfile.TemporaryDirectory() as d:
    d = pathlib.Path(d)
    ck = checkpoint.Checkpoints(d / "packed", save_every=1, async_save=False)
    packed = timed(lambda i: ck.save(i, state, {}))
    t = time.perf_counter()
    ck.restore(repeat, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state))
    restore_s = time.perf_counter() - t
    ck.close()
    per_leaf = ocp.Checkpointer(ocp.StandardCheckpointHandler())
    orbax_times = timed(
      lambda i: per_leaf.save(d / f"per_leaf_{i}", args=ocp.args.StandardSave(state))
    )
    per_leaf.close()
  return [
    row(f"checkpoint save {name} state, packed", packed, restore_s=round(restore_s, 2)),
    row(f"checkpoint save {name} state, one orbax array per leaf", orbax_times),
  ]


def data_parallel_speedup(devices=2, config="quickstart", repeat=4):
  """The train step of the packaged `config` on a 1-device and a `devices`-device mesh of
  forced host devices (a child process: the device count is fixed at jax start-up), same
  global batch."""
  import subprocess

  env = dict(
    os.environ,
    XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
    + f" --xla_force_host_platform_device_count={devices}",
  )
  code = (
    "from benchmarks import training_suites; "
    f"training_suites._data_parallel_child({config!r}, {repeat})"
  )
  r = subprocess.run(
    [sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=str(_repo_root())
  )
  if r.returncode:
    raise RuntimeError(f"data-parallel benchmark failed:\n{r.stderr[-2000:]}")
  res = json.loads(r.stdout.strip().splitlines()[-1])
  one, many = res["1"], res[str(devices)]
  return [
    Result(f"train step {config}, 1 host device", one),
    Result(
      f"train step {config}, {devices} host devices (data parallel)",
      many,
      extra={"speedup": round(one / many, 2)},
    ),
  ]


def _repo_root():
  return pathlib.Path(__file__).resolve().parents[1]


def _data_parallel_child(config, repeat):
  from panojax import cpu_setup

  cpu_setup.apply()
  from panojax import configs, parallel
  from panojax.data import synthetic
  from panojax.training import state as state_lib
  from panojax.training import step as step_lib

  qs = configs.load(config)
  ds = synthetic.SyntheticScenes(
    seed=5, height=qs.data.height, width=2 * qs.data.height, length=qs.train.batch_size
  )
  batch = {k: np.stack([ds[i][k] for i in range(len(ds))]) for k in ("rgb", "depth", "mask")}
  res = {}
  for n in (1, jax.device_count()):
    mesh = jax.make_mesh(
      (n,), ("data",), devices=jax.devices()[:n], axis_types=(jax.sharding.AxisType.Auto,)
    )
    graphdef, state = state_lib.create_state(qs)
    state = parallel.replicate(state, mesh)
    step = step_lib.make_train_step(graphdef, qs)
    res[str(n)] = time_train_step(step, state, parallel.shard_batch(batch, mesh), repeat=repeat)
  print(json.dumps(res))


# What one GPU's paper-scale training step would consume, for the input suite's comparison: an
# assumed 0.5 s per step of the paper model at 256x512, batch 8 (an A100-class GPU in float32;
# the figure is an assumption, not a measurement), i.e. 16 examples/s.
GPU_STEP_EXAMPLES_PER_S = 8 / 0.5


def _fake_tree(root, n, rng, small=False):
  """`n` panoramas of 3D60 (512x256 PNG + EXR) and of Stanford2D3D (4096x2048 PNGs, uint16
  depth) under root, with their split list (`small`: 64x128 files); returns (3D60 list,
  Stanford2D3D root)."""
  from tests import fake_datasets

  size_3d60, size_s2d3d = ((32, 64), (32, 64)) if small else ((256, 512), (2048, 4096))
  _, lines = fake_datasets.write_3d60(
    root / "3d60", rng, n, views=("Left_Down",), size=size_3d60, invalid=False
  )
  (root / "3d60" / "train.txt").write_text("\n".join(lines) + "\n")
  fake_datasets.write_stanford2d3d(
    root / "s2d3d", rng, ("area_1",), size=size_s2d3d, per_area=n, smooth=True, blank_rows=0
  )
  return root / "3d60" / "train.txt", root / "s2d3d"


def world_rows(quick=False, height=128, batch_size=8):
  """Examples/s of the embedded worlds through the training pipeline (render, augment, batch)
  at `height`, with 0 and 2 grain workers: the basic world with today's augmentation, the
  varied world with the camera imperfections on."""
  from panojax.data import pipeline, synthetic

  if quick:
    height, batch_size = 32, 2
  cameras = pipeline.Augment(white_balance=0.1, blur=0.3, noise=0.02, jpeg=0.3)
  out = []
  for world, augment in (("basic", pipeline.Augment()), ("varied", cameras)):
    src = synthetic.SyntheticScenes(seed=0, height=height, width=2 * height, world=world)
    for workers in (0, 2):
      ds = pipeline.train_dataset(src, batch_size=batch_size, seed=0, augment=augment)
      dt = seconds_per_batch(ds, workers, 1 if quick else 4)
      out.append(
        Result(
          f"input synthetic {world} ({2 * height}x{height}), {workers} workers",
          1e3 * dt,
          extra={"examples_per_s": round(batch_size / dt, 1)},
        )
      )
      print(f"  {out[-1].name}: {out[-1].extra['examples_per_s']} examples/s", flush=True)
  return out


def input_suite(quick=False, n=12, batch_size=8):
  """Examples/s of the embedded worlds (`world_rows`), and of each real reader through the
  training pipeline (decode, resize to 256x512, augment, batch) on a fake tree of real-sized
  files, with 0 and 2 grain workers, next to what one paper-scale GPU step would consume
  (`GPU_STEP_EXAMPLES_PER_S`, an assumption); and Stanford2D3D's from a warm `cache_dir`."""
  import tempfile

  from panojax.data import pipeline, stanford2d3d, threed60

  out = world_rows(quick)
  if quick:
    n, batch_size = 2, 1
  with tempfile.TemporaryDirectory() as tmp:
    split, s2d3d = _fake_tree(pathlib.Path(tmp), n, np.random.default_rng(0), small=quick)
    cache = pathlib.Path(tmp) / "cache"
    small, large = ("64x32", "64x32") if quick else ("512x256", "4096x2048")
    readers = {
      f"3D60 ({small} PNG + EXR)": lambda: threed60.ThreeD60(split.parent, split),
      f"Stanford2D3D ({large} PNGs)": lambda: stanford2d3d.Stanford2D3D(
        s2d3d, "all", areas=("area_1",)
      ),
      "Stanford2D3D, data.cache_dir warm": lambda: stanford2d3d.Stanford2D3D(
        s2d3d, "all", areas=("area_1",), cache_dir=cache
      ),
    }
    for name, make in readers.items():
      src = make()
      if src.cache_dir is not None:
        for i in range(len(src)):  # the first epoch, which fills the cache
          src[i]
      for workers in (0, 2):
        ds = pipeline.train_dataset(src, batch_size=batch_size, seed=0, augment=pipeline.Augment())
        dt = seconds_per_batch(ds, workers, 1 if quick else 6)
        rate = batch_size / dt
        out.append(
          Result(
            f"input {name}, {workers} workers",
            1e3 * dt,
            extra={"examples_per_s": round(rate, 1), "gpu_step_needs": GPU_STEP_EXAMPLES_PER_S},
          )
        )
        print(f"  {out[-1].name}: {rate:.1f} examples/s", flush=True)
  return out
