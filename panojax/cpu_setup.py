"""Process settings that make XLA:CPU fast, applied by panojax's `bin/` entry points.

`import panojax` changes nothing in the process. A notebook that wants what `panojax-train`
gets calls, before its first jax computation,

  import panojax.cpu_setup; panojax.cpu_setup.apply()

It does three things, each only where it applies (a CPU-only jax, glibc, a jaxlib known to have
the flag) and never over a setting the user made:
1. XLA_FLAGS gets `--xla_cpu_experimental_ynn_fusion_type=dot`: the dots run on YNNPACK and
   the convolutions on Eigen's contraction, several times faster here than jaxlib's default
   of YNNPACK for everything (XLA reads XLA_FLAGS once, when the backend starts).
2. glibc keeps freed memory (two malloc arenas, no mmap'ed blocks, no trimming, a 64 MiB top
   pad): XLA:CPU allocates every buffer of a call afresh, and glibc's defaults hand large
   blocks back to the kernel, so each call page-faulted its whole working set in again. The
   price: the process keeps its peak heap until it exits.
3. Computations run on the calling thread (`jax_cpu_enable_async_dispatch=False`), so that
   their buffers come from the main arena (worker threads' arenas mmap large blocks anyway).

`PANOJAX_CPU_SETUP=0` in the environment makes `apply` do nothing (for the bin/ scripts).
The measurements behind each choice are in docs/benchmarks.md ("CPU process settings").
"""

import ctypes
import ctypes.util
import importlib.metadata
import os
import sys
from collections.abc import MutableMapping
from typing import Any

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
_TESTED = ((0, 10), (0, 13))  # jaxlib [0.10, 0.13): an unknown flag aborts XLA
_ACCELERATOR_PLUGINS = (
  "jax-cuda12-plugin",
  "jax-cuda13-plugin",
  "jax-rocm7-plugin",
  "jax-rocm6-plugin",
  "libtpu",
)

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -2, -4, -8
_HEAP_MAX = 64 << 20  # glibc's heap size for non-main arenas on 64-bit (arena.c)


def _jaxlib_version():
  try:
    parts = importlib.metadata.version("jaxlib").split(".")[:2]
    return tuple(int(p) for p in parts)
  except (importlib.metadata.PackageNotFoundError, ValueError):
    return None


def _cpu_only(environ):
  """Whether jax will run on the CPU: JAX_PLATFORMS says cpu, or no accelerator plugin is
  installed."""
  platforms = environ.get("JAX_PLATFORMS", "")
  if platforms:
    return platforms.split(",")[0].strip() == "cpu"
  for name in _ACCELERATOR_PLUGINS:
    try:
      importlib.metadata.version(name)
      return False
    except importlib.metadata.PackageNotFoundError:
      pass
  return True


def _glibc():
  if not sys.platform.startswith("linux"):
    return None
  try:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
  except OSError:
    return None
  # Only glibc has gnu_get_libc_version (musl's mallopt is a no-op).
  return libc if hasattr(libc, "gnu_get_libc_version") else None


def set_xla_flags(environ: MutableMapping[str, str] | None = None) -> bool:
  """Adds the YNNPACK-dot flag to environ["XLA_FLAGS"] (os.environ) unless the user set it or
  the jaxlib is not one it was tested on; returns whether it is there now as panojax's."""
  env = os.environ if environ is None else environ
  flags = env.get("XLA_FLAGS", "")
  if YNN_FLAG in flags:
    return f"{YNN_FLAG}=dot" in flags.split()
  version = _jaxlib_version()
  if version is None or not _TESTED[0] <= version < _TESTED[1]:
    return False
  env["XLA_FLAGS"] = f"{flags} {YNN_FLAG}=dot".strip()
  return True


def keep_freed_memory(libc: ctypes.CDLL | None = None, config: Any = None) -> bool:
  """Two malloc arenas, no mmap'ed blocks, no trimming, a top pad of one heap and, once glibc
  took all four, computations on the calling thread (`config` is jax.config). Returns whether
  glibc took all four."""
  libc = libc or _glibc()
  if libc is None:
    return False
  took = all(
    [
      libc.mallopt(_M_ARENA_MAX, 2) == 1,
      libc.mallopt(_M_MMAP_MAX, 0) == 1,
      libc.mallopt(_M_TRIM_THRESHOLD, -1) == 1,  # -1: never trim (mallopt(3))
      libc.mallopt(_M_TOP_PAD, _HEAP_MAX) == 1,
    ]
  )
  if took:
    if config is None:
      import jax  # importing jax does not start the backend

      config = jax.config
    config.update("jax_cpu_enable_async_dispatch", False)
  return took


def apply(environ: MutableMapping[str, str] | None = None) -> dict:
  """Applies the settings of the module docstring to this process; call it before the first
  jax computation (arenas are per thread, and XLA reads its flags when the backend starts).
  Returns {"xla_flags": bool, "allocator": bool}: what was applied."""
  env = os.environ if environ is None else environ
  if env.get("PANOJAX_CPU_SETUP", "1") == "0" or not _cpu_only(env):
    return {"xla_flags": False, "allocator": False}
  return {"xla_flags": set_xla_flags(env), "allocator": keep_freed_memory()}
