"""Shared test set-up: persistent compilation cache, hypothesis profile, rendered scenes."""

import os
import pathlib

from panojax import cpu_setup

cpu_setup.apply()  # as the bin/ entry points do: the tests run the kernels users run
# The tests' shapes are tiny, so XLA's compile time is most of their time: backend optimisation
# level 0 compiles about twice as fast (the tiny train step 45 -> 23 s) the same programs. The
# CLI tests' subprocesses inherit it; the one execution-bound test (test_stereo_training)
# trains in a child with full optimisation. A level the user set is kept.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
  ).strip()

import hypothesis  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

_CACHE = os.environ.get("PANOJAX_JAX_CACHE", str(pathlib.Path.home() / ".cache" / "panojax-jax"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
# The CLI tests' subprocesses share the cache too (a predict.py run on the tiny model: 46-50 s
# without it, 13-23 s with it).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

hypothesis.settings.register_profile(
  "panojax", deadline=None, max_examples=25, derandomize=True, print_blob=True
)
hypothesis.settings.load_profile("panojax")


@pytest.fixture(scope="session")
def stereo_scene():
  """A synthetic scene at 128x256 seen from the reference camera and from moved cameras."""
  from panojax.data import synthetic

  translations = {
    "up24": (0.0, 0.24, 0.0),
    "down24": (0.0, -0.24, 0.0),
    "up40": (0.0, 0.40, 0.0),
    "right24": (0.24, 0.0, 0.0),
    "oblique": (0.15, 0.1, -0.12),
  }
  scene = synthetic.make_scene(7, 3)
  rgb, depth = synthetic.render_scene(scene, 128, 256)
  views = {k: synthetic.render_scene(scene, 128, 256, t) for k, t in translations.items()}
  return {
    "rgb": rgb,
    "depth": depth,
    "views": views,
    "translations": {k: np.array(t, np.float32) for k, t in translations.items()},
  }


def depth_edges(depth, *, rel=0.03, grow=2):
  """Pixels within `grow` of a depth discontinuity (relative jump > rel), wrap in longitude."""
  d = np.asarray(depth, np.float64)
  jump = np.zeros(d.shape, bool)
  jump[:-1] |= np.abs(d[1:] - d[:-1]) > rel * d[:-1]
  jump[1:] |= np.abs(d[1:] - d[:-1]) > rel * d[1:]
  right = np.roll(d, -1, axis=1)
  jump |= np.abs(right - d) > rel * d
  jump |= np.roll(np.abs(right - d) > rel * d, 1, axis=1)
  out = jump.copy()
  for _ in range(grow):
    grown = out.copy()
    grown[1:] |= out[:-1]
    grown[:-1] |= out[1:]
    grown |= np.roll(out, 1, axis=1) | np.roll(out, -1, axis=1)
    out = grown
  return out
