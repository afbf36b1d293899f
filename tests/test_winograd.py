import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from panojax import ops
from panojax.ops import winograd

RNG = np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _fresh_rng():
  """Each test draws from a generator of its own: the same numbers whatever ran before it."""
  global RNG
  RNG = np.random.default_rng(0)


DN = ("NHWC", "HWIO", "NHWC")


def _conv_ref(x, k, dilation=1):
  """float64 numpy VALID correlation of [B, H, W, C] with [3, 3, C, O]."""
  x, k = np.asarray(x, np.float64), np.asarray(k, np.float64)
  oh, ow = x.shape[1] - 2 * dilation, x.shape[2] - 2 * dilation
  out = np.zeros(x.shape[:1] + (oh, ow, k.shape[-1]))
  for i in range(3):
    for j in range(3):
      patch = x[:, i * dilation : i * dilation + oh, j * dilation : j * dilation + ow]
      out += patch @ k[i, j]
  return out


@pytest.mark.parametrize("points", [winograd.POINTS, (0.0, 1.0, -1.0, 2.0, -2.0)])
def test_transforms_compute_the_correlation_exactly_in_float64(points):
  bt, g, at = winograd.transforms(points)
  d, f = RNG.normal(size=(100, 6)), RNG.normal(size=(100, 3))
  ref = np.stack([(d[:, p : p + 3] * f).sum(1) for p in range(4)], 1)
  got = np.einsum("pi,ni->np", at, (f @ g.T) * (d @ bt.T))
  np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_transforms_reject_repeated_points():
  with pytest.raises(ValueError, match="distinct"):
    winograd.transforms((0.0, 1.0, 1.0, 2.0, -2.0))


@settings(deadline=None, max_examples=8)
@given(h=st.integers(3, 13), w=st.integers(3, 13), dilation=st.sampled_from([1, 2]))
def test_winograd_conv_equals_the_float64_correlation_for_any_size(h, w, dilation):
  # Sizes that are no multiple of the 4x4 output tiles, odd ones for the dilation-2 phases.
  h, w = h + 2 * dilation, w + 2 * dilation
  x = RNG.normal(size=(2, h, w, 6)).astype(np.float32)
  k = RNG.normal(size=(3, 3, 6, 5)).astype(np.float32)
  f = winograd.conv2d if dilation == 1 else winograd.conv2d_dilated2
  ref = _conv_ref(x, k, dilation)
  got = jax.jit(f)(x, k)
  assert got.shape == ref.shape
  np.testing.assert_allclose(got, ref, rtol=0, atol=2e-5 * np.abs(ref).max())


def test_winograd_rounding_error_stays_near_the_direct_convolution():
  # 128 -> 128 channels, where ops.conv2d uses it: error relative to the largest output.
  x = RNG.normal(size=(1, 18, 34, 128)).astype(np.float32)
  k = (RNG.normal(size=(3, 3, 128, 128)) / np.sqrt(9 * 128)).astype(np.float32)
  ref = _conv_ref(x, k)
  scale = np.abs(ref).max()
  err_winograd = np.abs(jax.jit(winograd.conv2d)(x, k) - ref).max() / scale
  err_direct = (
    np.abs(jax.lax.conv_general_dilated(x, k, (1, 1), "VALID", dimension_numbers=DN) - ref).max()
    / scale
  )
  print(f"float32 error / max |y|: Winograd {err_winograd:.1e}, direct {err_direct:.1e}")
  assert err_winograd < 5e-6
  assert err_winograd < 25 * max(err_direct, 1e-7)


@pytest.mark.parametrize("dilation", [1, 2])
def test_winograd_gradients_equal_the_plain_convolution(dilation):
  x = jnp.asarray(RNG.normal(size=(2, 15, 22, 8)), jnp.float32)
  k = jnp.asarray(RNG.normal(size=(3, 3, 8, 4)), jnp.float32)
  f = winograd.conv2d if dilation == 1 else winograd.conv2d_dilated2
  plain = lambda a, b: jax.lax.conv_general_dilated(
    a, b, (1, 1), "VALID", rhs_dilation=(dilation, dilation), dimension_numbers=DN
  )
  loss = lambda conv: lambda a, b: jnp.sum(jnp.sin(conv(a, b)))
  for u, v in zip(
    jax.jit(jax.grad(loss(f), argnums=(0, 1)))(x, k),
    jax.grad(loss(plain), argnums=(0, 1))(x, k),
    strict=True,
  ):
    np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-4 * np.abs(v).max())


def test_winograd_rejects_other_kernels_and_small_images():
  with pytest.raises(ValueError, match="kernel"):
    winograd.conv2d(jnp.zeros((1, 8, 8, 4)), jnp.zeros((5, 5, 4, 2)))
  with pytest.raises(ValueError, match="H >= 3"):
    winograd.conv2d(jnp.zeros((1, 2, 8, 4)), jnp.zeros((3, 3, 4, 2)))


def _uses_winograd(fn, *args):
  return "custom_vjp_call" in str(jax.make_jaxpr(fn)(*args))  # no other conv2d form has one


@pytest.mark.parametrize(
  "x_shape,kernel_shape,stride,dilation,expected",
  [
    ((2, 66, 130, 128), (3, 3, 128, 128), 1, 1, True),  # PSMNet's layer3 on two views
    ((2, 68, 132, 128), (3, 3, 128, 128), 1, 2, True),  # layer4
    ((2, 66, 130, 320), (3, 3, 320, 128), 1, 1, True),  # last
    ((1, 66, 130, 128), (3, 3, 128, 128), 1, 1, False),  # one image: 512 tiles
    ((2, 66, 130, 64), (3, 3, 64, 64), 1, 1, False),  # layer2: 64 x 64 channels
    ((2, 66, 130, 128), (3, 3, 128, 128), 2, 1, False),
    ((2, 70, 134, 128), (3, 3, 128, 128), 1, 3, False),
    ((2, 66, 130, 128), (5, 5, 128, 128), 1, 1, False),
  ],
)
def test_winograd_applies_to_wide_3x3_convolutions_of_enough_tiles(
  monkeypatch, x_shape, kernel_shape, stride, dilation, expected
):
  assert winograd.applies(x_shape, kernel_shape, stride, dilation) == expected


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU dispatch")
@pytest.mark.parametrize("dilation", [1, 2])
def test_conv2d_dispatches_to_winograd_and_equals_the_reference(monkeypatch, dilation):
  monkeypatch.setattr(winograd, "MIN_TILES", 1)  # a small image
  x = jnp.asarray(RNG.normal(size=(1, 20, 24, 128)), jnp.float32)
  k = jnp.asarray(RNG.normal(size=(3, 3, 128, 128)) / np.sqrt(9 * 128), jnp.float32)
  conv = lambda a, b: ops.conv2d(a, b, dilation=dilation, kernels="cpu")
  assert _uses_winograd(conv, x, k)
  ref = _conv_ref(x, k, dilation)
  np.testing.assert_allclose(jax.jit(conv)(x, k), ref, rtol=0, atol=1e-5 * np.abs(ref).max())
  for kernels in ("xla", "auto"):  # off the CPU policy: the direct form
    with ops.use(kernels):
      uses = _uses_winograd(lambda a, b: ops.conv2d(a, b, dilation=dilation), x, k)
    assert uses == (kernels == "auto" and jax.default_backend() == "cpu")
