"""XLA:CPU options panojax turns on by default (before the jax backend starts).

XLA:CPU's YNNPACK dot fusion (`--xla_cpu_experimental_ynn_fusion_type=dot`, off by default in
jaxlib 0.10) runs the convolutions through YNNPACK. Measured here, 2 cores, jaxlib 0.10.2:
64->64 3x3 convolution forward + backward 92 -> 30 ms; the paper's feature extractor on 4 views
at 256x512, forward + backward, 21.6 -> 8.1 s; the paper's level-1 3D aggregation (depth taps
of 2D convolutions), forward 13.3 -> 3.5 s and forward + backward 50.9 -> 16.0 s. The
quickstart's narrow steps are unchanged (within noise).

XLA reads XLA_FLAGS once, when the backend starts, so this must run before the first jax
computation: `import panojax` does it. A flag already in XLA_FLAGS is left as the user set it;
`PANOJAX_XLA_DEFAULTS=0` turns the defaults off. Only jaxlib versions known to have the flag get
it (an unknown flag aborts XLA).
"""

import importlib.metadata
import os

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
_TESTED = ((0, 10), (0, 11))     # jaxlib [0.10, 0.11): the versions the flag was measured on


def _jaxlib_version():
  try:
    parts = importlib.metadata.version("jaxlib").split(".")[:2]
    return tuple(int(p) for p in parts)
  except (importlib.metadata.PackageNotFoundError, ValueError):
    return None


def apply(environ=None):
  """Adds the defaults to `environ` (os.environ) where wanted; returns whether YNN is asked."""
  env = os.environ if environ is None else environ
  flags = env.get("XLA_FLAGS", "")
  if YNN_FLAG in flags:
    return ynn_requested(env)
  version = _jaxlib_version()
  if env.get("PANOJAX_XLA_DEFAULTS", "1") == "0" or version is None or not (
      _TESTED[0] <= version < _TESTED[1]):
    return False
  env["XLA_FLAGS"] = f"{flags} {YNN_FLAG}=dot".strip()
  return True


def ynn_requested(environ=None):
  """Whether XLA_FLAGS asks for YNNPACK dot fusion (which makes per-tap 2D convolutions the
  fastest 3D convolution on CPU, see `panojax.models.layers.default_impl`)."""
  env = os.environ if environ is None else environ
  for item in env.get("XLA_FLAGS", "").split():
    if item.startswith(YNN_FLAG + "="):
      return bool({"dot", "+dot"} & set(item.split("=", 1)[1].split(",")))
  return False
