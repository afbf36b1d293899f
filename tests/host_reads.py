"""Run as `python tests/host_reads.py WORKDIR`: trains the tiny CoordNet 6 steps (logs,
evaluations and checkpoints every 3) with jax's asynchronous dispatch, as on a GPU, and prints
one JSON line: the steps after which the loop waited for the step's results before asking for
the next batch.

Each step's outputs are made to depend on a slow computation, so the loop finds them still
running when it asks for the next batch, unless it read one of them (int(), np.asarray,
device_get) and so waited. jax's transfer guard sees no transfers on a CPU; this sees the wait
itself. Not under the tests' process settings: `cpu_setup` runs computations on the calling
thread, where every call waits."""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from panojax import training  # noqa: E402
from panojax.configs.tiny import get_config  # noqa: E402
from panojax.training import loop  # noqa: E402
from panojax.training import step as step_lib  # noqa: E402

done, waited, outputs = [0], [], []


@jax.jit
def slowly(out):
  a = jnp.full((512, 512), 1e-3)
  slow = jax.lax.fori_loop(0, 40, lambda i, a: jnp.tanh(a @ a), a)[0, 0] * 0
  numeric = lambda v: jnp.issubdtype(v.dtype, jnp.number) or v.dtype == bool
  return jax.tree.map(lambda v: v + slow.astype(v.dtype) if numeric(v) else v, out)


def slowed(step):
  def run(*args):
    out = slowly(step(*args))
    done[0] += 1
    outputs[:] = [v for v in jax.tree.leaves(out) if isinstance(v, jax.Array)]
    return out

  return run


class Watched:
  """The training data, noting whether the last step had finished when a batch is asked for."""

  def __init__(self, it):
    self.it = it

  def __next__(self):
    if outputs and all(v.is_ready() for v in outputs):
      waited.append(done[0])
    return next(self.it)

  def __getattr__(self, name):
    return getattr(self.it, name)


real_steps, real_data = step_lib.train_steps, loop._train_data
step_lib.train_steps = lambda g, c: step_lib.TrainSteps(*map(slowed, real_steps(g, c)))
loop._train_data = lambda *a: (lambda it, val: (Watched(it), val))(*real_data(*a))
c = get_config("coarse")
c.train.num_steps = 1
training.train(c, os.path.join(sys.argv[1], "warm-up"), progress=False)  # compiles, then runs
done[0], waited[:], outputs[:] = 0, [], []  # a first call waits for its compilation
c.train.num_steps = 6
c.train.log_every = c.train.checkpoint_every = c.eval.every = 3
training.train(c, os.path.join(sys.argv[1], "run"), progress=False)
print(json.dumps({"steps": done[0], "waited": waited}))
