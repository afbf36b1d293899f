"""Rotating a panorama, for the tests' invariance checks: a composition of the product's
geometry (rays, angles, pixels) and bilinear sampling, so that a yaw that is a whole number of
columns must give a horizontal roll."""

import jax.numpy as jnp

from panojax import geometry, sampling, validate


def yaw_matrix(angle):
  """Rotation about +y that maps longitude lon to lon + angle. [3, 3]."""
  c, s = jnp.cos(angle), jnp.sin(angle)
  z, o = jnp.zeros_like(c), jnp.ones_like(c)
  return jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])


def rotate_panorama(image, rotation, *, interpolation="bilinear"):
  """Resamples a panorama as seen by a rotated camera.

  A point p in the old camera frame is at `rotation @ p` in the new one, so output pixel with
  ray r shows what the old image showed along `rotation.T @ r`.

  Args:
    image: [H, W, C] float.
    rotation: [3, 3] rotation matrix.
    interpolation: "bilinear" (colours) or "nearest" (depth, labels: no mixing of values).
  Returns:
    [H, W, C].
  """
  validate.check_image(image)
  if rotation.shape != (3, 3):
    raise ValueError(f"rotation: expected [3, 3], got {tuple(rotation.shape)}")
  h, w = image.shape[:2]
  src = geometry.erp_rays(h, w) @ jnp.asarray(rotation, jnp.float32)  # row-vector form of R^T r
  i, j = geometry.angles_to_pixel(*geometry.rays_to_angles(src), h, w)
  if interpolation == "nearest":
    i = jnp.clip(jnp.round(i), 0, h - 1).astype(jnp.int32)
    j = jnp.round(j).astype(jnp.int32) % w
    return image[i, j]
  if interpolation != "bilinear":
    raise ValueError(f"interpolation: expected 'bilinear' or 'nearest', got {interpolation!r}")
  return sampling.sample_bilinear(image, i, j)
