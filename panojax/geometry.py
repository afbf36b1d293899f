"""Equirectangular (ERP) geometry: pixels <-> angles <-> rays <-> points (docs/design.md, 1).

Conventions: pixel (i, j) has its centre at (i + 0.5, j + 0.5); continuous pixel coordinates
returned here put the centre of pixel i at i (so they index arrays directly).
  lon = 2 pi (j + 0.5) / W - pi      (column 0 at the back, lon = 0 at the image centre)
  lat = pi / 2 - pi (i + 0.5) / H    (row 0 at the top)
Camera frame: x right, y up, z forward; ray r = (cos lat sin lon, sin lat, cos lat cos lon).
Depth is the Euclidean distance to the camera centre, in metres.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from panojax import validate


def angles_to_pixel(
  lat: ArrayLike, lon: ArrayLike, height: int, width: int
) -> tuple[jax.Array, jax.Array]:
  """(lat, lon) radians -> continuous (i, j), the inverse of the module docstring's pixel map.

  Columns are not wrapped: lon in [-pi, pi) gives j in [-0.5, W - 0.5).
  """
  i = (jnp.pi / 2 - lat) * height / jnp.pi - 0.5
  j = (lon + jnp.pi) * width / (2 * jnp.pi) - 0.5
  return i, j


def _atan(t):
  """Cephes' single-precision arctan: range reduction to |x| <= tan(pi/8), then a polynomial."""
  a = jnp.abs(t)
  big = a > 2.414213562373095
  mid = (a > 0.41421356237309503) & ~big
  x = jnp.where(big, -1.0 / jnp.where(big, a, 1.0), jnp.where(mid, (a - 1.0) / (a + 1.0), a))
  base = jnp.where(big, jnp.pi / 2, jnp.where(mid, jnp.pi / 4, 0.0))
  z = x * x
  poly = (
    (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1) * z
  ) * x + x
  return jnp.sign(t) * (base + poly)


def atan2(y: ArrayLike, x: ArrayLike) -> jax.Array:
  """arctan2 that vectorises on CPU (XLA's is a scalar libm call there).

  Same accuracy as XLA's for float32 (max error ~2.5e-7 rad); float64 inputs use jnp.arctan2.
  """
  y, x = jnp.asarray(y), jnp.asarray(x)
  if jnp.result_type(y, x) == jnp.float64:
    return jnp.arctan2(y, x)
  base = _atan(y / jnp.where(x == 0, 1.0, x))
  return jnp.where(
    x > 0,
    base,
    jnp.where(x < 0, jnp.where(y >= 0, base + jnp.pi, base - jnp.pi), jnp.sign(y) * (jnp.pi / 2)),
  )


def rays_to_angles(xyz: ArrayLike) -> tuple[jax.Array, jax.Array]:
  """Vectors [..., 3] (any length > 0) -> (lat, lon), lon in (-pi, pi]."""
  x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
  return atan2(y, jnp.sqrt(x * x + z * z)), atan2(x, z)


@functools.lru_cache(maxsize=32)
def erp_grid_np(height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(lat [H, W], lon [H, W], unit rays [H, W, 3]) of the pixel centres as float32 numpy
  arrays (computed in float64; cached: do not write to them). The one definition of the ERP
  grid: `erp_grid`, `erp_rays` and the synthetic renderer read it."""
  lat = np.pi / 2 - np.pi * (np.arange(height) + 0.5) / height
  lon = 2 * np.pi * (np.arange(width) + 0.5) / width - np.pi
  lat, lon = np.meshgrid(lat, lon, indexing="ij")
  rays = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
  return lat.astype(np.float32), lon.astype(np.float32), rays.astype(np.float32)


# The grids are constants of the (static) size, computed once in numpy: inside jit they are
# embedded, rather than recomputed with XLA's (scalar, slow on CPU) sin and cos on every call.
def erp_grid(height: int, width: int) -> tuple[jax.Array, jax.Array]:
  """(lat, lon) of every pixel centre, each [H, W]."""
  lat, lon, _ = erp_grid_np(int(height), int(width))
  return jnp.asarray(lat), jnp.asarray(lon)


def erp_rays(height: int, width: int) -> jax.Array:
  """Unit rays of every pixel centre, [H, W, 3]."""
  return jnp.asarray(erp_grid_np(int(height), int(width))[2])


def depth_to_points(depth: ArrayLike) -> jax.Array:
  """Depth map [H, W] (metres) -> camera-frame points [H, W, 3]; invalid depth 0 -> origin."""
  validate.check_depth(depth)
  h, w = depth.shape
  return erp_rays(h, w) * depth[..., None]


def points_to_pixel(points: ArrayLike, height: int, width: int) -> tuple[jax.Array, jax.Array]:
  """Points [..., 3] -> (i, j, radius), continuous pixel coordinates in an ERP of that size."""
  lat, lon = rays_to_angles(points)
  i, j = angles_to_pixel(lat, lon, height, width)
  return i, j, jnp.sqrt(jnp.sum(points * points, axis=-1))
