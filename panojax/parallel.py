"""Data parallelism: one `data` mesh axis over every device, on one host or many.

The batch is sharded on the `data` axis and the train state replicated, so jit inserts the
gradient all-reduce and BatchNorm sees the global batch. With several processes each host
feeds its own rows of the global batch (`shard_batch`) and reads its own rows back
(`process_rows`).
"""

import os
from typing import Any

import jax
import numpy as np


def maybe_initialize_distributed() -> None:
  """Calls jax.distributed.initialize() when the environment describes several processes.

  Recognised: JAX_COORDINATOR_ADDRESS + JAX_NUM_PROCESSES + JAX_PROCESS_ID (explicit), or a
  SLURM / Open MPI / Cloud TPU environment, which jax detects on its own.
  """
  env = os.environ
  explicit = "JAX_COORDINATOR_ADDRESS" in env and int(env.get("JAX_NUM_PROCESSES", "1")) > 1
  cluster = int(env.get("SLURM_NTASKS", "1")) > 1 or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
  if explicit:
    jax.distributed.initialize(
      env["JAX_COORDINATOR_ADDRESS"], int(env["JAX_NUM_PROCESSES"]), int(env["JAX_PROCESS_ID"])
    )
  elif cluster:
    jax.distributed.initialize()


def make_mesh() -> jax.sharding.Mesh:
  """All devices on one `data` axis; Auto axis type: jit propagates shardings (no explicit
  sharding annotations are needed inside the model)."""
  return jax.make_mesh((jax.device_count(),), ("data",), axis_types=(jax.sharding.AxisType.Auto,))


def shard_batch(batch: Any, mesh: jax.sharding.Mesh) -> Any:
  """Host-local numpy batch -> global jax arrays sharded over the `data` axis."""
  sharding = jax.NamedSharding(mesh, jax.P("data"))
  return jax.tree.map(
    lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch
  )


def replicate(tree: Any, mesh: jax.sharding.Mesh) -> Any:
  """`tree`'s arrays placed whole on every device of `mesh`."""
  return jax.device_put(tree, jax.NamedSharding(mesh, jax.P()))


def process_rows(x: jax.Array) -> np.ndarray:
  """This process's rows of a global array sharded on axis 0 over the `data` axis (what it fed
  `shard_batch`), as numpy; the whole array when one process holds all of it."""
  if x.is_fully_addressable:
    return np.asarray(x)
  shards = {}
  for shard in x.addressable_shards:  # replicas of a slice are the same rows: keep one
    shards.setdefault(shard.index[0].indices(x.shape[0])[:2], shard.data)
  return np.concatenate([np.asarray(shards[k]) for k in sorted(shards)])
