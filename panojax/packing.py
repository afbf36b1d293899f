"""A pytree of arrays packed for saving: one flat array per dtype, and a layout.

orbax and tensorstore pay a fixed cost per array they write, whatever its size, and the paper
model's train state has some 1800 arrays, so a checkpoint stores the packed form
(`bin/bench.py --suite training` times both). The layout lists each leaf's path, shape and
dtype in order; unpacking checks it against the target structure.
"""

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def pack(state: Any) -> tuple[dict, dict]:
  """({dtype name: 1-D numpy array}, layout) of a pytree of arrays: the leaves in tree order,
  flattened and concatenated per dtype (dtypes with no values left out); layout lists
  [path, shape, dtype name] per leaf."""
  flat = jax.tree_util.tree_flatten_with_path(state)[0]
  local = []
  for path, leaf in flat:
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
      raise TypeError(
        f"checkpoint: {jax.tree_util.keystr(path)} is a typed PRNG key array; "
        "store its jax.random.key_data instead"
      )
    if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
      if not leaf.is_fully_replicated:
        raise ValueError(
          f"checkpoint: {jax.tree_util.keystr(path)} is sharded across "
          "processes; the train state is expected replicated"
        )
      leaf = leaf.addressable_data(0)  # this process's copy
    local.append(leaf)
  groups, layout = {}, []
  for (path, _), value in zip(flat, jax.device_get(local), strict=True):
    value = np.asarray(value)
    groups.setdefault(value.dtype.name, []).append(value.ravel())
    layout.append([jax.tree_util.keystr(path), list(value.shape), value.dtype.name])
  packed = {k: np.concatenate(v) for k, v in groups.items()}
  return {k: v for k, v in packed.items() if v.size}, layout  # orbax refuses empty arrays


def unpack(packed: dict, layout: dict, abstract_state: Any) -> Any:
  """The pytree of `abstract_state` (arrays or ShapeDtypeStructs) from `pack`'s output; raises
  ValueError naming the first leaf whose path, shape or dtype differs from the layout's."""
  packed = {k: np.asarray(v) for k, v in packed.items()}
  flat, treedef = jax.tree_util.tree_flatten_with_path(abstract_state)
  want = [[jax.tree_util.keystr(p), list(x.shape), np.dtype(x.dtype).name] for p, x in flat]
  for i, (w, have) in enumerate(zip(want, layout, strict=False)):
    if list(have) != w:
      raise ValueError(
        f"leaf {i}: the model has {w[0]} {tuple(w[1])} {w[2]}, the checkpoint "
        f"{have[0]} {tuple(have[1])} {have[2]}"
      )
  if len(want) != len(layout):
    raise ValueError(f"the model has {len(want)} state arrays, the checkpoint {len(layout)}")
  need = {}
  for _, shape, dtype in layout:
    need[dtype] = need.get(dtype, 0) + math.prod(shape)
  have = {k: int(np.size(v)) for k, v in packed.items()}
  if {k: n for k, n in need.items() if n} != {k: n for k, n in have.items() if n}:
    raise ValueError(f"the packed arrays hold {have} values, the layout {need}")
  offsets = dict.fromkeys(need, 0)
  values = []
  for _, shape, dtype in layout:
    start, n = offsets[dtype], math.prod(shape)
    flat_values = packed[dtype] if n else np.zeros((0,), dtype)
    values.append(flat_values[start : start + n].reshape(shape))
    offsets[dtype] = start + n
  shardings = [getattr(x, "sharding", None) for _, x in flat]
  leaves = [
    jax.device_put(v, s) if s is not None else jnp.asarray(v)
    for v, s in zip(values, shardings, strict=True)
  ]
  return jax.tree_util.tree_unflatten(treedef, leaves)
