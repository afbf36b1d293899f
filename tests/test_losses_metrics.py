import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panojax import losses, metrics

RNG = np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _fresh_rng():
  """Each test draws from a generator of its own: the same numbers whatever ran before it."""
  global RNG
  RNG = np.random.default_rng(0)


def berhu_ref(pred, gt, valid):
  e = np.abs(pred - gt)[valid]
  c = max(0.2 * e.max(), 1e-6)
  return np.where(e <= c, e, (e**2 + c**2) / (2 * c)).mean()


def test_berhu_matches_reference_and_stops_gradient_through_c():
  pred = RNG.uniform(0.5, 8, (2, 8, 16))
  gt = RNG.uniform(0.5, 8, (2, 8, 16))
  valid = RNG.uniform(size=gt.shape) > 0.3
  np.testing.assert_allclose(
    losses.berhu(jnp.float32(pred), jnp.float32(gt), valid), berhu_ref(pred, gt, valid), rtol=1e-5
  )
  # Gradient: sign(e) inside the L1 zone, e / c outside, per valid pixel / count; c constant.
  g = jax.grad(lambda p: losses.berhu(p, jnp.float32(gt), valid))(jnp.float32(pred))
  e = pred - gt
  c = 0.2 * np.abs(e[valid]).max()
  expect = np.where(np.abs(e) <= c, np.sign(e), e / c) * valid / valid.sum()
  np.testing.assert_allclose(g, expect, rtol=1e-4, atol=1e-7)
  assert float(losses.berhu(jnp.ones((4, 8)), jnp.ones((4, 8)), np.zeros((4, 8), bool))) == 0


@pytest.mark.parametrize("bad", [np.nan, np.inf, 0.0])
def test_non_finite_depth_outside_the_valid_pixels_changes_nothing(bad):
  # A NaN there made the loss NaN (times the zero mask) unless XLA happened to turn the product
  # into a select, as the jitted step did: eager and jitted alike now.
  pred = jnp.float32(RNG.uniform(0.5, 8, (2, 8, 16)))
  gt = RNG.uniform(0.5, 8, (2, 8, 16)).astype(np.float32)
  gt[:, :2] = np.nan
  valid = metrics.valid_depth(gt, 0.1, 10.0)
  clean = np.where(np.isfinite(gt), gt, 0.0).astype(np.float32)
  poisoned = np.where(np.isfinite(gt), gt, bad).astype(np.float32)
  for f in (jax.value_and_grad(losses.berhu), jax.jit(jax.value_and_grad(losses.berhu))):
    (la, ga), (lb, gb) = f(pred, jnp.asarray(clean), valid), f(pred, jnp.asarray(poisoned), valid)
    assert np.isfinite(float(lb)) and float(la) == float(lb)
    np.testing.assert_array_equal(ga, gb)


def test_total_loss_weights():
  gt = jnp.float32(RNG.uniform(1, 4, (1, 8, 16)))
  valid = gt > 0
  d1, d2, d3 = (gt + k for k in (0.1, 0.2, 0.3))
  out = {"coarse": d1, "depth": d3, "levels": [d2, d3], "intermediates": [[d1, d2], [d3]]}
  loss, terms = losses.total_loss(
    out,
    gt,
    valid,
    coarse_weight=1.0,
    stereo_weight=0.02,
    level_weights=(1.0, 2.0),
    intermediate_weights=(0.7, 1.0),
  )
  b = lambda d: berhu_ref(np.asarray(d), np.asarray(gt), np.asarray(valid))
  expect = b(d1) + 0.02 * ((0.7 * b(d1) + b(d2)) + 2.0 * b(d3))
  np.testing.assert_allclose(loss, expect, rtol=1e-5)
  assert set(terms) == {"coarse", "level1", "level2", "stereo"}


def metrics_ref(pred, gt, d_min, d_max, protocol, weights=None):
  valid = (gt > d_min) & (gt <= d_max)
  p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
  w = np.ones_like(g) if weights is None else weights[valid]
  if protocol == "median":
    p = p * np.median(g) / np.median(p)
  avg = lambda v: np.sum(v * w) / np.sum(w)
  ratio = np.maximum(p / g, g / p)
  return {
    "abs_rel": avg(np.abs(p - g) / g),
    "sq_rel": avg((p - g) ** 2 / g),
    "rmse": np.sqrt(avg((p - g) ** 2)),
    "rmse_log": np.sqrt(avg((np.log(p) - np.log(g)) ** 2)),
    "delta1": avg(ratio < 1.25),
    "delta2": avg(ratio < 1.25**2),
    "delta3": avg(ratio < 1.25**3),
  }


@pytest.mark.parametrize("protocol", metrics.PROTOCOLS)
@pytest.mark.parametrize("lat_weighted", [False, True])
def test_metrics_match_reference(protocol, lat_weighted):
  gt = RNG.uniform(0.05, 12, (16, 32)).astype(np.float32)
  pred = (gt * RNG.uniform(0.6, 1.5, gt.shape)).astype(np.float32)
  lat = np.pi / 2 - np.pi * (np.arange(16) + 0.5) / 16
  weights = np.broadcast_to(np.cos(lat)[:, None], gt.shape) if lat_weighted else None
  got = jax.jit(
    lambda p, g: metrics.image_metrics(
      p, g, d_min=0.1, d_max=10.0, protocol=protocol, lat_weighted=lat_weighted
    )
  )(pred, gt)
  ref = metrics_ref(pred, gt, 0.1, 10.0, protocol, weights)
  for k in metrics.NAMES:
    # The median of an even count: numpy averages the two middle values, we take the lower.
    tol = 2e-2 if protocol == "median" else 1e-5
    np.testing.assert_allclose(got[k], ref[k], rtol=tol, err_msg=k)


def test_median_scaling_removes_a_global_scale_and_perfect_is_perfect():
  gt = RNG.uniform(0.5, 8, (16, 32)).astype(np.float32)
  m = metrics.image_metrics(gt * 1.7, gt, protocol="median")
  assert float(m["abs_rel"]) < 1e-6 and float(m["delta1"]) == 1.0
  m = metrics.image_metrics(gt * 1.7, gt, protocol="metric")
  np.testing.assert_allclose(m["abs_rel"], 0.7, rtol=1e-5)


def test_accumulator_averages_per_image_and_skips_empty():
  acc = metrics.Accumulator()
  gt = np.zeros((3, 4, 8), np.float32)
  gt[0], gt[1] = 2.0, 4.0
  pred = gt * 1.1
  acc.add(metrics.batch_metrics(jnp.asarray(pred), jnp.asarray(gt)), prefix="metric/")
  r = acc.result()
  np.testing.assert_allclose(r["metric/abs_rel"], 0.1, rtol=1e-5)
  assert r["num_images"] == 3 and r["num_skipped"] == 1
  assert "| metric |" in metrics.table(r, protocols=("metric",))


@pytest.mark.parametrize("protocol", metrics.PROTOCOLS)
def test_a_non_finite_prediction_is_not_skipped(protocol):
  # Before, a NaN prediction gave a NaN image that the average skipped like an empty one: a
  # model that diverged on some images looked as good as on the others.
  gt = np.full((3, 4, 8), 2.0, np.float32)
  pred = gt * 1.1
  pred[1, 0, 0] = np.nan
  pred[2, 1, 1] = -np.inf
  m = jax.jit(lambda p, g: metrics.batch_metrics(p, g, protocol=protocol))(pred, gt)
  for k in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
    assert np.isfinite(m[k][0]) and np.all(np.isposinf(m[k][1:])), (k, m[k])
  np.testing.assert_allclose(m["delta1"], [1.0, 31 / 32, 31 / 32])  # the bad pixel misses
  acc = metrics.Accumulator()
  acc.add(m, prefix=f"{protocol}/")
  r = acc.result()
  assert r[f"{protocol}/abs_rel"] == np.inf and r["num_skipped"] == 0 and r["num_images"] == 3
