"""Comparing pytrees of arrays computed by two different programs."""

import jax
import numpy as np


def assert_leaves_close(a, b, rtol):
  """Each leaf of `b` equals `a`'s within `rtol` of that leaf's largest magnitude, or of a
  thousandth of the whole tree's where that is larger: a value whose true size is zero (a
  bias before BatchNorm has a zero gradient) is rounding noise, and its sign and size differ
  from one CPU's compile to another's."""
  leaves = [np.asarray(x, np.float64) for x in jax.tree.leaves(a)]
  tree_scale = max(float(np.max(np.abs(x), initial=0.0)) for x in leaves)
  paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(a)[0]]
  for path, x, y in zip(paths, leaves, jax.tree.leaves(b), strict=True):
    scale = max(float(np.max(np.abs(x), initial=0.0)), 1e-3 * tree_scale)
    np.testing.assert_allclose(
      np.asarray(y, np.float64), x, rtol=rtol, atol=rtol * scale, err_msg=path
    )
