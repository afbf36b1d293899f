"""Input checks at the public boundary: each raises ValueError naming the argument.

Shape checks work under `jit` (shapes are static); value checks (finite, non-negative) only run
on concrete arrays and are skipped for tracers, so a jitted caller validates before it jits.
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike


def as_float(x: ArrayLike) -> jax.Array:
  """x as a jax array, integer inputs (pixel indices) as float32, float ones as they are."""
  x = jnp.asarray(x)
  return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _is_concrete(x):
  return not isinstance(x, jax.core.Tracer)


def check_rank(x: ArrayLike, name: str, ranks: int | Sequence[int]) -> None:
  """Raises unless `x.ndim` is one of `ranks`."""
  ranks = (ranks,) if isinstance(ranks, int) else tuple(ranks)
  if np.ndim(x) not in ranks:
    want = " or ".join(str(r) for r in ranks)
    raise ValueError(f"{name}: expected rank {want}, got shape {tuple(np.shape(x))}")


def check_erp_shape(height: int, width: int, name: str, hint: str = "") -> None:
  """Raises unless (height, width) is an equirectangular size, W == 2H (the one place that
  says so); `hint` ends the message (what the caller can do about it)."""
  if height < 1 or width != 2 * height:
    raise ValueError(f"{name}: equirectangular maps need W == 2H, got H={height}, W={width}{hint}")


def check_image(image: ArrayLike, name: str = "image", *, batched: bool = False) -> None:
  """[H, W, C] (or [B, H, W, C] when batched) equirectangular image."""
  check_rank(image, name, 4 if batched else 3)
  h, w = np.shape(image)[-3:-1]
  check_erp_shape(h, w, name)


def check_depth(
  depth: ArrayLike, name: str = "depth", *, batched: bool = False, allow_stack: bool = False
) -> None:
  """[H, W] depth in metres (or [..., H, W] when allow_stack); finite and >= 0 where concrete."""
  if allow_stack:
    if np.ndim(depth) < 2:
      raise ValueError(f"{name}: expected [..., H, W], got shape {tuple(np.shape(depth))}")
  else:
    check_rank(depth, name, 3 if batched else 2)
  h, w = np.shape(depth)[-2:]
  check_erp_shape(h, w, name)
  if _is_concrete(depth):
    d = np.asarray(depth)
    if not np.all(np.isfinite(d)):
      raise ValueError(
        f"{name}: contains {int(np.sum(~np.isfinite(d)))} non-finite values "
        "(readers turn invalid depth into 0 with a mask)"
      )
    if np.any(d < 0):
      raise ValueError(f"{name}: contains negative depth (min {float(d.min()):.4g} m)")


def check_same_hw(a: ArrayLike, b: ArrayLike, name_a: str, name_b: str) -> None:
  if tuple(np.shape(a))[-3:-1] != tuple(np.shape(b))[-2:]:
    raise ValueError(
      f"{name_a} and {name_b}: spatial sizes differ, {tuple(np.shape(a))} vs {tuple(np.shape(b))}"
    )


def check_translation(t: ArrayLike, name: str = "translation") -> jax.Array:
  if np.shape(t) != (3,):
    raise ValueError(f"{name}: expected a 3-vector (metres), got shape {tuple(np.shape(t))}")
  if _is_concrete(t) and not np.all(np.isfinite(np.asarray(t))):
    raise ValueError(f"{name}: non-finite translation {np.asarray(t)}")


def check_positive(value: float, name: str) -> None:
  """Raises unless a concrete scalar `value` is > 0 (a traced one is not checked)."""
  if _is_concrete(value) and not np.all(np.asarray(value) > 0):
    raise ValueError(f"{name}: need > 0, got {value}")
