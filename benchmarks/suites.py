"""Benchmark helpers and suites behind `bin/bench.py` (wall time after warm-up, compile time,
XLA's FLOP count and memory estimate). Times are medians, with the fastest call next to them
(on a shared machine the same call varies by up to 1.5x within minutes, and the fastest is
the closest to what the code itself costs); compare ratios within one run. Each timed row
notes the process's page faults and CPU seconds per call."""

import dataclasses
import json
import os
import pathlib
import platform
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass
class Result:
  name: str
  ms: float  # median wall time of one call after warm-up
  compile_s: float | None = None
  gflop: float | None = None  # XLA cost analysis
  peak_mb: float | None = None  # XLA memory analysis: arguments + outputs + temporaries
  extra: dict = dataclasses.field(default_factory=dict)
  matmul_gflops: float | None = None  # the practical peak, timed with this row's calls
  min_ms: float | None = None  # the fastest of the timed calls
  # The process's minor page faults and user + system CPU seconds per timed call: many faults
  # point at the allocator, more CPU for the same work at the machine.
  faults_per_call: float | None = None
  cpu_s_per_call: float | None = None

  @property
  def gflops(self):
    return None if self.gflop is None else self.gflop / (self.ms / 1e3)

  @property
  def pct_of_matmul(self):
    """Achieved GFLOP/s as a percentage of the matmul rate timed with this row's calls (see
    `time_jitted`; the machine's speed drifts by up to 2x within minutes, so a rate from
    another moment of the run would not be comparable)."""
    if self.gflops is None or not self.matmul_gflops:
      return None
    return 100.0 * self.gflops / self.matmul_gflops


def _block(x):
  return jax.tree.map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)


_INTERLEAVE_S = 0.25


def time_jitted(name, fn, *args, repeat=5, warmup=1, min_time=0.5, vs_matmul=True, **extra):
  """Compiles `jax.jit(fn)` for `args`, then times it; returns a `Result`. Where `vs_matmul`
  and XLA counts FLOPs, the row gets the matmul rate of its own minutes: one matmul call after
  each timed call of `_INTERLEAVE_S` or more (outside its time, page faults and CPU seconds),
  or, for faster rows, 5 calls right after the row (the 2048² matmul's 48 MB would evict the
  next call's inputs from the caches; for such rows the drift within the row is small)."""
  jitted = jax.jit(fn)
  t0 = time.perf_counter()
  compiled = jitted.lower(*args).compile()
  compile_s = time.perf_counter() - t0
  gflop = peak = None
  try:
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    gflop = float(cost.get("flops", 0.0)) / 1e9 or None
  except Exception:  # noqa: BLE001 - cost analysis is best effort on some backends
    pass
  peak = compiled_peak_mb(compiled)
  matmul = _Matmul() if gflop and vs_matmul else None
  for _ in range(warmup):
    _block(compiled(*args))
  times, faults, cpu_s = [], 0, 0.0
  start = time.perf_counter()
  while len(times) < repeat or (time.perf_counter() - start < min_time and len(times) < 100):
    before = resource.getrusage(resource.RUSAGE_SELF)
    t = time.perf_counter()
    _block(compiled(*args))
    times.append(time.perf_counter() - t)
    after = resource.getrusage(resource.RUSAGE_SELF)
    faults += after.ru_minflt - before.ru_minflt
    cpu_s += (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    if matmul is not None and times[-1] >= _INTERLEAVE_S:
      matmul.call()
  if matmul is not None and not matmul.times:
    for _ in range(5):
      matmul.call()
  return Result(
    name,
    1e3 * float(np.median(times)),
    compile_s,
    gflop,
    peak,
    extra,
    matmul.rate() if matmul is not None else None,
    min_ms=1e3 * min(times),
    faults_per_call=faults / len(times),
    cpu_s_per_call=cpu_s / len(times),
  )


class _Matmul:
  """An n x n float32 matmul, compiled and warmed up once per n; `call()` times one call,
  `rate()` is the GFLOP/s of the median call so far."""

  _compiled = {}

  def __init__(self, n=2048):
    self.n, self.times = n, []
    if n not in self._compiled:
      a = jnp.ones((n, n), jnp.float32)
      f = jax.jit(lambda x, y: x @ y).lower(a, a).compile()
      _block(f(a, a))
      self._compiled[n] = (f, a)

  def call(self):
    f, a = self._compiled[self.n]
    t = time.perf_counter()
    _block(f(a, a))
    self.times.append(time.perf_counter() - t)

  def rate(self):
    return 2 * self.n**3 / 1e9 / float(np.median(self.times))


def compiled_peak_mb(compiled):
  """XLA's memory estimate of a compiled function (arguments + outputs + temporaries), MiB."""
  try:
    mem = compiled.memory_analysis()
    return (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes) / 2**20
  except Exception:  # noqa: BLE001 - memory analysis is best effort on some backends
    return None


def process_peak_rss_mb():
  """The peak resident memory of this process so far (MiB)."""
  kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
  return kb / 2**20 if sys.platform == "darwin" else kb / 2**10  # bytes on macOS


def matmul_peak(n=2048):
  """The practical float32 peak: a large matmul, GFLOP/s."""
  a = jnp.ones((n, n), jnp.float32)
  r = time_jitted(f"matmul {n}x{n} f32", lambda x, y: x @ y, a, a, vs_matmul=False)
  r.gflop = 2 * n**3 / 1e9
  return r


def foundation_suite():
  """DIBR (3 views) and the variance cost volume (issue 2 targets)."""
  from panojax import dibr, swl

  out = []
  ts = dibr.vertical_translations([-0.24, 0.24, 0.4])
  rng = np.random.default_rng(0)
  for h in (256, 512):
    image = jnp.asarray(rng.uniform(size=(h, 2 * h, 3)), jnp.float32)
    depth = jnp.asarray(rng.uniform(0.5, 8.0, (h, 2 * h)), jnp.float32)
    fwd = lambda im, d: dibr.render_views(im, d, ts)
    out.append(time_jitted(f"render_views 3 views {h}x{2 * h} fwd", fwd, image, depth))
    loss = lambda im, d: jnp.sum(dibr.render_views(im, d, ts)[0] ** 2)
    out.append(
      time_jitted(
        f"render_views 3 views {h}x{2 * h} fwd+bwd", jax.grad(loss, argnums=(0, 1)), image, depth
      )
    )
  h, w, d, c = 64, 128, 48, 32
  ref = jnp.asarray(rng.normal(size=(h, w, c)), jnp.float32)
  src = jnp.asarray(rng.normal(size=(3, h, w, c)), jnp.float32)
  baselines = jnp.asarray([-0.24, 0.24, 0.4], jnp.float32)
  planes = swl.hypothesis_planes(0.2, 8.0, d)
  for mode in ("linear", "exact"):
    vol = lambda r, s, m=mode: swl.variance_cost_volume(r, s, baselines, planes, mode=m)
    out.append(time_jitted(f"variance_cost_volume {h}x{w}x{d}x{c} M=3 {mode} fwd", vol, ref, src))
    vloss = lambda r, s, m=mode: jnp.sum(
      swl.variance_cost_volume(r, s, baselines, planes, mode=m) ** 2
    )
    out.append(
      time_jitted(
        f"variance_cost_volume {h}x{w}x{d}x{c} M=3 {mode} fwd+bwd",
        jax.grad(vloss, argnums=(0, 1)),
        ref,
        src,
      )
    )
  return out


def _model_config(name):
  from panojax.configs import models

  # The reference-equivalent model has the table's widths, as benchmarks/torch_reference.py.
  c = models.panodepth("table" if name == "reference-equivalent" else "paper")
  if name == "reference-equivalent":
    # What the public PyTorch code effectively computes: 12 planes per level, three stacked
    # hourglasses per level, one synthesised view.
    c.stereo.planes = (12, 12)
    c.views = ((0.0, 0.24, 0.0),)
  return c


def _model_functions(name):
  """The models suite's functions for one config, with their inputs (256x512, batch 1) and the
  number of parameters: "forward" (state, images) -> final depth with BatchNorm on the batch's
  statistics (the forward of a training step), "inference" the same with BatchNorm's running
  averages (as `panojax.inference` runs the model), and "step" (state, images, gt) -> the total
  loss's gradient."""
  from flax import nnx

  from panojax import losses
  from panojax.models import panodepth

  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.uniform(size=(1, 256, 512, 3)), jnp.float32)
  gt = jnp.asarray(rng.uniform(0.5, 8.0, (1, 256, 512)), jnp.float32)
  model = panodepth.PanoDepth.from_config(_model_config(name), rngs=nnx.Rngs(0))
  graphdef, state = nnx.split(model)
  eval_graphdef = nnx.split(nnx.view(model, use_running_average=True))[0]

  def forward(state, x):
    return nnx.merge(graphdef, state)(x)["depth"]

  def inference(state, x):
    return nnx.merge(eval_graphdef, state)(x)["depth"]

  def grad_step(state, x, y):
    def loss(st):
      return losses.total_loss(nnx.merge(graphdef, st)(x), y, y > 0)[0]

    return jax.grad(loss)(state)

  fns = {"forward": forward, "inference": inference, "step": grad_step}
  return fns, (state, images, gt), panodepth.num_params(model)


def models_suite(configs=("reference-equivalent", "paper")):
  """Whole-model forward and training step at 256x512, batch 1, and the 3D aggregation alone."""
  from flax import nnx

  from panojax import ops
  from panojax.models import aggregation

  out = []
  rng = np.random.default_rng(0)
  for name in configs:
    fns, (state, images, gt), params = _model_functions(name)
    # Seconds to minutes per call on a CPU: one warm-up call (the first call also pays for
    # first-touch page faults of its buffers), then the median and the fastest of a few: 5
    # forward and 3 step calls (about 2-3 s and 8-14 s each) for the reference-equivalent
    # config, whose rows carry the speed targets, 3 and 2 for the paper's.
    fwd_calls, step_calls = (5, 3) if name == "reference-equivalent" else (3, 2)
    out.append(
      time_jitted(
        f"PanoDepth {name} fwd 256x512 b1",
        fns["forward"],
        state,
        images,
        repeat=fwd_calls,
        warmup=1,
        min_time=0,
        params=params,
      )
    )
    if name == "reference-equivalent":
      out.append(
        time_jitted(
          f"PanoDepth {name} inference 256x512 b1",
          fns["inference"],
          state,
          images,
          repeat=fwd_calls,
          warmup=1,
          min_time=0,
        )
      )
    out.append(
      time_jitted(
        f"PanoDepth {name} fwd+bwd 256x512 b1",
        fns["step"],
        state,
        images,
        gt,
        repeat=step_calls,
        warmup=1,
        min_time=0,
      )
    )
  # The 3D aggregation of level 1 (paper: D = 48 at 64x128, 32 channels, 3 hourglasses).
  agg = aggregation.Aggregation(32, 32, 3, rngs=nnx.Rngs(0))
  gd, st = nnx.split(agg)
  vol = jnp.asarray(rng.normal(size=(1, 48, 64, 128, 32)), jnp.float32)
  fwd = lambda st, v: nnx.merge(gd, st)(v)[-1]
  # 5 forward calls (about 2 s each) and 3 of the backward (6-8 s): they carry two targets.
  out.append(
    time_jitted(
      "3D aggregation L1 (48x64x128x32, 3 HG) fwd",
      fwd,
      st,
      vol,
      repeat=5,
      min_time=0,
      kernels=ops.resolve(),
    )
  )
  bwd = lambda st, v: jax.grad(lambda s, vv: jnp.sum(nnx.merge(gd, s)(vv)[-1]), argnums=(0, 1))(
    st, v
  )
  out.append(time_jitted("3D aggregation L1 fwd+bwd", bwd, st, vol, repeat=3, min_time=0))
  return out


# The targets against the public PyTorch code, as ratios of panojax's time to PyTorch's (their
# origin is in docs/benchmarks.md).
TORCH_TARGET_RATIOS = {"forward": 2.1 / 3.2, "inference": 2.1 / 3.2, "step": 10.0 / 14.9}


def check_torch_python(python):
  """Raises ValueError unless `python` runs and imports torch (checked before a long run)."""
  import subprocess

  try:
    proc = subprocess.run(
      [python, "-c", "import torch; print(torch.__version__)"],
      capture_output=True,
      text=True,
      timeout=300,
    )
  except OSError as e:
    raise ValueError(f"--torch {python}: cannot run it ({e})") from None
  if proc.returncode:
    last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    raise ValueError(f"--torch {python}: it cannot import torch ({last})")
  return proc.stdout.strip()


class TorchWorker:
  """`benchmarks/torch_reference.py --serve` in a subprocess: `call(name)` runs one "forward" or
  "step" there and returns its {"wall_s", "cpu_s"}; `info` is its first line (torch version,
  threads, parameter counts), printed after its warm-up."""

  def __init__(self, python, script=None):
    import subprocess

    script = script or str(pathlib.Path(__file__).with_name("torch_reference.py"))
    self.proc = subprocess.Popen(
      [python, script, "--serve"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    self.info = self._read()

  def _read(self):
    line = self.proc.stdout.readline()
    if not line:
      raise RuntimeError(f"benchmarks/torch_reference.py stopped (exit code {self.proc.wait()})")
    return json.loads(line)

  def call(self, name):
    self.proc.stdin.write(name + "\n")
    self.proc.stdin.flush()
    return self._read()

  def close(self):
    self.proc.stdin.close()
    self.proc.wait(timeout=60)


def paired_rounds(ours, worker, rounds):
  """Times panojax's and PyTorch's call of each kind in alternation (who goes first alternates
  too), so that each pair shares the machine's speed of the moment; the ratio of a kind is the
  median of its rounds' ratios. `ours`: kind -> a callable that blocks until done. Returns
  kind -> {"ours": [(wall_s, cpu_s)], "torch": [...], "ratio": float}."""
  out = {}
  for kind, n in rounds.items():
    pairs = {"ours": [], "torch": []}
    for i in range(n):
      for who in ("ours", "torch") if i % 2 == 0 else ("torch", "ours"):
        if who == "ours":
          c0, t0 = time.process_time(), time.perf_counter()
          ours[kind]()
          pairs["ours"].append((time.perf_counter() - t0, time.process_time() - c0))
        else:
          r = worker.call(kind)
          pairs["torch"].append((r["wall_s"], r["cpu_s"]))
    ratios = [a[0] / b[0] for a, b in zip(pairs["ours"], pairs["torch"], strict=True)]
    out[kind] = {**pairs, "ratio": float(np.median(ratios))}
  return out


def _paired_result(name, calls, **extra):
  walls = [1e3 * t for t, _ in calls]
  return Result(
    name,
    float(np.median(walls)),
    min_ms=min(walls),
    cpu_s_per_call=float(np.mean([c for _, c in calls])),
    extra=extra,
  )


def torch_suite(python, rounds=None):
  """The reference-equivalent model, panojax against the same layers in eager PyTorch
  (`benchmarks/torch_reference.py`, run by `python`), call for call in alternation: 9 rounds of the
  forward (BatchNorm on the batch's statistics, both sides; about 7 s a round), 9 of inference
  (eval mode, both sides) and 3 of the training step (about 30 s). Refuses a PyTorch model with
  another parameter count."""
  rounds = rounds or {"forward": 9, "inference": 9, "step": 3}
  fns, (state, images, gt), params = _model_functions("reference-equivalent")
  args = {"forward": (state, images), "inference": (state, images), "step": (state, images, gt)}
  compiled = {k: jax.jit(fns[k]).lower(*args[k]).compile() for k in rounds}
  ours = {k: (lambda k=k: _block(compiled[k](*args[k]))) for k in rounds}
  for fn in ours.values():
    fn()  # warm-up
  worker = TorchWorker(python)
  try:
    got = sum(worker.info["params"].values())
    if got != params:
      raise ValueError(
        f"benchmarks/torch_reference.py: {got} parameters "
        f"({worker.info['params']}), but panojax's reference-equivalent model "
        f"has {params}: not the same network"
      )
    res = paired_rounds(ours, worker, rounds)
  finally:
    worker.close()
  out = []
  for kind, r in res.items():
    label = {"forward": "fwd", "inference": "inference", "step": "fwd+bwd"}[kind]
    out.append(
      _paired_result(
        f"panojax reference-equivalent {label}, paired with PyTorch", r["ours"], params=params
      )
    )
    out.append(
      _paired_result(
        f"PyTorch {worker.info['torch']} eager, same model {label}",
        r["torch"],
        threads=worker.info["threads"],
        **{
          "panojax/torch": round(r["ratio"], 3),
          "target": f"<= {TORCH_TARGET_RATIOS[kind]:.3f}",
          "pairs_s": [
            [round(a[0], 2), round(b[0], 2)] for a, b in zip(r["ours"], r["torch"], strict=True)
          ],
        },
      )
    )
  return out


def _module_timings(label, module, *inputs):
  """Forward and forward+backward (w.r.t. parameters) of an NNX module on `inputs`."""
  from flax import nnx

  gd, st = nnx.split(module)

  def fwd(st, *x):
    out = nnx.merge(gd, st)(*x)
    return out[-1] if isinstance(out, (list, tuple)) else out

  def bwd(st, *x):
    return jax.grad(
      lambda s: sum(jnp.sum(o.astype(jnp.float32)) for o in jax.tree.leaves(fwd(s, *x)))
    )(st)

  return [
    time_jitted(f"{label} fwd", fwd, st, *inputs, repeat=3, min_time=0),
    time_jitted(f"{label} fwd+bwd", bwd, st, *inputs, repeat=3, min_time=0),
  ]


def components_suite():
  """The paper configuration's parts at 256x512, batch 1: the coarse CoordNet, the shared
  feature extractor on the 4 views, and DIBR + the level-1 cost volume at the paper's sizes."""
  from flax import nnx

  from panojax.configs import models
  from panojax.models import coordnet, features

  c = models.panodepth()
  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.uniform(size=(1, 256, 512, 3)), jnp.float32)
  out = _module_timings(
    "CoordNet paper 256x512 b1", coordnet.CoordNet(**c.coarse, rngs=nnx.Rngs(0)), images
  )
  views = jnp.asarray(rng.uniform(size=(4, 256, 512, 3)), jnp.float32)
  s = c.stereo
  extractor = features.FeatureExtractor(
    width=s.width,
    blocks=s.blocks,
    spp_scales=s.spp_scales,
    feature_channels=s.feature_channels,
    num_levels=len(s.planes),
    rngs=nnx.Rngs(0),
  )
  out += _module_timings("feature extractor paper, 4 views 256x512", extractor, views)
  return out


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


def training_suite():
  """Training throughput (examples/s) of the quickstart config, the input pipeline, and
  checkpoint saves (the quickstart and the paper models' train states)."""
  from panojax.configs import panodepth_3d60, quickstart
  from panojax.data import pipeline, sources
  from panojax.training import state as state_lib
  from panojax.training import step as step_lib

  qs = quickstart.get_config()
  out = []
  src = sources.make_source(qs.data, "train")
  for workers in (0, 2):
    it = pipeline.to_iterator(
      pipeline.train_dataset(
        src, batch_size=qs.train.batch_size, seed=0, augment=pipeline.Augment()
      ),
      num_workers=workers,
    )
    next(it)
    t0 = time.perf_counter()
    n = 10
    for _ in range(n):
      next(it)
    dt = time.perf_counter() - t0
    out.append(
      Result(
        f"input pipeline quickstart ({workers} workers)",
        1e3 * dt / n,
        extra={"examples_per_s": round(n * qs.train.batch_size / dt, 1)},
      )
    )
  graphdef, state = state_lib.create_state(qs)
  step = step_lib.make_train_step(graphdef, qs)
  batch = next(
    pipeline.to_iterator(pipeline.train_dataset(src, batch_size=qs.train.batch_size, seed=0))
  )
  batch = {k: jnp.asarray(v) for k, v in batch.items() if k in ("rgb", "depth", "mask")}
  ms = time_train_step(step, state, batch, repeat=5)
  out.append(
    Result(
      "train step quickstart (two-stage, 64x128, batch 4)",
      ms,
      extra={"examples_per_s": round(qs.train.batch_size / (ms / 1e3), 2)},
    )
  )
  out += data_parallel_speedup()
  paper = panodepth_3d60.get_config()
  out += checkpoint_rows({"quickstart": qs, "paper": paper})
  return out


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


def data_parallel_speedup(devices=2):
  """The quickstart train step on a 1-device and a `devices`-device mesh of forced host
  devices (a child process: the device count is fixed at jax start-up), same global batch."""
  import os
  import subprocess

  env = dict(
    os.environ,
    XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
    + f" --xla_force_host_platform_device_count={devices}",
  )
  code = "from benchmarks import suites; suites._data_parallel_child()"
  r = subprocess.run(
    [sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=str(_repo_root())
  )
  if r.returncode:
    raise RuntimeError(f"data-parallel benchmark failed:\n{r.stderr[-2000:]}")
  res = json.loads(r.stdout.strip().splitlines()[-1])
  one, many = res["1"], res[str(devices)]
  return [
    Result("train step quickstart, 1 host device", one),
    Result(
      f"train step quickstart, {devices} host devices (data parallel)",
      many,
      extra={"speedup": round(one / many, 2)},
    ),
  ]


def _repo_root():
  return pathlib.Path(__file__).resolve().parents[1]


def _data_parallel_child():
  from panojax import cpu_setup

  cpu_setup.apply()
  from panojax import parallel
  from panojax.configs import quickstart
  from panojax.data import synthetic
  from panojax.training import state as state_lib
  from panojax.training import step as step_lib

  qs = quickstart.get_config()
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
    res[str(n)] = time_train_step(step, state, parallel.shard_batch(batch, mesh), repeat=4)
  print(json.dumps(res))


def inference_suite():
  """Predictor latency (first call with compile, then steady) and images/s over 16 images, for
  the quickstart model (freshly initialised weights: the timing does not depend on them)."""
  from flax import nnx

  from panojax import inference
  from panojax.configs import quickstart
  from panojax.models import panodepth

  qs = quickstart.get_config()
  out = []
  for h in (256, 512):
    qs.data.height = h
    model = panodepth.PanoDepth.from_config(qs.model, rngs=nnx.Rngs(0))
    pred = inference.Predictor(qs, *nnx.split(model), 0)
    image = np.random.default_rng(0).uniform(size=(h, 2 * h, 3)).astype(np.float32)
    t = time.perf_counter()
    pred(image)
    first = time.perf_counter() - t
    times = []
    for _ in range(3):
      t = time.perf_counter()
      pred(image)
      times.append(time.perf_counter() - t)
    t = time.perf_counter()
    for _ in range(16):
      pred(image)
    rate = 16 / (time.perf_counter() - t)
    model_in = jnp.asarray(image[None])
    peak = compiled_peak_mb(pred.fn.lower(pred.variables, model_in).compile())
    out.append(
      Result(
        f"predictor quickstart model {h}x{2 * h}",
        1e3 * float(np.median(times)),
        compile_s=first,
        peak_mb=peak,
        min_ms=1e3 * min(times),
        extra={
          "first_call_s": round(first, 2),
          "images_per_s_16": round(rate, 2),
          "process_peak_rss_mb": round(process_peak_rss_mb()),
        },
      )
    )
  return out


# What one GPU's paper-scale training step would consume, for the input suite's comparison: an
# assumed 0.5 s per step of the paper model at 256x512, batch 8 (an A100-class GPU in float32;
# the figure is an assumption, not a measurement), i.e. 16 examples/s.
GPU_STEP_EXAMPLES_PER_S = 8 / 0.5


def _fake_tree(root, n, rng):
  """`n` panoramas of 3D60 (512x256 PNG + EXR) and of Stanford2D3D (4096x2048 PNGs, uint16
  depth) under root, with their split list; returns (3D60 list, Stanford2D3D root)."""
  from panojax import io

  lines = []
  for i in range(n):
    prefix = root / "3d60" / "Matterport3D" / f"s{i}"
    prefix.parent.mkdir(parents=True, exist_ok=True)
    io.write_image(
      f"{prefix}_color_0_Left_Down_0.0.png", rng.integers(0, 255, (256, 512, 3), dtype=np.uint8)
    )
    io.write_exr_depth(
      f"{prefix}_depth_0_Left_Down_0.0.exr", rng.uniform(0.5, 8, (256, 512)).astype(np.float32)
    )
    lines.append(f"Matterport3D/s{i}_color_0_Left_Down_0.0.png")
    s2 = root / "s2d3d" / "area_1" / "pano"
    (s2 / "rgb").mkdir(parents=True, exist_ok=True)
    (s2 / "depth").mkdir(parents=True, exist_ok=True)
    name = f"camera_{i}_office_1_frame_equirectangular_domain"
    # Smooth images, as photographs are: PNG's compression (and its decode) depends on it.
    small = rng.integers(0, 255, (64, 128, 3), dtype=np.uint8)
    io.write_image(s2 / "rgb" / f"{name}_rgb.png", io.resize(small, 2048, 4096))
    io.write_depth_png(
      s2 / "depth" / f"{name}_depth.png",
      io.resize(rng.integers(500, 4000, (64, 128)).astype(np.float32), 2048, 4096),
      scale=1.0,
    )
  (root / "3d60" / "train.txt").write_text("\n".join(lines) + "\n")
  return root / "3d60" / "train.txt", root / "s2d3d"


def input_suite(n=12, batch_size=8):
  """Examples/s of each real reader through the training pipeline (decode, resize to 256x512,
  augment, batch) on a fake tree of real-sized files, with 0 and 2 grain workers, next to what
  one paper-scale GPU step would consume (`GPU_STEP_EXAMPLES_PER_S`, an assumption); and
  Stanford2D3D's from a warm `cache_dir`."""
  import tempfile

  from panojax.data import pipeline, stanford2d3d, threed60

  out = []
  with tempfile.TemporaryDirectory() as tmp:
    split, s2d3d = _fake_tree(pathlib.Path(tmp), n, np.random.default_rng(0))
    cache = pathlib.Path(tmp) / "cache"
    readers = {
      "3D60 (512x256 PNG + EXR)": lambda: threed60.ThreeD60(split.parent, split),
      "Stanford2D3D (4096x2048 PNGs)": lambda: stanford2d3d.Stanford2D3D(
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
        it = pipeline.to_iterator(ds, num_workers=workers)
        next(it)  # workers started, first batch decoded
        t0 = time.perf_counter()
        batches = 6  # beyond the batches decoded ahead (`to_iterator`'s prefetch)
        for _ in range(batches):
          next(it)
        dt = time.perf_counter() - t0
        rate = batches * batch_size / dt
        out.append(
          Result(
            f"input {name}, {workers} workers",
            1e3 * dt / batches,
            extra={"examples_per_s": round(rate, 1), "gpu_step_needs": GPU_STEP_EXAMPLES_PER_S},
          )
        )
        print(f"  {out[-1].name}: {rate:.1f} examples/s", flush=True)
  return out


def memory_suite(
  batches=(1, 8), variants=(("float32", "none"), ("bfloat16", "none"), ("bfloat16", "blocks"))
):
  """XLA's memory estimate of the paper model's training step (256x512, the real
  `train_step`: model, loss, gradients, Adam) per batch size, compute dtype and
  rematerialisation: compiled, not run. The estimate is the backend's (on a CPU, XLA:CPU's
  buffer assignment; a GPU's differs). The ms column is the compile time."""
  from panojax.configs import panodepth_3d60
  from panojax.training import state as state_lib
  from panojax.training import step as step_lib

  out = []
  for b in batches:
    for dtype, remat in variants:
      c = panodepth_3d60.get_config()
      c.model.dtype, c.model.remat, c.train.batch_size = dtype, remat, b
      h = c.data.height
      graphdef, _ = state_lib.create_state(c)
      t0 = time.perf_counter()
      # LLVM's optimisation level changes the code, not XLA's buffer assignment (the same
      # estimate), and compiles the paper step several times faster.
      compiled = (
        step_lib.make_train_step(graphdef, c)
        .lower(state_lib.abstract_state(c), state_lib.abstract_batch(c))
        .compile(compiler_options={"xla_backend_optimization_level": 0})
      )
      seconds = time.perf_counter() - t0
      mem = compiled.memory_analysis()
      out.append(
        Result(
          f"paper train step {h}x{2 * h} b{b} {dtype} remat={remat}",
          1e3 * seconds,
          compile_s=seconds,
          peak_mb=compiled_peak_mb(compiled),
          extra={
            "temp_MB": round(mem.temp_size_in_bytes / 2**20),
            "backend": jax.default_backend(),
          },
        )
      )
      print(f"  {out[-1].name}: temp {out[-1].extra['temp_MB']} MB", flush=True)
  return out


SUITES = {
  "foundation": foundation_suite,
  "components": components_suite,
  "models": models_suite,
  "training": training_suite,
  "inference": inference_suite,
  "memory": memory_suite,
  "input": input_suite,
}


def cpu_model():
  """The CPU's model name and its widest vector extension (Linux, x86: "AMD EPYC (avx2)";
  float32 peaks differ by 2x between AVX2 and AVX-512), else what `platform` knows."""
  try:
    info = pathlib.Path("/proc/cpuinfo").read_text().splitlines()
  except OSError:
    return platform.processor() or platform.machine()
  name = next(
    (ln.split(":", 1)[1].strip() for ln in info if ln.startswith("model name")), platform.machine()
  )
  flags = next((ln.split(":", 1)[1].split() for ln in info if ln.startswith("flags")), [])
  simd = next((f for f in ("amx_tile", "avx512f", "avx2", "avx") if f in flags), None)
  return f"{name} ({simd})" if simd else name


def environment():
  dev = jax.devices()[0]
  return {
    "jax": jax.__version__,
    "backend": jax.default_backend(),
    "device": getattr(dev, "device_kind", str(dev)),
    "devices": jax.device_count(),
    "machine": platform.machine(),
    "cpu": cpu_model(),
    "cpus": os.cpu_count(),
    "python": platform.python_version(),
  }


def _fmt(x, spec):
  return "" if x is None else format(x, spec)


def to_markdown(results, env):
  lines = [
    f"Environment: {json.dumps(env)}",
    "",
    "| benchmark | ms | fastest ms | compile s | GFLOP | GFLOP/s | % of matmul | peak MB | notes |",
    "|---|---:|---:|---:|---:|---:|---:|---:|---|",
  ]
  for r in results:
    notes = [f"{k}={v}" for k, v in r.extra.items()]
    if r.faults_per_call is not None:
      notes.append(f"faults/call={r.faults_per_call:.0f}")
    if r.cpu_s_per_call is not None:
      notes.append(f"CPU s/call={r.cpu_s_per_call:.2f}")
    notes = ", ".join(notes)
    lines.append(
      f"| {r.name} | {r.ms:.1f} | {_fmt(r.min_ms, '.1f')} "
      f"| {_fmt(r.compile_s, '.2f')} | {_fmt(r.gflop, '.2f')} "
      f"| {_fmt(r.gflops, '.1f')} | {_fmt(r.pct_of_matmul, '.0f')} "
      f"| {_fmt(r.peak_mb, '.0f')} | {notes} |"
    )
  return "\n".join(lines) + "\n"


def to_json(results, env):
  rows = [
    {**dataclasses.asdict(r), "gflops": r.gflops, "pct_of_matmul": r.pct_of_matmul} for r in results
  ]
  return json.dumps({"environment": env, "results": rows}, indent=2)
