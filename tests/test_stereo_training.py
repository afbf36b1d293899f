"""A real training check: the SWL matters.

The stereo net, in stereo-only mode on exact synthetic views (as the paper's stereo ablations
use GT views), trained briefly on a handful of scenes, generalises to held-out scenes much
better with the spherical warp than with the "sample on disparity" baseline, whose
latitude-independent shift is wrong away from the equator. (Overfitting a single scene does
not separate them: the net memorises the scene whatever the warp — seen here, AbsRel 0.040 vs
0.042 after 60 steps — so the check is on held-out scenes.)

One short run is chaotic (float rounding and the initial draw move the ratio of held-out
AbsRel a lot), so the check runs two seeds on 8 held-out scenes. Both spherical warps must beat
the baseline on every seed, and the exact warp by 10% on average. The linear SWL is held to no
margin: the seeded ablation (docs/ablations/REPORT.md, five seeds) puts its gain over disparity
sampling near 7%, too close to a 10% bar for two short runs. It is heavy, hence `slow`. The training runs in a child process compiled with XLA's full
optimisation (the test process compiles at level 0, see conftest.py, which is slower to run).
"""

import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from panojax import inference
from panojax.configs.tiny import get_config
from panojax.data import synthetic
from panojax.training import evaluation
from panojax.training import state as state_lib
from panojax.training import step as step_lib

STEPS = 240
SEEDS = (0, 1)
NUM_TRAIN, NUM_HELD_OUT = 8, 8


def small_stereo_config(warp):
  c = get_config("stereo")
  s = c.model.stereo
  s.width, s.blocks = 8, (1, 2, 1, 1)
  s.feature_channels, s.volume_channels = (16, 8, 4), (8, 8, 4)
  s.spp_scales, s.planes = (16, 8, 4), (24, 12)
  s.warp = warp
  c.optim.lr_stereo = 2e-3
  c.loss.stereo_weight = 1.0
  return c


def make_scenes():
  c = get_config("stereo")
  n = NUM_TRAIN + NUM_HELD_OUT
  ds = synthetic.SyntheticScenes(
    seed=11, height=64, width=128, length=n, translations=np.asarray(c.model.views)
  )
  exs = [ds[i] for i in range(n)]
  stack = lambda idx: {
    k: jnp.asarray(np.stack([exs[i][k] for i in idx])) for k in evaluation.MODEL_INPUTS
  }
  return [stack([i, i + 1]) for i in range(0, NUM_TRAIN, 2)], stack(range(NUM_TRAIN, n))


def train_and_eval(scenes, warp, seed):
  batches, held_out = scenes
  c = small_stereo_config(warp)
  c.seed = seed
  graphdef, state = state_lib.create_state(c)
  step = step_lib.make_train_step(graphdef, c)
  for i in range(STEPS):
    state, _ = step(state, batches[i % len(batches)])
  model_graphdef = inference.abstract_model(c.model)[0]
  _, per_image = step_lib.eval_step(model_graphdef, c)(state[0], held_out)
  return float(np.mean(per_image["metric/abs_rel"]))


def held_out_abs_rel():
  """{warp: [held-out AbsRel per seed]} of the three warps."""
  scenes = make_scenes()
  return {
    w: [train_and_eval(scenes, w, seed) for seed in SEEDS] for w in ("exact", "linear", "disparity")
  }


@pytest.mark.heavy
def test_spherical_warp_beats_disparity_sampling():
  env = dict(os.environ)
  env["XLA_FLAGS"] = env.get("XLA_FLAGS", "").replace("--xla_backend_optimization_level=0", "")
  child = subprocess.run(
    [sys.executable, "-m", "tests.test_stereo_training"],
    env=env,
    capture_output=True,
    text=True,
    timeout=3000,
  )
  assert child.returncode == 0, child.stderr[-3000:]
  per_seed = json.loads(child.stdout.strip().splitlines()[-1])
  print(
    f"\nheld-out AbsRel after {STEPS} steps, seeds {SEEDS}:",
    {k: [round(v, 4) for v in vs] for k, vs in per_seed.items()},
  )
  for w in ("exact", "linear"):
    assert all(e < d for e, d in zip(per_seed[w], per_seed["disparity"], strict=True)), per_seed
  assert np.mean(per_seed["exact"]) < 0.9 * np.mean(per_seed["disparity"]), per_seed


if __name__ == "__main__":
  from panojax import cpu_setup

  cpu_setup.apply()
  print(json.dumps(held_out_abs_rel()))
