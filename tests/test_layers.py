import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.test_util import check_grads

from panojax import ops
from panojax.models import layers
from tests.leaves import assert_leaves_close

RNG = np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _fresh_rng():
  """Each test draws from a generator of its own: the same numbers whatever ran before it."""
  global RNG
  RNG = np.random.default_rng(0)


@pytest.mark.parametrize("kernels", ["cpu"])  # each tested against "xla"
@pytest.mark.parametrize("stride", [1, 2])
def test_conv3d_fast_forms_equal_xla(stride, kernels):
  x = jnp.asarray(RNG.normal(size=(2, 8, 8, 16, 3)), jnp.float32)
  k = jnp.asarray(RNG.normal(size=(3, 3, 3, 3, 5)), jnp.float32)
  xp = ops.pad_depth(ops.pad_erp(x, 1, 1), 1, 1)
  s = (stride,) * 3
  f = lambda kernels: lambda a, b: ops.conv3d_valid(a, b, stride=s, kernels=kernels)
  np.testing.assert_allclose(f(kernels)(xp, k), f("xla")(xp, k), rtol=1e-4, atol=1e-4)
  loss = lambda kernels: lambda a, b: jnp.sum(jnp.sin(f(kernels)(a, b)))
  ga = jax.grad(loss(kernels), argnums=(0, 1))(xp, k)
  gb = jax.grad(loss("xla"), argnums=(0, 1))(xp, k)
  for a, b in zip(ga, gb, strict=True):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("kernels", ["cpu"])  # each tested against "xla"
@pytest.mark.parametrize("cout", [1, 5])
@pytest.mark.parametrize("stride,depth", [(1, 6), (2, 6), (2, 5), (2, 1)])
def test_erp_conv3d_forms_equal_xla_on_the_padded_volume(stride, depth, cout, kernels):
  # conv3d_erp's own paths (depth taps summed shifted, stride-2 parity split, one output
  # channel by tap outputs) against the plain convolution of the explicitly padded volume:
  # values and gradients.
  x = jnp.asarray(RNG.normal(size=(2, depth, 8, 16, 3)), jnp.float32)
  k = jnp.asarray(RNG.normal(size=(3, 3, 3, 3, cout)), jnp.float32)
  ref = lambda a, b: ops.conv3d_valid(
    ops.pad_depth(ops.pad_erp(a, 1, 1), 1, 1), b, stride=(stride,) * 3, kernels="xla"
  )
  fast = lambda a, b: ops.conv3d_erp(a, b, stride=stride, kernels=kernels)
  assert fast(x, k).shape == (2, -(-depth // stride), 8 // stride, 16 // stride, cout)
  np.testing.assert_allclose(jax.jit(fast)(x, k), ref(x, k), rtol=1e-4, atol=1e-4)
  loss = lambda f: lambda a, b: jnp.sum(jnp.sin(f(a, b)))
  ga = jax.jit(jax.grad(loss(fast), argnums=(0, 1)))(x, k)
  gb = jax.grad(loss(ref), argnums=(0, 1))(x, k)
  for a, b in zip(ga, gb, strict=True):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("kshape,cout", [((3, 3, 3), 1), ((3, 3, 3), 2), ((1, 7, 5), 1)])
def test_tap_outputs_equal_the_plain_convolution(kshape, cout):
  # The heads' form (one tap-major matmul, then shifted sums), non-cubic kernels included.
  x = jnp.asarray(RNG.normal(size=(2, 5, 9, 12, 4)), jnp.float32)
  k = jnp.asarray(RNG.normal(size=kshape + (4, cout)), jnp.float32)
  fast = jax.jit(ops.conv3d_tap_outputs)
  ref = lambda a, b: ops.conv3d_valid(a, b, kernels="xla")
  np.testing.assert_allclose(fast(x, k), ref(x, k), rtol=1e-4, atol=1e-4)
  loss = lambda f: lambda a, b: jnp.sum(jnp.sin(f(a, b)))
  ga = jax.jit(jax.grad(loss(fast), argnums=(0, 1)))(x, k)
  gb = jax.grad(loss(ref), argnums=(0, 1))(x, k)
  for a, b in zip(ga, gb, strict=True):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_erp_conv3d_rejects_other_kernels_and_strides():
  x = jnp.zeros((1, 4, 8, 16, 3))
  with pytest.raises(ValueError, match="kernel"):
    ops.conv3d_erp(x, jnp.zeros((5, 5, 5, 3, 4)))
  with pytest.raises(ValueError, match="Cin"):
    ops.conv3d_erp(x, jnp.zeros((3, 3, 3, 2, 4)))
  with pytest.raises(ValueError, match="stride"):
    ops.conv3d_erp(x, jnp.zeros((3, 3, 3, 3, 4)), stride=3)


@pytest.mark.parametrize("kernels", ["cpu"])  # each tested against "xla"
def test_conv_transpose_phases_equal_xla(kernels):
  x = jnp.asarray(RNG.normal(size=(2, 4, 4, 8, 3)), jnp.float32)
  k = jnp.asarray(RNG.normal(size=(3, 3, 3, 3, 5)), jnp.float32)
  a = ops.conv_transpose3d_x2(x, k, kernels=kernels)
  b = ops.conv_transpose3d_x2(x, k, kernels="xla")
  assert a.shape == (2, 8, 8, 16, 5)
  np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
  loss = lambda kernels: (
    lambda xx, kk: jnp.sum(jnp.sin(ops.conv_transpose3d_x2(xx, kk, kernels=kernels)))
  )
  ga = jax.grad(loss(kernels), argnums=(0, 1))(x, k)
  gb = jax.grad(loss("xla"), argnums=(0, 1))(x, k)
  for u, v in zip(ga, gb, strict=True):
    np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-4)


def test_conv_transpose_is_the_transpose_of_a_strided_conv():
  # <conv_s2(y), x> == <y, convT(x)> with the same kernel (zero padding in D and H, wrap in W).
  y = jnp.asarray(RNG.normal(size=(1, 8, 8, 16, 3)), jnp.float32)
  x = jnp.asarray(RNG.normal(size=(1, 4, 4, 8, 5)), jnp.float32)
  k = jnp.asarray(RNG.normal(size=(3, 3, 3, 3, 5)), jnp.float32)
  fwd = lambda t: ops.conv3d_valid(
    ops.pad_depth(ops.pad_erp(t, 1, 1), 1, 1), k, stride=(2, 2, 2), kernels="xla"
  )
  _, vjp = jax.vjp(fwd, y)
  kt = jnp.transpose(k, (0, 1, 2, 4, 3))
  np.testing.assert_allclose(
    vjp(x)[0], ops.conv_transpose3d_x2(x, kt, kernels="cpu"), rtol=1e-4, atol=1e-3
  )


def test_he_normal_has_flax_statistics_and_the_same_numbers_under_jit_and_vmap():
  key = jax.random.key(3)
  shape = (3, 3, 3, 16, 32)
  raw = layers.he_normal(key, shape)
  x = np.asarray(raw, np.float64)
  ref = np.asarray(jax.nn.initializers.he_normal()(key, shape), np.float64)
  # The same distribution as flax's (truncated at 2 sigma, variance 2 / fan_in), other numbers.
  std = np.sqrt(2.0 / (27 * 16))
  assert raw.shape == shape and raw.dtype == jnp.float32
  np.testing.assert_allclose([x.mean(), x.std()], [0.0, std], atol=0.02 * std)
  np.testing.assert_allclose(x.std(), ref.std(), rtol=0.03)
  np.testing.assert_allclose(np.abs(x).max(), np.abs(ref).max(), rtol=0.05)
  assert np.abs(x).max() <= 2 * std / 0.87962566103423978
  assert not np.array_equal(x, layers.he_normal(jax.random.key(4), shape))
  np.testing.assert_array_equal(jax.jit(layers.he_normal, static_argnums=1)(key, shape), x)
  keys = jax.random.split(key, 3)
  batched = jax.vmap(lambda k: layers.he_normal(k, (5, 4)))(keys)
  for k, b in zip(keys, batched, strict=True):
    np.testing.assert_array_equal(b, layers.he_normal(k, (5, 4)))
  assert jax.eval_shape(lambda k: layers.he_normal(k, (5, 4)), key).shape == (5, 4)
  for bad in [(3, 3, 0, 8), (3, 3, 4, 0), (8,)]:
    with pytest.raises(ValueError, match=r"he_normal: expected a kernel shape"):
      layers.he_normal(key, bad)


def test_erp_padding_wraps_horizontally_only():
  x = jnp.arange(2 * 4 * 1, dtype=jnp.float32).reshape(1, 2, 4, 1)
  p = ops.pad_erp(x, 1, 1)[0, ..., 0]
  np.testing.assert_array_equal(p[0], 0)
  np.testing.assert_array_equal(p[1], [3, 0, 1, 2, 3, 0])


def test_upsample_wraps_at_the_seam():
  x = jnp.zeros((1, 2, 4, 1)).at[0, :, 0, 0].set(1.0)
  y = ops.upsample_bilinear(x, 4, 8)[0, :, :, 0]
  # Column 0 (the left of the seam) is interpolated with column 3's value, not edge-clamped.
  np.testing.assert_allclose(y[:, 0], 0.75)
  np.testing.assert_allclose(y[:, -1], 0.25)
  with pytest.raises(ValueError, match="integer"):
    ops.upsample_bilinear(x, 3, 6)


def test_modules_run_and_keep_shapes():
  rngs = nnx.Rngs(0)
  run = nnx.jit(lambda m, a: m(a))  # one compile per module, not one per op
  x = jnp.ones((2, 16, 32, 4))
  assert run(layers.ConvBN(4, 8, 3, stride=2, rngs=rngs), x).shape == (2, 8, 16, 8)
  assert run(layers.ASPP(4, 8, 6, (1, 2, 3), rngs=rngs), x).shape == (2, 16, 32, 6)
  assert [t.shape for t in run(layers.SPP(4, 3, (8, 4), rngs=rngs), x)] == [(2, 16, 32, 3)] * 2
  v = jnp.ones((1, 8, 8, 16, 4))
  assert run(layers.Conv3dBN(4, 6, stride=2, rngs=rngs), v).shape == (1, 4, 4, 8, 6)
  assert run(layers.ConvTranspose3d(4, 6, rngs=rngs), v).shape == (1, 16, 16, 32, 6)


@pytest.mark.parametrize("kh,kw,h,w", [(4, 4, 8, 16), (3, 5, 10, 17), (8, 8, 8, 16), (1, 1, 3, 6)])
def test_avg_pool_equals_a_numpy_window_mean(kh, kw, h, w):
  x = RNG.normal(size=(2, h, w, 3))
  oh, ow = h // kh, w // kw
  ref = np.zeros((2, oh, ow, 3))
  for i in range(oh):
    for j in range(ow):
      ref[:, i, j] = x[:, i * kh : (i + 1) * kh, j * kw : (j + 1) * kw].mean(axis=(1, 2))
  xf = jnp.asarray(x, jnp.float32)
  np.testing.assert_allclose(
    jax.jit(ops.avg_pool, static_argnums=(1, 2))(xf, kh, kw), ref, rtol=1e-5, atol=1e-6
  )
  # The gradient spreads each window's cotangent evenly over its pixels; the cropped edge
  # rows and columns get none.
  g = jax.grad(
    lambda a: jnp.sum(ops.avg_pool(a, kh, kw) * jnp.arange(oh * ow).reshape(1, oh, ow, 1))
  )(xf)
  want = np.zeros((2, h, w, 3))
  want[:, : oh * kh, : ow * kw] = np.repeat(
    np.repeat(np.arange(oh * ow).reshape(oh, ow), kh, 0), kw, 1
  )[None, :, :, None] / (kh * kw)
  np.testing.assert_allclose(g, want, rtol=1e-6, atol=1e-7)


def test_avg_pool_rejects_windows_larger_than_the_map():
  with pytest.raises(ValueError, match="window"):
    ops.avg_pool(jnp.zeros((1, 4, 8, 3)), 8, 8)
  with pytest.raises(ValueError, match="window"):
    ops.avg_pool(jnp.zeros((1, 4, 8, 3)), 0, 2)


@pytest.mark.parametrize("k,h,w", [(3, 10, 18), (3, 11, 17), (1, 8, 16), (7, 13, 20)])
def test_stride2_space_to_depth_conv_equals_the_strided_conv(k, h, w):
  x = jnp.asarray(RNG.normal(size=(2, h, w, 3)), jnp.float32)
  kern = jnp.asarray(RNG.normal(size=(k, k, 3, 4)), jnp.float32)
  plain = lambda a, b: jax.lax.conv_general_dilated(
    a, b, (2, 2), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
  )
  np.testing.assert_allclose(
    ops.conv.conv2d_stride2_s2d(x, kern), plain(x, kern), rtol=1e-4, atol=1e-4
  )
  loss = lambda f: lambda a, b: jnp.sum(jnp.sin(f(a, b)))
  for u, v in zip(
    jax.grad(loss(ops.conv.conv2d_stride2_s2d), argnums=(0, 1))(x, kern),
    jax.grad(loss(plain), argnums=(0, 1))(x, kern),
    strict=True,
  ):
    np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
  "k,stride,dilation,h,w,cout",
  [
    (1, 1, 1, 7, 12, 3),
    (1, 2, 1, 7, 13, 3),
    (3, 1, 1, 8, 16, 3),
    (3, 1, 2, 9, 14, 3),
    (3, 2, 1, 9, 14, 3),
    (7, 1, 1, 10, 16, 1),
    (3, 2, 1, 9, 14, 1),
    (3, 1, 2, 9, 14, 1),
  ],
)
def test_conv2d_dispatch_equals_the_plain_convolution(k, stride, dilation, h, w, cout):
  # conv2d's own forms (1x1 as a matmul of the strided pixels, stride 2 by space-to-depth,
  # one output channel as tap outputs) against lax.conv_general_dilated: values and gradients.
  x = jnp.asarray(RNG.normal(size=(2, h, w, 5)), jnp.float32)
  kern = jnp.asarray(RNG.normal(size=(k, k, 5, cout)), jnp.float32)
  plain = lambda a, b: jax.lax.conv_general_dilated(
    a,
    b,
    (stride, stride),
    "VALID",
    rhs_dilation=(dilation, dilation),
    dimension_numbers=("NHWC", "HWIO", "NHWC"),
  )
  fast = lambda a, b: ops.conv2d(a, b, stride=stride, dilation=dilation)
  np.testing.assert_allclose(jax.jit(fast)(x, kern), plain(x, kern), rtol=1e-4, atol=1e-4)
  loss = lambda f: lambda a, b: jnp.sum(jnp.sin(f(a, b)))
  for u, v in zip(
    jax.jit(jax.grad(loss(fast), argnums=(0, 1)))(x, kern),
    jax.grad(loss(plain), argnums=(0, 1))(x, kern),
    strict=True,
  ):
    np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-4)


def _batch_norm_ref(x, scale, bias, eps, relu):
  """float64 numpy: normalise over all axes but the last with the biased variance."""
  x = np.asarray(x, np.float64)
  axes = tuple(range(x.ndim - 1))
  mean, var = x.mean(axes), x.var(axes)
  y = (x - mean) / np.sqrt(var + eps) * scale + bias
  return (np.maximum(y, 0) if relu else y), mean, var


def _batch_norm_jnp(x, scale, bias, eps, relu):
  """The same formula in plain jnp (autodiff gives its VJP)."""
  axes = tuple(range(x.ndim - 1))
  mean = x.mean(axes)
  var = ((x - mean) ** 2).mean(axes)
  y = (x - mean) * jax.lax.rsqrt(var + eps) * scale + bias
  return (jax.nn.relu(y) if relu else y), mean, var


@pytest.mark.parametrize("relu", [False, True])
# The channel sums of arrays of 2^18 values or more halve their rows (the product of all axes
# but the last two) while the count is even: 128 rows to one, 3 * 2^13 to 3 then summed.
# Smaller arrays take one sum.
@pytest.mark.parametrize(
  "shape", [(2, 3, 5, 7, 4), (3, 6, 10, 8), (2, 64, 64, 32), (3, 8, 1024, 4, 3)]
)
def test_fused_batch_norm_matches_numpy_and_its_gradient_checks(shape, relu):
  x = jnp.asarray(RNG.normal(1.5, 2.0, size=shape), jnp.float32)
  scale = jnp.asarray(RNG.uniform(0.5, 1.5, size=shape[-1:]), jnp.float32)
  bias = jnp.asarray(RNG.normal(size=shape[-1:]), jnp.float32)
  got = jax.jit(ops.batch_norm, static_argnums=(3, 4))(x, scale, bias, 1e-5, relu)
  for a, b in zip(got, _batch_norm_ref(x, scale, bias, 1e-5, relu), strict=True):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
  # All three outputs carry gradient (the module stop-gradients the running statistics, but
  # the function's VJP is complete): the closed-form VJP equals autodiff of the plain
  # formula, and (without the ReLU, whose kink finite differences straddle at some of the
  # 10^5 pixels) agrees with finite differences along random directions.
  f = lambda x, s, b: ops.batch_norm(x, s, b, 1e-5, relu)
  cot = tuple(jnp.asarray(RNG.normal(size=o.shape), jnp.float32) for o in got)
  fused = jax.jit(lambda *a: jax.vjp(f, *a)[1](cot))(x, scale, bias)
  plain = jax.jit(lambda *a: jax.vjp(lambda *b: _batch_norm_jnp(*b, 1e-5, relu), *a)[1](cot))(
    x, scale, bias
  )
  for a, b in zip(fused, plain, strict=True):
    np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-3 * float(np.abs(b).max()))
  if not relu:
    check_grads(f, (x, scale, bias), order=1, modes=["rev"], atol=2e-2, rtol=2e-2)


@pytest.mark.parametrize("shape", [(2, 64, 64, 32), (3, 8, 1024, 4, 3)])
def test_batch_norm_statistics_are_the_same_under_both_policies(shape):
  x = jnp.asarray(RNG.normal(1.5, 2.0, size=shape), jnp.float32)
  scale, bias = jnp.full(shape[-1:], 1.3, jnp.float32), jnp.full(shape[-1:], 0.2, jnp.float32)
  g = jnp.asarray(RNG.normal(size=shape), jnp.float32)

  def out_and_vjp(kernels):
    f = lambda *a: ops.batch_norm(*a, 1e-5, True, kernels=kernels)
    y, vjp = jax.vjp(f, x, scale, bias)
    return y, vjp((g, jnp.ones_like(y[1]), jnp.ones_like(y[2])))

  cpu, xla = jax.jit(lambda: out_and_vjp("cpu"))(), jax.jit(lambda: out_and_vjp("xla"))()
  for a, b in zip(jax.tree.leaves(cpu), jax.tree.leaves(xla), strict=True):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(np.abs(b).max()))
  text = str(jax.make_jaxpr(lambda: out_and_vjp("xla"))())
  assert "slice" not in text  # one jnp.sum per statistic, no halving


def test_batch_norm_variance_keeps_precision_when_the_mean_dominates():
  # E[x^2] - E[x]^2 cancels catastrophically here (relative error 1e-4 seen); two-pass: 1e-7.
  x = RNG.normal(10.0, 0.5, size=(12, 64, 128, 16)).astype(np.float32)
  _, _, var = jax.jit(ops.batch_norm)(jnp.asarray(x), jnp.ones(16), jnp.zeros(16))
  np.testing.assert_allclose(var, x.astype(np.float64).reshape(-1, 16).var(0), rtol=1e-5)


def test_batch_norm_module_is_nnx_batch_norm_with_a_fused_kernel():
  x = jnp.asarray(RNG.normal(0.5, 3.0, size=(2, 4, 6, 12, 5)), jnp.float32)
  ours = layers.BatchNorm(5, momentum=0.9, rngs=nnx.Rngs(0))
  ref = nnx.BatchNorm(5, momentum=0.9, rngs=nnx.Rngs(0))
  assert jax.tree.structure(nnx.state(ours)) == jax.tree.structure(nnx.state(ref))
  for relu in (False, True):
    y = ours(x, relu=relu)
    want = ref(x)
    np.testing.assert_allclose(y, jax.nn.relu(want) if relu else want, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ours.mean[...], ref.mean[...], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ours.var[...], ref.var[...], rtol=1e-5, atol=1e-6)
  g_ours = nnx.grad(lambda m: jnp.sum(jnp.sin(m(x))))(ours)
  g_ref = nnx.grad(lambda m: jnp.sum(jnp.sin(m(x))))(ref)
  for a, b in zip(jax.tree.leaves(g_ours), jax.tree.leaves(g_ref), strict=True):
    np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
  ev_ours, ev_ref = (
    nnx.view(ours, use_running_average=True),
    nnx.view(ref, use_running_average=True),
  )
  np.testing.assert_allclose(ev_ours(x), ev_ref(x), rtol=1e-5, atol=1e-5)


def test_batch_norm_rejects_mismatched_shapes():
  x = jnp.zeros((2, 4, 6, 5))
  with pytest.raises(ValueError, match="scale and bias"):
    ops.batch_norm(x, jnp.ones(4), jnp.zeros(5))
  with pytest.raises(ValueError, match="batch_norm"):
    ops.batch_norm(jnp.zeros(5), jnp.ones(5), jnp.zeros(5))


def test_rematerialised_blocks_keep_one_map_each_and_the_same_gradient():
  class Block(nnx.Module):
    def __init__(self, *, rngs):
      self.linears = nnx.List([nnx.Linear(256, 256, rngs=rngs) for _ in range(4)])

    def __call__(self, x):
      for linear in self.linears:
        x = jnp.tanh(linear(x))
      return x

  blocks = nnx.List([Block(rngs=nnx.Rngs(i)) for i in range(6)])
  graphdef, params = nnx.split(blocks)
  x = jnp.asarray(RNG.normal(size=(1024, 256)), jnp.float32)

  def loss(params, x):
    for block in nnx.merge(graphdef, params):
      x = layers.block_call(block, x)
    return jnp.sum(x**2)

  temp, grads = {}, {}
  for mode in layers.REMAT:

    def grad(params, x, mode=mode):
      with layers.rematerialise(mode):
        return jax.grad(loss)(params, x)

    compiled = (
      jax.jit(grad, compiler_options=layers.remat_compiler_options(mode, jax.default_backend()))
      .lower(params, x)
      .compile()
    )
    temp[mode] = compiled.memory_analysis().temp_size_in_bytes
    grads[mode] = compiled(params, x)
  # 24 maps of 1 MB kept without remat; the 6 blocks' inputs and one block's maps with it.
  # XLA's scheduling moves the ratio with the jaxlib (0.42 on 0.12.1, 0.53 on 0.10.0 with
  # cpu_setup's flag); the recomputation merged back by CSE gives more than 1.2.
  assert temp["blocks"] < 0.6 * temp["none"], temp
  assert_leaves_close(grads["none"], grads["blocks"], rtol=1e-5)
  with pytest.raises(ValueError, match="remat: expected one of"):
    layers.remat_compiler_options("all", "cpu")
