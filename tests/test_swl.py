import functools

import hypothesis
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from panojax import ops, swl
from tests import reference as ref
from tests.conftest import depth_edges

H, W, C = 16, 32, 4
SOURCE = np.random.default_rng(0).uniform(size=(H, W, C)).astype(np.float32)
RNG = np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _fresh_rng():
  """Each test draws from a generator of its own: the same numbers whatever ran before it."""
  global RNG
  RNG = np.random.default_rng(0)


@functools.partial(jax.jit, static_argnames=("mode",))
def warp(source, depth, baseline, mode):
  return swl.spherical_warp(source, depth, baseline, mode=mode)


# --- planes -------------------------------------------------------------------------------------


@hypothesis.given(d_min=st.floats(0.1, 1.0), ratio=st.floats(1.5, 100.0), num=st.integers(2, 96))
def test_inverse_planes_are_eq1(d_min, ratio, num):
  d_max = d_min * ratio
  planes = np.asarray(swl.hypothesis_planes(d_min, d_max, num), np.float64)
  j = np.arange(num)
  expect = 1 / (1 / d_max + (1 / d_min - 1 / d_max) * j / (num - 1))
  np.testing.assert_allclose(planes, expect, rtol=1e-5)
  inv = 1 / planes
  assert np.all(np.diff(inv) > 0), "strictly increasing inverse depth (far to near)"
  np.testing.assert_allclose(np.diff(inv), np.diff(inv).mean(), rtol=1e-3)


def test_planes_give_distinct_disparities():
  # The public code floor-divided the planes, so most had zero disparity: every plane here
  # must move the warp by a distinct, non-zero amount.
  planes = np.asarray(swl.hypothesis_planes(0.2, 8.0, 48))
  shift = 0.24 / planes * 64 / np.pi
  assert np.all(shift > 0) and np.all(np.diff(shift) > 1e-3)


def test_uniform_and_random_planes():
  uni = np.asarray(swl.hypothesis_planes(0.5, 8.0, 16, "uniform"))
  np.testing.assert_allclose(np.diff(uni), np.diff(uni).mean(), rtol=1e-4)
  assert uni[0] == pytest.approx(8.0) and uni[-1] == pytest.approx(0.5)
  for seed in range(20):
    rnd = np.asarray(swl.hypothesis_planes(0.5, 8.0, 16, "random", key=jax.random.key(seed)))
    assert np.all(np.diff(1 / rnd) > 0)
    assert rnd[0] == pytest.approx(8.0) and rnd[-1] == pytest.approx(0.5)
  a = swl.hypothesis_planes(0.5, 8.0, 16, "random", key=jax.random.key(0))
  b = swl.hypothesis_planes(0.5, 8.0, 16, "random", key=jax.random.key(1))
  assert not np.allclose(a, b)
  with pytest.raises(ValueError, match="key"):
    swl.hypothesis_planes(0.5, 8.0, 16, "random")
  with pytest.raises(ValueError, match="d_min"):
    swl.hypothesis_planes(8.0, 0.5, 16)
  with pytest.raises(ValueError, match="num"):
    swl.hypothesis_planes(0.5, 8.0, 1)


@hypothesis.given(seed=st.integers(0, 1000))
def test_cascade_windows_contain_narrow_and_stay_in_range(seed):
  rng = np.random.default_rng(seed)
  d_min, d_max, num = 0.2, 8.0, 24
  prev = rng.uniform(0.1, 10.0, (4, 8)).astype(np.float32)  # also outside [d_min, d_max]
  interval = (1 / d_min - 1 / d_max) / 47 / 2
  planes = np.asarray(swl.cascade_planes(prev, num, interval, d_min, d_max), np.float64)
  assert planes.shape == (num, 4, 8)
  inv = 1 / planes
  assert np.all(np.diff(inv, axis=0) > 0)
  assert inv.min() >= 1 / d_max * (1 - 1e-5) and inv.max() <= 1 / d_min * (1 + 1e-5)
  centre = 1 / np.clip(prev, d_min, d_max)
  assert np.all(inv[0] <= centre * (1 + 1e-5)) and np.all(inv[-1] >= centre * (1 - 1e-5))
  width = inv[-1] - inv[0]
  assert np.all(width <= num * interval * (1 + 1e-4))
  assert np.all(width < 0.3 * (1 / d_min - 1 / d_max))
  # Away from the clamps, the window is centred on the previous prediction.
  inside = (centre - num * interval / 2 > 1 / d_max) & (centre + num * interval / 2 < 1 / d_min)
  np.testing.assert_allclose(((inv[0] + inv[-1]) / 2)[inside], centre[inside], rtol=1e-4)


# --- warps against the reference ----------------------------------------------------------------


@pytest.mark.parametrize("b", [0.24, -0.3])
def test_linear_warp_matches_reference(b):
  depth = RNG.uniform(0.5, 6, (3, H, W)).astype(np.float32)
  rows = ref.warp_rows_linear(H, W, depth, b)
  cols = np.broadcast_to(np.arange(W), rows.shape)
  np.testing.assert_allclose(
    warp(SOURCE, depth, b, "linear"), ref.bilinear(SOURCE, rows, cols), atol=1e-4
  )
  shift = b / depth * H / np.pi
  np.testing.assert_allclose(
    warp(SOURCE, depth, b, "disparity"),
    ref.bilinear(SOURCE, np.arange(H)[:, None] + shift, cols),
    atol=1e-4,
  )


@pytest.mark.parametrize(
  "t", [(0.0, 0.4, 0.0), (0.0, -0.24, 0.0), (0.3, 0.0, 0.0), (0.1, 0.2, -0.25)]
)
def test_exact_warp_matches_reference(t):
  depth = RNG.uniform(0.6, 6, (2, H, W)).astype(np.float32)
  rows, cols = ref.warp_exact(H, W, depth, t)
  expect = ref.bilinear(SOURCE, rows, cols)
  out = warp(SOURCE, depth, np.float32(t), "exact")
  np.testing.assert_allclose(out, expect, atol=2e-4)
  if t[0] == 0 and t[2] == 0:  # the scalar (vertical) form is the same warp
    np.testing.assert_allclose(warp(SOURCE, depth, np.float32(t[1]), "exact"), expect, atol=2e-4)


def test_zero_depth_means_no_shift():
  depth = np.zeros((H, W), np.float32)
  for mode in swl.WARP_MODES:
    np.testing.assert_allclose(warp(SOURCE, depth, 0.3, mode), SOURCE, atol=1e-6)
  np.testing.assert_allclose(
    warp(SOURCE, depth, np.float32([0.2, 0.1, 0]), "exact"), SOURCE, atol=1e-6
  )


def test_variance_cost_volume_matches_reference():
  refv = RNG.uniform(size=(H, W, C)).astype(np.float32)
  sources = RNG.uniform(size=(3, H, W, C)).astype(np.float32)
  baselines = np.float32([-0.24, 0.24, 0.4])
  planes = swl.hypothesis_planes(0.5, 8.0, 6)
  vol = jax.jit(swl.variance_cost_volume)(refv, sources, baselines, planes)
  assert vol.shape == (6, H, W, C)
  stack = [np.broadcast_to(refv, (6, H, W, C))]
  depth = np.broadcast_to(np.asarray(planes)[:, None, None], (6, H, W))
  for s, b in zip(sources, baselines, strict=True):
    rows = ref.warp_rows_linear(H, W, depth, b)
    stack.append(ref.bilinear(s, rows, np.broadcast_to(np.arange(W), rows.shape)))
  np.testing.assert_allclose(vol, np.var(np.stack(stack), axis=0), atol=1e-5)


@pytest.mark.parametrize("num", [5, 8, 12])
def test_regress_depth_matches_reference(num):
  # D = 5, 8 and 12 take the plane reductions' three paths (no halving, all halving, both).
  logits = RNG.normal(size=(num, H, W)).astype(np.float32) * 3
  planes = np.asarray(swl.hypothesis_planes(0.5, 8.0, num))
  p = np.exp(logits - logits.max(0)) / np.exp(logits - logits.max(0)).sum(0)
  expect = 1 / (p / planes[:, None, None]).sum(0)
  np.testing.assert_allclose(jax.jit(swl.regress_depth)(logits, planes), expect, rtol=1e-5)
  for kernels in ("xla", "cpu"):  # a new function each: the policy is read when traced
    with ops.use(kernels):
      got = jax.jit(lambda lg, pl: swl.regress_depth(lg, pl))(logits, planes)
    np.testing.assert_allclose(got, expect, rtol=1e-5)
  np.testing.assert_allclose(jax.jit(swl.peak_probability)(logits), p.max(0), rtol=1e-5)
  # Per-pixel planes (level 2's windows).
  pix = planes[:, None, None] * RNG.uniform(0.8, 1.2, (1, H, W)).astype(np.float32)
  np.testing.assert_allclose(
    jax.jit(swl.regress_depth)(logits, pix), 1 / (p / pix).sum(0), rtol=1e-5
  )
  # A one-hot distribution returns that plane.
  onehot = np.full((num, H, W), -1e4, np.float32)
  onehot[3] = 0
  np.testing.assert_allclose(swl.regress_depth(onehot, planes), planes[3], rtol=1e-5)
  with jax.enable_x64(True):
    check_grads(
      lambda lg: swl.regress_depth(lg, planes),
      (logits[:, :4, :6].astype(np.float64),),
      order=1,
      modes=["rev"],
      eps=1e-4,
    )


def test_bad_warp_input():
  with pytest.raises(ValueError, match="mode"):
    swl.spherical_warp(SOURCE, np.ones((H, W), np.float32), 0.2, mode="bogus")
  with pytest.raises(ValueError, match="3-vector.*exact"):
    swl.spherical_warp(SOURCE, np.ones((H, W), np.float32), np.ones(3), mode="linear")
  with pytest.raises(ValueError, match="source and depth"):
    swl.spherical_warp(SOURCE, np.ones((8, 16), np.float32), 0.2)
  with pytest.raises(ValueError, match="depth.*non-finite"):
    swl.spherical_warp(SOURCE, np.full((H, W), np.inf, np.float32), 0.2)
  with pytest.raises(ValueError, match="sources"):
    swl.variance_cost_volume(SOURCE, SOURCE, np.ones(1), np.ones(3))
  with pytest.raises(ValueError, match="planes"):
    swl.variance_cost_volume(SOURCE, SOURCE[None], np.ones(1), np.ones((3, 4, 4)))


# --- exact geometry against scenes rendered at two camera centres -------------------------------


def _visible(scene, key, mode="exact"):
  """Reference pixels whose point is visible from the moved camera, away from depth edges."""
  depth = scene["depth"]
  t = scene["translations"][key]
  h, w = depth.shape
  lat, lon = ref.grid(h, w)
  dist = np.linalg.norm(ref.rays(lat, lon) * depth[..., None] - t, axis=-1)
  view_depth = scene["views"][key][1]
  rows, cols = ref.warp_exact(h, w, depth, t)
  seen = ref.bilinear(view_depth[..., None], rows, cols)[..., 0]
  ok = np.abs(seen - dist) < 0.02 * dist
  ok &= ~depth_edges(depth) & ~depth_edges(view_depth)
  ok[:4] = ok[-4:] = False
  return ok


def _warp_error(scene, key, mode):
  t = scene["translations"][key]
  baseline = np.float32(t[1]) if t[0] == 0 and t[2] == 0 else np.float32(t)
  out = np.asarray(warp(scene["views"][key][0], scene["depth"], baseline, mode))
  return np.abs(out - scene["rgb"]).mean(-1)


@pytest.mark.parametrize("key", ["up24", "down24", "up40", "right24", "oblique"])
def test_exact_warp_of_moved_view_reproduces_reference(stereo_scene, key):
  ok = _visible(stereo_scene, key)
  assert ok.mean() > 0.5
  err = _warp_error(stereo_scene, key, "exact")[ok]
  unwarped = np.abs(stereo_scene["views"][key][0] - stereo_scene["rgb"]).mean(-1)[ok]
  # Residual = bilinear resampling of a textured render (no exact geometry error remains):
  # the median pixel is within 1% of full scale and the mean error is a small fraction of the
  # error of not warping at all.
  assert np.median(err) < 0.01, np.median(err)
  assert err.mean() < 0.12 * unwarped.mean(), (err.mean(), unwarped.mean())


@pytest.mark.parametrize("key", ["up24", "down24", "up40"])
def test_linear_warp_is_close_and_exact_is_closer_near(stereo_scene, key):
  ok = _visible(stereo_scene, key)
  lin = _warp_error(stereo_scene, key, "linear")
  exact = _warp_error(stereo_scene, key, "exact")
  unwarped = np.abs(stereo_scene["views"][key][0] - stereo_scene["rgb"]).mean(-1)
  assert lin[ok].mean() < 0.5 * unwarped[ok].mean()
  near = ok & (stereo_scene["depth"] < 1.6)
  assert near.sum() > 100
  assert exact[near].mean() < lin[near].mean(), (exact[near].mean(), lin[near].mean())


def _sweep_hits(scene, key, mode, sign=1.0, num=48):
  """Fraction of textured visible pixels whose photometric-cost minimum is at the true depth."""
  depth = scene["depth"]
  baseline = np.float32(sign * scene["translations"][key][1])
  planes = np.asarray(swl.hypothesis_planes(0.4, 9.0, num))
  stack = jnp.broadcast_to(jnp.asarray(planes)[:, None, None], (num,) + depth.shape)
  warped = warp(scene["views"][key][0], stack, baseline, mode)
  cost = jnp.abs(warped - scene["rgb"]).mean(-1)
  # 5x5 box aggregation, wrapping in longitude.
  cost = jnp.pad(cost, ((0, 0), (2, 2), (0, 0)), mode="edge")
  cost = jnp.concatenate([cost[..., -2:], cost, cost[..., :2]], axis=-1)
  cost = jax.lax.reduce_window(cost, 0.0, jax.lax.add, (1, 5, 5), (1, 1, 1), "VALID")
  best = np.asarray(jnp.argmin(cost, axis=0))
  true_plane = np.abs(1 / planes[:, None, None] - 1 / depth).argmin(0)
  rgb = scene["rgb"].mean(-1)
  grad = np.abs(np.diff(rgb, axis=0, append=rgb[-1:])) + np.abs(np.roll(rgb, -1, 1) - rgb)
  ok = _visible(scene, key) & (grad > 0.01)
  return (np.abs(best - true_plane) <= 1)[ok].mean()


@pytest.mark.parametrize("mode", ["linear", "exact"])
@pytest.mark.parametrize("key", ["up24", "down24"])
def test_plane_sweep_minimum_is_at_true_depth(stereo_scene, mode, key):
  hits = _sweep_hits(stereo_scene, key, mode)
  # Seen here: exact 0.997, linear 0.80-0.82 (the linearisation is off by a plane up close).
  assert hits > (0.9 if mode == "exact" else 0.6), hits
  # The same sweep with the baseline's sign flipped (the mirrored warp of the public code)
  # must fail: this is what makes the test able to catch a sign error.
  mirrored = _sweep_hits(stereo_scene, key, mode, sign=-1.0)
  assert mirrored < 0.5 * hits, (hits, mirrored)
