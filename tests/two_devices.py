"""Run as a script with 2 forced host devices: one train step on a 2-device mesh equals the
same step on 1 device (same global batch). Prints MAX_DIFF=<float>."""

import os
import sys

os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + \
    " --xla_force_host_platform_device_count=2"
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from configs.tiny import get_config  # noqa: E402
from panojax import train  # noqa: E402
from panojax.data import synthetic  # noqa: E402


def main():
  assert jax.device_count() == 2, jax.devices()
  c = get_config("two_stage")
  ds = synthetic.SyntheticScenes(seed=5, height=64, width=128, length=2)
  batch = {k: np.stack([ds[i][k] for i in range(2)]) for k in ("rgb", "depth", "mask")}
  results = []
  for devices in (jax.devices()[:1], jax.devices()):
    mesh = jax.make_mesh((len(devices),), ("data",), devices=devices,
                         axis_types=(jax.sharding.AxisType.Auto,))
    graphdef, state = train.create_state(c)
    state = train.replicate(state, mesh)
    step = train.make_train_step(graphdef, c)
    for _ in range(2):
      state, m = step(state, train.shard_batch(batch, mesh))
    results.append((jax.tree.map(np.asarray, state), float(m["loss"])))
  (s1, l1), (s2, l2) = results
  diffs = [float(np.max(np.abs(a - b))) if a.size else 0.0
           for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s2), strict=True)]
  print(f"LOSS1={l1} LOSS2={l2} MAX_DIFF={max(diffs)}")


if __name__ == "__main__":
  main()
