"""The benchmark harness behind `bin/bench.py`: a result row, the timer, the machine's matmul
peak, the environment, and the JSON / Markdown / figure reports. Times are medians, with the
fastest call next to them (on a shared machine the same call varies by up to 1.5x within
minutes, and the fastest is the closest to what the code itself costs); compare ratios within
one run. Each timed row notes the process's page faults and CPU seconds per call."""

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


def block(x):
  """x with every array in it computed (jax dispatches asynchronously)."""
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
    block(compiled(*args))
  times, faults, cpu_s = [], 0, 0.0
  start = time.perf_counter()
  while len(times) < repeat or (time.perf_counter() - start < min_time and len(times) < 100):
    before = resource.getrusage(resource.RUSAGE_SELF)
    t = time.perf_counter()
    block(compiled(*args))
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
      block(f(a, a))
      self._compiled[n] = (f, a)

  def call(self):
    f, a = self._compiled[self.n]
    t = time.perf_counter()
    block(f(a, a))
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


def draw_figure(results, env, path):
  """bench.png: each row's median time (bar) and fastest call (tick) on a log scale, with its
  share of the matmul peak where it has one (matplotlib, the `report` extra; False without)."""
  try:
    import matplotlib
  except ImportError:
    return False
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt

  rows = results[::-1]  # the first row on top
  fig, ax = plt.subplots(figsize=(9, 0.28 * len(rows) + 1.2), dpi=110)
  y = np.arange(len(rows))
  ax.barh(y, [r.ms for r in rows], color="tab:blue", alpha=0.7, label="median")
  fastest = [(i, r.min_ms) for i, r in enumerate(rows) if r.min_ms]
  if fastest:
    ax.plot([m for _, m in fastest], [i for i, _ in fastest], "k|", ms=9, label="fastest call")
  for i, r in enumerate(rows):
    if r.pct_of_matmul is not None:
      ax.annotate(f" {r.pct_of_matmul:.0f}% of matmul", (r.ms, i), va="center", fontsize=7)
  ax.set_yticks(y, [r.name for r in rows], fontsize=7)
  ax.set(xscale="log", xlabel="ms per call")
  ax.set_title(
    f"{env.get('device', '')} ({env.get('cpu', '')}), jax {env.get('jax', '')}", fontsize=9
  )
  ax.grid(True, axis="x", which="both", alpha=0.3)
  ax.legend(fontsize=7, loc="lower right")
  fig.tight_layout()
  fig.savefig(path)
  plt.close(fig)
  return True
