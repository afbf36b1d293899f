"""Reductions that XLA:CPU runs slowly as one reduce, written as halving elementwise ops under
the "cpu" kernel policy: BatchNorm's channel sums, and a cost volume's reductions over planes.
Same maths as `jnp.sum` / `jnp.max` (tested for equality); "xla" keeps the one reduce.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp

from panojax.ops import policy

_HALVING_MIN_SIZE = 1 << 18


def channel_sum(a: jax.Array, kernels: str = "xla") -> jax.Array:
  """Sum of [..., W, C] over all axes but the last: [C].

  "cpu": each example's rows of W*C values (the leading axis is the batch) added pairwise (the
  two halves of the rows while their number is even), then the rest, then over W and the batch.
  XLA:CPU turns one long reduction into a reduce-window it does not vectorise; the halving adds
  are vector adds fused with the producer. They never pair rows of two examples, so a batch
  sharded over devices needs one [C]-sized all-reduce, not a move of feature maps between
  devices. Arrays under 2^18 values keep the one sum (little to gain there, longer compiles).
  "xla": one `jnp.sum`.
  """
  c = a.shape[-1]
  if kernels == "xla":
    return jnp.sum(a.reshape(-1, c), axis=0)
  rows = a.reshape((a.shape[0] if a.ndim > 2 else 1), -1, a.shape[-2] * c)
  if a.size >= _HALVING_MIN_SIZE:
    while rows.shape[1] > 1 and rows.shape[1] % 2 == 0:
      half = rows.shape[1] // 2
      rows = rows[:, :half] + rows[:, half:]
  return rows.sum(axis=(0, 1)).reshape(-1, c).sum(axis=0)


def reduce_leading(op: Callable, a: jax.Array) -> jax.Array:
  """`op` (jnp.maximum or jnp.add) of [D, ...] over its leading axis D (a cost volume's
  planes).

  Under the "cpu" kernel policy as elementwise ops on whole slices (the two halves while D is
  even, then the rest one by one): XLA:CPU's reduce over the major axis of a cost volume does not
  vectorise, and recomputes the fused producers in every reduction that reads them
  (docs/benchmarks.md). Otherwise one `jnp.max` / `jnp.sum`."""
  if policy.resolve() == "xla":
    return (jnp.max if op is jnp.maximum else jnp.sum)(a, axis=0)
  while a.shape[0] > 1 and a.shape[0] % 2 == 0:
    a = op(a[: a.shape[0] // 2], a[a.shape[0] // 2 :])
  out = a[0]
  for i in range(1, a.shape[0]):
    out = op(out, a[i])
  return out
