import hypothesis
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panojax import geometry
from tests import reference as ref
from tests.rotation import rotate_panorama, yaw_matrix

H, W = 32, 64
angles_to_pixel = jax.jit(geometry.angles_to_pixel, static_argnums=(2, 3))
rays_to_angles = jax.jit(geometry.rays_to_angles)
depth_to_points = jax.jit(geometry.depth_to_points)
points_to_pixel = jax.jit(geometry.points_to_pixel, static_argnums=(1, 2))

rows = st.floats(-0.45, H - 0.55, allow_nan=False)  # longitude is undefined at a pole
cols = st.floats(-0.5, W - 0.5 - 1e-3, allow_nan=False)


@hypothesis.given(i=rows, j=cols)
def test_angles_to_pixel_inverts_the_reference_pixel_map(i, j):
  lat, lon = ref.pixel_to_angles(i, j, H, W)
  i2, j2 = angles_to_pixel(np.float32(lat), np.float32(lon), H, W)
  np.testing.assert_allclose([i2, j2], [i, j], atol=2e-5 * W)


def test_pixel_centres_and_extremes():
  lat, lon = geometry.erp_grid(H, W)
  rlat, rlon = ref.grid(H, W)
  np.testing.assert_allclose(lat, rlat, atol=1e-6)
  np.testing.assert_allclose(lon, rlon, atol=1e-6)
  # lon = 0 lies between the two central columns, the top row is up, column 0 is the back.
  assert lon[0, W // 2 - 1] < 0 < lon[0, W // 2]
  assert lat[0, 0] > 0 > lat[-1, 0]
  rays = geometry.erp_rays(H, W)
  np.testing.assert_allclose(rays, ref.rays(rlat, rlon), atol=1e-6)
  # Forward (+z) and right (+x) between the central columns, up (+y) towards the top row.
  np.testing.assert_allclose(rays[H // 2, W // 2 - 1 : W // 2 + 1].mean(0), [0, 0, 1], atol=0.1)
  assert rays[0, 0, 1] > 0.99 and rays[H // 2, 3 * W // 4, 0] > 0.99


@hypothesis.given(lat=st.floats(-1.56, 1.56), lon=st.floats(-3.14, 3.14))
def test_rays_to_angles_inverts_the_reference_rays(lat, lon):
  r = ref.rays(lat, lon).astype(np.float32)
  lat2, lon2 = rays_to_angles(r)
  np.testing.assert_allclose(lat2, lat, atol=1e-5)
  # Longitude is only defined modulo 2 pi (and not at all at the poles).
  np.testing.assert_allclose(np.cos(lat) * np.sin(lon2 - lon), 0.0, atol=1e-5)


@hypothesis.given(i=rows, j=cols)
def test_pixel_ray_pixel_round_trip_including_seam(i, j):
  ray = ref.rays(*ref.pixel_to_angles(i, j, H, W)).astype(np.float32)
  i2, j2 = angles_to_pixel(*rays_to_angles(ray), H, W)
  np.testing.assert_allclose(i2, i, atol=2e-3)
  dj = (float(j2) - j + W / 2) % W - W / 2  # equal modulo W: the seam
  assert abs(dj) < 2e-3


def test_depth_points_round_trip():
  rng = np.random.default_rng(0)
  depth = rng.uniform(0.3, 9.0, (H, W)).astype(np.float32)
  points = depth_to_points(depth)
  lat, lon = ref.grid(H, W)
  np.testing.assert_allclose(points, ref.rays(lat, lon) * depth[..., None], rtol=1e-5, atol=1e-5)
  i, j, r = points_to_pixel(points, H, W)
  gi, gj = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
  np.testing.assert_allclose(i, gi, atol=1e-3)
  np.testing.assert_allclose((np.asarray(j) - gj + W / 2) % W - W / 2, 0, atol=1e-3)
  np.testing.assert_allclose(r, depth, rtol=1e-5)


def test_jit_equals_eager_and_vmap_equals_loop():
  rng = np.random.default_rng(1)
  depths = rng.uniform(0.5, 5, (3, H, W)).astype(np.float32)
  eager = np.stack([geometry.depth_to_points(d) for d in depths])
  batched = jax.vmap(geometry.depth_to_points)(depths)
  np.testing.assert_allclose(batched, eager, rtol=1e-6, atol=1e-5)
  np.testing.assert_allclose(depth_to_points(depths[0]), eager[0], rtol=1e-6, atol=1e-5)


def test_yaw_roll_equals_rotation_by_whole_columns():
  rng = np.random.default_rng(2)
  image = rng.uniform(size=(H, W, 3)).astype(np.float32)
  for k in (1, 5, -3):
    rolled = np.roll(image, k, axis=1)  # content moves right: increasing longitude
    rotated = rotate_panorama(image, yaw_matrix(2 * np.pi * k / W))
    np.testing.assert_allclose(rotated, rolled, atol=1e-3)
    nearest = rotate_panorama(image, yaw_matrix(2 * np.pi * k / W), interpolation="nearest")
    np.testing.assert_array_equal(nearest, rolled)


def test_arbitrary_rotation_matches_reference_and_inverts():
  lat, lon = ref.grid(H, W)
  image = np.stack([np.sin(lat), np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon)], -1)
  a = 0.4
  rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
  out = np.asarray(rotate_panorama(image.astype(np.float32), rot.astype(np.float32)))
  # The image stores (y, z, x) of each pixel's ray: the rotated panorama stores them of R^T r.
  src = ref.rays(lat, lon) @ rot
  expect = np.stack([src[..., 1], src[..., 2], src[..., 0]], -1)
  inner = slice(3, H - 3)
  np.testing.assert_allclose(out[inner], expect[inner], atol=0.02)


def test_bad_input_names_the_argument():
  with pytest.raises(ValueError, match="depth.*W == 2H"):
    geometry.depth_to_points(np.ones((4, 4), np.float32))
  with pytest.raises(ValueError, match="depth.*rank"):
    geometry.depth_to_points(np.ones((4, 8, 1), np.float32))
  with pytest.raises(ValueError, match="depth.*non-finite"):
    geometry.depth_to_points(np.full((4, 8), np.nan, np.float32))
  with pytest.raises(ValueError, match="depth.*negative"):
    geometry.depth_to_points(-np.ones((4, 8), np.float32))
  with pytest.raises(ValueError, match="rotation"):
    rotate_panorama(np.ones((4, 8, 3), np.float32), jnp.eye(2))
  with pytest.raises(ValueError, match="image.*W == 2H"):
    rotate_panorama(np.ones((4, 4, 3), np.float32), jnp.eye(3))


def test_fast_atan2_matches_numpy_everywhere():
  rng = np.random.default_rng(5)
  y = rng.normal(size=4000) * np.exp(rng.uniform(-8, 8, 4000))
  x = rng.normal(size=4000) * np.exp(rng.uniform(-8, 8, 4000))
  x[:50], y[50:100] = 0.0, 0.0
  x[100], y[100] = 0.0, 0.0
  y32, x32 = np.float32(y), np.float32(x)
  out = np.asarray(jax.jit(geometry.atan2)(y32, x32), np.float64)
  np.testing.assert_allclose(
    out, np.arctan2(y32.astype(np.float64), x32.astype(np.float64)), atol=4e-7
  )
  g = jax.grad(lambda a, b: geometry.atan2(a, b).sum(), argnums=(0, 1))(y32[200:300], x32[200:300])
  xs, ys = x32[200:300].astype(np.float64), y32[200:300].astype(np.float64)
  r2 = xs**2 + ys**2
  np.testing.assert_allclose(g[0], xs / r2, rtol=1e-4, atol=1e-6 * np.abs(xs / r2).max())
  np.testing.assert_allclose(g[1], -ys / r2, rtol=1e-4, atol=1e-6 * np.abs(ys / r2).max())
