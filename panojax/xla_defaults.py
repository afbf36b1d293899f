"""XLA:CPU options panojax turns on by default (before the jax backend starts).

1. YNNPACK for the dots, Eigen for the convolutions.

`--xla_cpu_experimental_ynn_fusion_type=dot` replaces XLA:CPU's default list of YNNPACK fusion
types, which in jaxlib 0.10.2 sends every 2D convolution to YNNPACK (the compiled HLO has a
ynn fusion per convolution, and perf shows YNNPACK's dot kernels). With `dot` the convolutions
run on Eigen's spatial convolution (a contraction of image patches with oneDNN's sgemm, seen in
perf) and the dots on YNNPACK: a 16->48 3x3 convolution on 12x128x256, forward + backward,
592 ms by default against 160-205 ms with `dot`. Measured here, 2 cores, jaxlib 0.10.2:
64->64 3x3 convolution forward + backward 92 -> 30 ms; the paper's feature extractor on 4 views
at 256x512, forward + backward, 21.6 -> 8.1 s; the paper's level-1 3D aggregation (depth taps
of 2D convolutions), forward 13.3 -> 3.5 s and forward + backward 50.9 -> 16.0 s. The
quickstart's narrow steps are unchanged (within noise).

XLA reads XLA_FLAGS once, when the backend starts, so this must run before the first jax
computation: `import panojax` does it. A flag already in XLA_FLAGS is left as the user set it;
`PANOJAX_XLA_DEFAULTS=0` turns the defaults off. Only jaxlib versions known to have the flag get
it (an unknown flag aborts XLA).

2. Freed memory stays in the process (glibc only). XLA:CPU allocates every buffer of a call
afresh and frees it at the end; glibc hands large freed blocks back to the kernel, so every
call page-faults its whole working set in again. The reference-equivalent training step at
256x512 (3.1 GiB of temporaries) took about 830,000 page faults and 7-28 s of system time per
call on this 2-core machine. `keep_freed_memory` asks glibc for no mmap'ed blocks, no trimming
and at most two malloc arenas. Measured, three calls each: 27-29 s per step by default and
12.0-12.5 s with one arena and the same settings from the environment at process start
(`MALLOC_ARENA_MAX=1 MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=68719476736`), back to back
(under 4,000 page faults per call after the first). With more arenas than two the faults came
back (655,000 per step with glibc's default of 8 per core).

Two arenas, not one: every convolution runs through Eigen's contraction with oneDNN's sgemm,
and each sgemm call posix_memaligns a 64-128 KiB workspace (133,000 calls per training step
of the reference-equivalent model). In one arena shared with XLA's buffers the heap became
143,000 free fragments (2.25 of 5.5 GB, from malloc_info), and each of those calls walked
glibc's sorted large bins: 64 us per call, 8.5 s of CPU time per step (an LD_PRELOAD counter).
With a second arena (glibc gives it to the first new thread that allocates and shares the two
among the rest) the same calls took 0.6 s per step in all. Alternating processes, four steps
each after one warm-up, medians: 12.0, 19.8 and 13.0 s with one arena, 8.4, 9.2 and 10.7 s with
two; one of those calls with two arenas took 660,000 page faults (see 3.), the others under
7,000.

3. Computations run on the calling thread (`jax_cpu_enable_async_dispatch=False`), with two
arenas only. glibc's second arena grows in heaps of at most 64 MiB; a larger block asked for by
a thread on that arena is mmap'ed whatever M_MMAP_MAX says, and unmapped when freed. With async
dispatch XLA allocates a call's buffers on one of PJRT's worker threads, which glibc spreads
over both arenas. In 8 of 17 processes some or all training steps then took their 2.5 GB of
temporaries from mmap (perf on mmap: one 2.5 GB block per call, from a worker thread): 656,000
page faults and 6-8 s of system time per step, 11-14 s against 7-8 s. The forward's 0.25 GB
took 54,000-116,000 faults per call in 4 of 10 processes. The calling (main) thread always
allocates from the main arena: inline, no training step of 4 processes did this (under 7,000
faults per step). The Python thread now waits for each computation (as `block_until_ready`
did); a computation over several devices is still dispatched asynchronously.

4. The second arena keeps its heaps (M_TOP_PAD = 64 MiB). Eigen's two pool threads allocate
their contraction blocks themselves (48-216 MB each in the reference-equivalent forward, logged
by an LD_PRELOAD hook); glibc often puts one of them on the second arena. Blocks over 64 MiB are
mmap'ed there regardless. A smaller block that needs a new heap gets it by mmap, and glibc
deletes a heap as soon as it is empty, trim threshold or not, unless the top pad covers a whole
heap. In a C test on this glibc (2.36), a thread on the second arena that keeps 40 MB and
allocates, touches and frees 48 MB four times took 12,289 page faults every time, and with the
top pad 12,290 the first time and none after. Inline, without the pad, 2 forward processes of
11 took 57,000-71,700 faults per call, and 1 of 6 logged ones 30,000-50,700, with two 48 MB
blocks on the second arena (2.06-2.31 s per call; the others 1.96-2.65 s). Six processes each way
afterwards, with the pad and without, all stayed under 3,200 faults per call: the pad is not
shown to help the forward, it removes the mechanism the C test shows. It costs address space
only (the main arena grows by the pad beyond each request, untouched).

The price: the process keeps its peak heap until it exits. It must run before jax's threads
start (arenas are per thread); `import panojax` does it. `PANOJAX_KEEP_FREED_MEMORY=0` (or
`PANOJAX_XLA_DEFAULTS=0`, which turns off all the defaults) leaves the allocator and the
dispatch alone; `jax.config.update("jax_cpu_enable_async_dispatch", True)` after
`import panojax` and before the first computation brings back async dispatch alone.
"""

import ctypes
import ctypes.util
import importlib.metadata
import os
import sys

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
_TESTED = ((0, 10), (0, 11))     # jaxlib [0.10, 0.11): the versions the flag was measured on


def _jaxlib_version():
  try:
    parts = importlib.metadata.version("jaxlib").split(".")[:2]
    return tuple(int(p) for p in parts)
  except (importlib.metadata.PackageNotFoundError, ValueError):
    return None


def _turned_off(env, *switches):
  """Whether PANOJAX_XLA_DEFAULTS (all defaults) or one of `switches` is set to 0."""
  return any(env.get(name, "1") == "0" for name in ("PANOJAX_XLA_DEFAULTS", *switches))


def apply(environ=None):
  """Adds the defaults to `environ` (os.environ) where wanted; returns whether YNN is asked."""
  env = os.environ if environ is None else environ
  flags = env.get("XLA_FLAGS", "")
  if YNN_FLAG in flags:
    return ynn_requested(env)
  version = _jaxlib_version()
  if _turned_off(env) or version is None or not (
      _TESTED[0] <= version < _TESTED[1]):
    return False
  env["XLA_FLAGS"] = f"{flags} {YNN_FLAG}=dot".strip()
  return True


# glibc's mallopt parameters (malloc.h) and the documented values that disable each behaviour.
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -2, -4, -8
_HEAP_MAX = 64 << 20            # glibc's heap size for non-main arenas on 64-bit (arena.c)


def _glibc():
  if not sys.platform.startswith("linux"):
    return None
  try:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
  except OSError:
    return None
  # Only glibc has gnu_get_libc_version (musl's mallopt is a no-op).
  return libc if hasattr(libc, "gnu_get_libc_version") else None


def keep_freed_memory(environ=None, libc=None, config=None):
  """Two malloc arenas, no mmap'ed blocks, no trimming (see the module docstring, 2.), a top
  pad of one heap (4.) and, once glibc took all four, computations on the calling thread (3.;
  `config` is jax.config). Returns whether glibc took all four."""
  env = os.environ if environ is None else environ
  if _turned_off(env, "PANOJAX_KEEP_FREED_MEMORY"):
    return False
  libc = libc or _glibc()
  if libc is None:
    return False
  took = all([libc.mallopt(_M_ARENA_MAX, 2) == 1, libc.mallopt(_M_MMAP_MAX, 0) == 1,
              libc.mallopt(_M_TRIM_THRESHOLD, -1) == 1,    # -1: never trim (mallopt(3))
              libc.mallopt(_M_TOP_PAD, _HEAP_MAX) == 1])
  if took:
    if config is None:
      import jax  # importing jax does not start the backend
      config = jax.config
    config.update("jax_cpu_enable_async_dispatch", False)
  return took


def ynn_requested(environ=None):
  """Whether XLA_FLAGS asks for YNNPACK dot fusion, so the 2D convolutions run on Eigen (which
  makes per-tap 2D convolutions the fastest 3D convolution on CPU, see
  `panojax.models.layers.default_impl`)."""
  env = os.environ if environ is None else environ
  for item in env.get("XLA_FLAGS", "").split():
    if item.startswith(YNN_FLAG + "="):
      return bool({"dot", "+dot"} & set(item.split("=", 1)[1].split(",")))
  return False
