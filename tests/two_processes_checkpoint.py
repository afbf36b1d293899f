"""Run as `python tests/two_processes_checkpoint.py PROCESS_ID PORT DIR`, once per process of a
2-process CPU cluster: a replicated state on the global 2-device mesh (not fully addressable
from either process) is saved packed and restored with the replicated sharding. Prints one
JSON line with what this process restored."""

import json
import os
import pathlib
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from tests import two_processes  # noqa: E402

pid, (directory,) = two_processes.join()
directory = pathlib.Path(directory)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from panojax import checkpoint, parallel  # noqa: E402

mesh = parallel.make_mesh()
state = parallel.replicate(
  {0: {"w": jnp.arange(6.0).reshape(2, 3)}, 1: {"count": jnp.asarray(3, jnp.int32)}}, mesh
)
ck = checkpoint.Checkpoints(directory, save_every=1)
ck.save(1, state, {"position": 7})
ck.wait()
abstract = jax.tree.map(
  lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state
)
restored, data = ck.restore(1, abstract)
ck.close()
print(
  json.dumps(
    {
      "process": pid,
      "fully_addressable": state[0]["w"].is_fully_addressable,
      "w": np.asarray(restored[0]["w"].addressable_data(0)).tolist(),
      "count": int(restored[1]["count"].addressable_data(0)),
      "data": data,
      "replicated": bool(restored[0]["w"].sharding.is_fully_replicated),
      "devices": len(restored[0]["w"].sharding.device_set),
    }
  )
)
