"""Run as a script with 2 forced host devices: one train step on a 2-device mesh equals the
same step on 1 device (same global batch). Prints the loss, gradient norm and BatchNorm
statistics (global over the batch) of both, and the largest parameter difference."""

import os
import sys

os.environ["XLA_FLAGS"] = (
  os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from panojax import parallel  # noqa: E402
from panojax.configs.tiny import get_config  # noqa: E402
from panojax.data import synthetic  # noqa: E402
from panojax.training import state as state_lib  # noqa: E402
from panojax.training import step as step_lib


def main():
  assert jax.device_count() == 2, jax.devices()
  c = get_config("two_stage")
  ds = synthetic.SyntheticScenes(seed=5, height=64, width=128, length=2)
  batch = {k: np.stack([ds[i][k] for i in range(2)]) for k in ("rgb", "depth", "mask")}
  results = []
  for devices in (jax.devices()[:1], jax.devices()):
    mesh = jax.make_mesh(
      (len(devices),), ("data",), devices=devices, axis_types=(jax.sharding.AxisType.Auto,)
    )
    graphdef, state = state_lib.create_state(c)
    state = parallel.replicate(state, mesh)
    step = step_lib.make_train_step(graphdef, c)
    state, m = step(state, parallel.shard_batch(batch, mesh))
    stats = nnx.state(nnx.merge(graphdef, state)[0], nnx.BatchStat)
    params = nnx.state(nnx.merge(graphdef, state)[0], nnx.Param)
    results.append(
      (
        jax.tree.map(np.asarray, stats),
        jax.tree.map(np.asarray, params),
        float(m["loss"]),
        float(m["grad_norm"]),
      )
    )
  (b1, p1, l1, g1), (b2, p2, l2, g2) = results
  diff = lambda t1, t2: max(
    float(np.max(np.abs(a - b))) if a.size else 0.0
    for a, b in zip(jax.tree.leaves(t1), jax.tree.leaves(t2), strict=True)
  )
  print(f"LOSS={l1},{l2} GRAD_NORM={g1},{g2} BN_DIFF={diff(b1, b2)} PARAM_DIFF={diff(p1, p2)}")


if __name__ == "__main__":
  main()
