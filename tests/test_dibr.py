import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from panojax import dibr
from tests.conftest import depth_edges


@functools.partial(jax.jit, static_argnames=("tau",))
def render(image, depth, t, tau=0.1):
  return dibr.render_view(image, depth, t, tau=tau)


@pytest.mark.parametrize("key", ["up24", "down24", "up40", "right24", "oblique"])
def test_render_view_reproduces_the_moved_camera(stereo_scene, key):
  t = stereo_scene["translations"][key]
  target_rgb, target_depth = stereo_scene["views"][key]
  out, mask = map(np.asarray, render(stereo_scene["rgb"], stereo_scene["depth"], t))
  ok = (mask > 0) & ~depth_edges(target_depth, grow=3)
  ok[:4] = ok[-4:] = False
  assert ok.mean() > 0.6
  err = np.abs(out - target_rgb).mean(-1)[ok]
  unwarped = np.abs(stereo_scene["rgb"] - target_rgb).mean(-1)[ok]
  # Splatting is a resampling of the texture: the median pixel is within 1% of full scale and
  # the mean is a small fraction of the error of not moving the camera at all.
  assert np.median(err) < 0.01, np.median(err)
  assert err.mean() < 0.2 * unwarped.mean(), (err.mean(), unwarped.mean())


def test_holes_are_disocclusions(stereo_scene):
  t = stereo_scene["translations"]["up40"]
  _, mask = render(stereo_scene["rgb"], stereo_scene["depth"], t)
  mask = np.asarray(mask)
  assert 0.0 < 1 - mask.mean() < 0.1
  # A hole pixel sees a surface the reference camera could not: it is next to a depth edge in
  # the target view (or at the poles, where splats thin out).
  target_depth = stereo_scene["views"]["up40"][1]
  holes = mask == 0
  holes[:3] = holes[-3:] = False
  near_edge = depth_edges(target_depth, grow=4)
  assert near_edge[holes].mean() > 0.9


def test_zero_translation_is_identity_and_invalid_depth_splats_nothing():
  rng = np.random.default_rng(0)
  image = rng.uniform(size=(16, 32, 3)).astype(np.float32)
  depth = rng.uniform(1.0, 1.01, (16, 32)).astype(np.float32)
  out, mask = render(image, depth, np.zeros(3, np.float32))
  np.testing.assert_allclose(out, image, atol=2e-3)
  assert np.all(mask == 1)
  nothing, mask0 = render(image, np.zeros_like(depth), np.float32([0, 0.2, 0]))
  assert np.all(np.asarray(mask0) == 0) and np.all(np.asarray(nothing) == 0)
  # One valid pixel lands on exactly its own pixel: nothing else receives weight.
  single = np.zeros_like(depth)
  single[8, 5] = 2.0
  out1, mask1 = render(image, single, np.zeros(3, np.float32))
  assert np.argwhere(np.asarray(mask1)).tolist() == [[8, 5]]
  np.testing.assert_allclose(out1[8, 5], image[8, 5], atol=1e-5)


def test_seam_wrap_around():
  image = np.zeros((16, 32, 1), np.float32)
  depth = np.zeros((16, 32), np.float32)
  image[8, 31], depth[8, 31] = 1.0, 2.0
  # Move the camera so that the point (last column, lon = pi - pi/32) appears one column further
  # right, across the seam, at lon = pi + pi/32: column 0.
  lon_p, lon_t = np.pi - np.pi / 32, np.pi + np.pi / 32
  lat = np.pi / 2 - np.pi * 8.5 / 16
  ray = lambda lon: np.array([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)])
  out, mask = render(image, depth, np.float32(2.0 * (ray(lon_p) - ray(lon_t))))
  assert np.asarray(mask)[8, 0] == 1 and np.asarray(out)[8, 0, 0] > 0.99


def test_soft_z_buffer_prefers_the_nearer_surface():
  h, w = 16, 32
  image = np.zeros((h, w, 1), np.float32)
  depth = np.full((h, w), 3.0, np.float32)
  image[:, 16] = 1.0
  depth[:, 16] = 1.0  # a near column in front of a far wall
  t = np.float32([-1.0 * np.sin(2 * np.pi / w), 0, 0])  # the near column moves ~1 pixel right
  out, _ = render(image, depth, t, tau=0.05)
  out = np.asarray(out)[4:-4, :, 0]
  assert out[:, 17].mean() > 0.9, out[:, 17]


def test_small_tau_does_not_underflow():
  rng = np.random.default_rng(1)
  image = rng.uniform(size=(16, 32, 3)).astype(np.float32)
  depth = rng.uniform(6.0, 8.0, (16, 32)).astype(np.float32)
  out, mask = render(image, depth, np.float32([0, 0.1, 0]), tau=0.001)
  assert np.all(np.isfinite(np.asarray(out))) and np.asarray(mask).mean() > 0.8


def test_render_views_is_vmapped_render_view():
  rng = np.random.default_rng(2)
  image = rng.uniform(size=(16, 32, 3)).astype(np.float32)
  lon = np.linspace(-np.pi, np.pi, 32, endpoint=False)
  depth = np.broadcast_to(2.0 + 0.5 * np.sin(lon), (16, 32)).astype(np.float32)
  ts = dibr.vertical_translations([-0.24, 0.24, 0.4])
  views, masks = jax.jit(dibr.render_views)(image, depth, ts)
  assert views.shape == (3, 16, 32, 3) and masks.shape == (3, 16, 32)
  for m in range(3):
    v, k = render(image, depth, ts[m])
    np.testing.assert_allclose(views[m], v, atol=1e-4)
    np.testing.assert_allclose(masks[m], k)


def test_gradients_reach_colour_and_depth():
  rng = np.random.default_rng(3)
  image = rng.uniform(size=(8, 16, 2))
  depth = rng.uniform(1.5, 2.5, (8, 16))
  t = np.array([0.0, 0.05, 0.02])
  with jax.enable_x64(True):
    f = lambda im, d: dibr.render_view(im, d, t, tau=0.5)[0]
    check_grads(f, (image, depth), order=1, modes=["rev"], eps=1e-6, atol=1e-3, rtol=1e-3)
  g = jax.grad(
    lambda d: jnp.sum(dibr.render_view(image.astype(np.float32), d, t.astype(np.float32))[0] ** 2)
  )(depth.astype(np.float32))
  assert np.all(np.isfinite(g)) and np.abs(g).sum() > 0


def test_bad_input():
  image = np.zeros((8, 16, 3), np.float32)
  with pytest.raises(ValueError, match="translation"):
    dibr.render_view(image, np.ones((8, 16), np.float32), np.zeros(2))
  with pytest.raises(ValueError, match="image and depth"):
    dibr.render_view(image, np.ones((4, 8), np.float32), np.zeros(3))
  with pytest.raises(ValueError, match="image.*W == 2H"):
    dibr.render_view(np.zeros((8, 8, 3)), np.ones((8, 8), np.float32), np.zeros(3))
  with pytest.raises(ValueError, match="translations"):
    dibr.render_views(image, np.ones((8, 16), np.float32), np.zeros(3))
  # tau = 0 divided 0 by 0 (a NaN image with a full mask); min_weight = 0 made holes valid.
  for kw in ({"tau": 0.0}, {"tau": -0.1}, {"min_weight": 0.0}):
    with pytest.raises(ValueError, match=f"{next(iter(kw))}: need > 0"):
      dibr.render_view(image, np.ones((8, 16), np.float32), np.zeros(3), **kw)


def test_yaw_roll_equivariance_on_smooth_depth():
  rng = np.random.default_rng(4)
  image = rng.uniform(size=(32, 64, 3)).astype(np.float32)
  lat = np.linspace(1.5, -1.5, 32)[:, None]
  lon = np.linspace(-np.pi, np.pi, 64, endpoint=False)[None]
  depth = (2.0 + 0.5 * np.sin(2 * lon) * np.cos(lat) + 0 * lat).astype(np.float32)
  t = np.float32([0.0, 0.24, 0.0])
  a, ma = render(image, depth, t)
  b, mb = render(np.roll(image, 16, 1), np.roll(depth, 16, 1), t)
  np.testing.assert_allclose(np.roll(a, 16, 1), b, atol=1e-4)
  np.testing.assert_allclose(np.roll(ma, 16, 1), mb)
