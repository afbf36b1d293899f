"""The kernel policy: which exact formulation of a convolution or reduction the ops trace.

  "xla"   the plain `lax` ops (native 3D and transposed convolutions, `jnp.sum` statistics):
          what GPUs and TPUs run best, and the reference every other form is tested against.
  "cpu"   the forms that XLA:CPU runs several times faster (3D convolutions as sums of 2D
          ones over the depth taps, transposed convolutions by their sub-pixel phases,
          Winograd for the wide 3x3 layers, space-to-depth for stride 2, matmuls for 1x1 and
          one-channel outputs, halving row sums). Same maths; tested for equality.
  "auto"  "cpu" when the platform is the CPU, "xla" otherwise (the default). The platform is
          the default backend's, or the one `target` names while a function is traced for
          `jax.export` to another platform; `for_platforms` traces a function for several.

The model config names a policy (`model.kernels`) and `PanoDepth` traces its forward inside
`use(kernels)`; an op called directly takes `kernels=` or follows the innermost `use`. The
choice is made when a function is traced, from these arguments alone (no environment variable):
a model's policy is part of its static config, so jit's cache sees it.
"""

import contextlib
import contextvars
import functools
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import jax

KERNELS = ("auto", "xla", "cpu")

_current = contextvars.ContextVar("panojax_kernels", default="auto")
_target = contextvars.ContextVar("panojax_target_platform", default=None)


def check(kernels: str) -> str:
  if kernels not in KERNELS:
    raise ValueError(f"kernels: expected one of {KERNELS}, got {kernels!r}")
  return kernels


@contextlib.contextmanager
def scoped(var: contextvars.ContextVar, value: Any) -> Iterator[None]:
  """Sets the context variable `var` to `value` inside the block (a trace-time setting)."""
  token = var.set(value)
  try:
    yield
  finally:
    var.reset(token)


def use(kernels: str) -> contextlib.AbstractContextManager:
  """Traces the ops called inside with `kernels` ("auto", "xla" or "cpu")."""
  return scoped(_current, check(kernels))


def resolve(kernels: str | None = None) -> str:
  """ "xla" or "cpu": `kernels` (None: the innermost `use`, else "auto") with "auto" resolved for
  the default backend."""
  kernels = check(_current.get() if kernels is None else kernels)
  if kernels == "auto":
    return "cpu" if (_target.get() or jax.default_backend()) == "cpu" else "xla"
  return kernels


def target(platform: str) -> contextlib.AbstractContextManager:
  """Resolves "auto" for `platform` ("cpu", "cuda", "rocm", "tpu") rather than the default
  backend, while a function is traced for lowering there (jax.export)."""
  return scoped(_target, platform)


def for_platforms(fn: Callable, platforms: Sequence[str]) -> Callable:
  """`fn` traced so that "auto" resolves for each of `platforms` it is lowered for: one trace
  when they all take the same forms, else the CPU's and the others' chosen by
  `jax.lax.platform_dependent` (the compiler on each platform sees only its own)."""
  platforms = tuple(platforms)
  if not platforms:
    raise ValueError("platforms: need at least one")

  def traced_for(platform):
    @functools.wraps(fn)
    def branch(*args):
      with target(platform):
        return fn(*args)

    return branch

  cpu = [p for p in platforms if p == "cpu"]
  others = [p for p in platforms if p != "cpu"]
  if not (cpu and others):
    return traced_for(platforms[0])
  return lambda *args: jax.lax.platform_dependent(
    *args, cpu=traced_for("cpu"), default=traced_for(others[0])
  )
