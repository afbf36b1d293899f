"""Run as a script with 8 forced host devices: compiles the tiny model's training step with the
batch sharded over an 8-way `data` mesh and the state replicated, under the kernel policy named
by argv[1] ("xla": what GPUs and TPUs run; "cpu"), and prints one JSON line: every collective
of the compiled HLO with its operand element counts, and the state's largest leaf."""

import json
import os
import re
import sys

os.environ["XLA_FLAGS"] = (
  os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from panojax import parallel  # noqa: E402
from panojax.configs.tiny import get_config  # noqa: E402
from panojax.training import state as state_lib  # noqa: E402
from panojax.training import step as step_lib  # noqa: E402

COLLECTIVES = (
  "all-reduce",
  "all-gather",
  "all-to-all",
  "collective-permute",
  "reduce-scatter",
  "collective-broadcast",
)


def collectives(hlo):
  """[(op, [element count of each array in its result])] of an HLO module's text."""
  found = []
  for line in hlo.splitlines():
    m = re.search(r"= (\([^=]*\)|\S+) (" + "|".join(COLLECTIVES) + r")(-start)?\(", line)
    if m:
      shapes = re.findall(r"[a-z0-9]+\[([0-9,]*)\]", m[1])
      sizes = [eval("*".join(s.split(",")) or "1") for s in shapes]  # noqa: S307 - digits only
      found.append((m[2], sizes))
  return found


def main():
  assert jax.device_count() == 8, jax.devices()
  c = get_config("two_stage")
  c.model.kernels = sys.argv[1]
  c.train.batch_size = 8
  mesh = parallel.make_mesh()
  graphdef, _ = state_lib.create_state(c)
  abstract = state_lib.abstract_state(c)
  state = jax.tree.map(
    lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=jax.NamedSharding(mesh, jax.P())),
    abstract,
  )
  batch = state_lib.abstract_batch(c, jax.NamedSharding(mesh, jax.P("data")))
  step = step_lib.make_train_step(graphdef, c)
  hlo = step.lower(state, batch).compile().as_text()
  largest = max(x.size for x in jax.tree.leaves(abstract))
  print(
    json.dumps(
      {
        "collectives": collectives(hlo),
        "largest_state_leaf": largest,
        "activation": c.data.height * 2 * c.data.height,
      }
    )
  )


if __name__ == "__main__":
  main()
