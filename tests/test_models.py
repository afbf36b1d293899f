import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from panojax import dibr, losses, metrics
from panojax.configs import models
from panojax.models import coordnet, panodepth, stereo

H, W = 64, 128
QUICKSTART_COUNTS = (124_227, 156_538, 280_765)  # its CPU-scale widths: unchanged


@pytest.fixture(scope="module")
def batch():
  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.uniform(size=(2, H, W, 3)), jnp.float32)
  gt = jnp.asarray(rng.uniform(0.5, 6.0, (2, H, W)), jnp.float32)
  return images, gt


def stereo_net(c, seed=0):
  return stereo.SphericalStereo(**c, d_min=0.2, d_max=8.0, rngs=nnx.Rngs(seed))


def _counts(model_config):
  model = nnx.eval_shape(lambda: panodepth.PanoDepth.from_config(model_config, rngs=nnx.Rngs(0)))
  return (
    panodepth.num_params(model.coarse),
    panodepth.num_params(model.stereo),
    panodepth.num_params(model),
  )


def test_parameter_counts():
  from benchmarks import model_suites
  from panojax.configs import quickstart

  counts = {
    "paper": _counts(models.panodepth()),
    "table": _counts(models.panodepth("table")),
    "reference-equivalent": _counts(model_suites.model_config("reference-equivalent")),
    "quickstart": _counts(quickstart.get_config().model),
  }
  for name, (coarse, st, total) in counts.items():
    print(f"\n{name}: CoordNet {coarse:,}, stereo {st:,}, total {total:,}")
    assert total == coarse + st
  coarse, st, total = counts["paper"]  # the paper's text: 6.1M and 16.6M
  assert abs(coarse / 6.1e6 - 1) < 0.1 and abs(total / 16.6e6 - 1) < 0.1
  assert counts["paper"] == (6_068_451, 10_404_666, 16_473_117)
  assert counts["table"] == (1_680_419, 5_668_470, 7_348_889)  # the appendix table
  assert counts["reference-equivalent"] == counts["table"]  # planes and views hold no weights
  assert counts["quickstart"] == QUICKSTART_COUNTS
  with pytest.raises(ValueError, match="width: expected one of"):
    models.panodepth("wide")


@pytest.mark.parametrize("mode", panodepth.MODES)
def test_output_shapes_and_dtypes(batch, mode):
  images, _ = batch
  model = panodepth.PanoDepth.from_config(models.tiny(mode), rngs=nnx.Rngs(0))
  views = jnp.repeat(images[:, None], 3, axis=1) if mode == "stereo" else None
  out = nnx.jit(lambda m, x, v: m(x, v))(model, images, views)  # eager: ~45 s of compiles
  assert out["depth"].shape == (2, H, W) and out["depth"].dtype == jnp.float32
  assert np.all(np.isfinite(np.asarray(out["depth"]))) and np.all(np.asarray(out["depth"]) > 0)
  if mode != "stereo":
    assert out["coarse"].shape == (2, H, W)
  if mode in ("two_stage", "stereo"):
    assert [d.shape for d in out["levels"]] == [(2, H, W)] * 2
    assert [len(i) for i in out["intermediates"]] == [1, 1]
    assert out["confidence"].shape == (2, H, W)
  if mode == "two_stage":
    assert out["synth"].shape == (2, 3, H, W, 3) and out["synth_masks"].shape == (2, 3, H, W)


def test_uint8_images_are_the_same_input_as_their_float_values(batch):
  """A training batch's uint8 images (0-255) give what the same images in [0, 1] give (to the
  last bit or two: XLA divides by 255 as a multiplication)."""
  images, _ = batch
  pixels = np.round(np.asarray(images) * 255).astype(np.uint8)
  model = panodepth.PanoDepth.from_config(models.tiny("coarse"), rngs=nnx.Rngs(0))
  run = nnx.jit(lambda m, x: m(x)["depth"])
  np.testing.assert_allclose(
    run(model, pixels), run(model, pixels.astype(np.float32) / 255), rtol=1e-6
  )


def _rel(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return np.abs(a - b) / np.abs(a)


def _forward(model_config, images, dtype, kernels="auto"):
  c = model_config.copy_and_resolve_references()
  c.dtype, c.kernels = dtype, kernels
  model = panodepth.PanoDepth.from_config(c, rngs=nnx.Rngs(0))
  return nnx.jit(lambda m, x: m(x))(model, images)


def test_kernel_policies_and_bfloat16_give_the_same_model(batch):
  """The whole tiny model's training-mode forward (BatchNorm on the batch's statistics) traced
  under the "xla" policy (plain lax ops) and the "cpu" one from the same variables (each op's
  gradients are compared form by form in test_layers), and in bfloat16 compute."""
  images, _ = batch
  out = {
    (k, d): _forward(models.tiny(), images, d, k)
    for k, d in (("xla", "float32"), ("cpu", "float32"), ("cpu", "bfloat16"))
  }
  np.testing.assert_allclose(
    out["cpu", "float32"]["depth"], out["xla", "float32"]["depth"], rtol=1e-4, atol=1e-4
  )
  # bfloat16, freshly initialised weights (the untrained stereo's softmax is flat, so its depth
  # moves most): coarse depth within 0.2% at worst, final depth 1% on average, 8% at worst.
  f32, bf16 = out["cpu", "float32"], out["cpu", "bfloat16"]
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(bf16))  # outputs stay float32
  assert _rel(f32["coarse"], bf16["coarse"]).max() < 0.005
  rel = _rel(f32["depth"], bf16["depth"])
  assert rel.mean() < 0.02 and rel.max() < 0.15, (rel.mean(), rel.max())
  for field, value in (("kernels", "gpu"), ("dtype", "float16")):
    bad = models.tiny()
    bad[field] = value
    with pytest.raises(ValueError, match=f"{field}: expected one of"):
      panodepth.PanoDepth.from_config(bad, rngs=nnx.Rngs(0))


@pytest.mark.slow
def test_bfloat16_quickstart_model_stays_close_to_float32():
  from panojax.configs import quickstart

  c = quickstart.get_config()
  images = jnp.asarray(np.random.default_rng(1).uniform(size=(2, 128, 256, 3)), jnp.float32)
  f32, bf16 = (_forward(c.model, images, d) for d in ("float32", "bfloat16"))
  for key in ("coarse", "depth"):
    rel = _rel(f32[key], bf16[key])
    print(f"\nquickstart {key}: bf16 against f32, mean {rel.mean():.2e}, max {rel.max():.2e}")
    assert rel.mean() < 0.005 and rel.max() < 0.03


def _primitives(jaxpr):
  """(primitive name, input dtypes, output dtypes) of every equation, sub-jaxprs included."""
  from jax.extend import core

  for e in jaxpr.eqns:
    yield (
      e.primitive.name,
      tuple(str(v.aval.dtype) for v in e.invars),
      tuple(v.aval for v in e.outvars),
    )
    for sub in core.jaxprs_in_params(e.params):
      yield from _primitives(sub)


@pytest.mark.parametrize("kernels", ["xla", "cpu"])
def test_bfloat16_runs_the_convolutions_in_it_and_the_listed_numerics_in_float32(kernels):
  c = models.tiny()
  c.dtype, c.kernels = "bfloat16", kernels
  graphdef, state = nnx.split(panodepth.PanoDepth.from_config(c, rngs=nnx.Rngs(0)))
  images = jnp.zeros((2, H, W, 3), jnp.float32)
  jaxpr = jax.make_jaxpr(lambda s, x: nnx.merge(graphdef, s)(x))(state, images).jaxpr
  eqns = list(_primitives(jaxpr))
  convs = [(ins, outs) for name, ins, outs in eqns if name == "conv_general_dilated"]
  matmuls = [ins for name, ins, _ in eqns if name == "dot_general"]
  # Every convolution in bfloat16 but the output heads (one channel, float32).
  assert all(
    ins == ("float32", "float32") and outs[0].shape[-1] == 1
    for ins, outs in convs
    if ins != ("bfloat16", "bfloat16")
  )
  assert sum(ins == ("bfloat16", "bfloat16") for ins, _ in convs) >= 0.9 * len(convs)
  assert ("bfloat16", "bfloat16") in matmuls
  # Float32: BatchNorm's statistics and normalisation (rsqrt), the softmax (exp, max) and the
  # depth's log/exp, every sum (statistics, cost-volume variance, softmax, DIBR splatting).
  for name in ("rsqrt", "exp", "log", "reduce_max", "reduce_sum"):
    dtypes = {ins[0] for n, ins, _ in eqns if n == name}
    assert dtypes <= {"float32"}, (name, dtypes)
  assert {ins[0] for n, ins, _ in eqns if n == "scatter-add"} == {"float32"}  # DIBR's sums


def test_float32_model_with_x64_enabled(batch):
  # jax_enable_x64 (on in many scientific notebooks) makes jnp's default dtype float64: the
  # model must still initialise the same float32 parameters and trace a float32 forward (with
  # float64 biases a convolution raised a dtype error), float64 images included.
  images, _ = batch
  c = models.tiny("two_stage")
  want = jax.tree.leaves(nnx.state(panodepth.PanoDepth.from_config(c, rngs=nnx.Rngs(0))))
  with jax.enable_x64(True):
    model = panodepth.PanoDepth.from_config(c, rngs=nnx.Rngs(0))
    for a, b in zip(want, jax.tree.leaves(nnx.state(model)), strict=True):
      assert a.dtype == b.dtype and np.array_equal(a, b)
    graphdef, state = nnx.split(model)
    out = jax.eval_shape(lambda s, x: nnx.merge(graphdef, s)(x), state, images.astype(jnp.float64))
  floats = [o for o in jax.tree.leaves(out) if jnp.issubdtype(o.dtype, jnp.floating)]
  assert floats and all(o.dtype == jnp.float32 for o in floats)


def test_coarse_accepts_any_erp_size_and_rejects_others():
  net = coordnet.CoordNet(**models.tiny().coarse, rngs=nnx.Rngs(0))
  for h in (32, 48, 64):
    assert nnx.jit(lambda m, x: m(x))(net, jnp.zeros((1, h, 2 * h, 3))).shape == (1, h, 2 * h)
  for shape in [(1, 30, 60, 3), (1, 32, 48, 3)]:
    with pytest.raises(ValueError, match="image.*W == 2H"):
      net(jnp.zeros(shape))
  with pytest.raises(ValueError, match="channels"):
    net(jnp.zeros((1, 32, 64, 4)))


def test_stereo_rejects_bad_shapes():
  net = stereo_net(models.tiny().stereo)
  with pytest.raises(ValueError, match="divisible by 16"):
    net(jnp.zeros((1, 40, 80, 3)), jnp.zeros((1, 1, 40, 80, 3)), jnp.zeros(1))
  with pytest.raises(ValueError, match="baselines"):
    net(jnp.zeros((1, 32, 64, 3)), jnp.zeros((1, 2, 32, 64, 3)), jnp.zeros(3))
  with pytest.raises(ValueError, match="exact"):
    net(jnp.zeros((1, 32, 64, 3)), jnp.zeros((1, 1, 32, 64, 3)), jnp.zeros((1, 3)))
  bad = models.tiny()
  bad.views = ((0.2, 0.0, 0.0),)
  with pytest.raises(ValueError, match="exact"):
    panodepth.PanoDepth.from_config(bad, rngs=nnx.Rngs(0))


def test_first_scale_starts_the_cascade_at_half_resolution(monkeypatch):
  """first_scale=2: one level matching at 1/2 resolution with the 1/2-resolution widths (the
  two-level cascade's output resolution), against 1/4 for the default."""
  from panojax import swl

  volumes = []
  real = swl.variance_cost_volume
  monkeypatch.setattr(
    swl,
    "variance_cost_volume",
    lambda ref, *a, **kw: (volumes.append(ref.shape), real(ref, *a, **kw))[1],
  )
  images, sources = jnp.zeros((1, 32, 64, 3)), jnp.zeros((1, 2, 32, 64, 3))
  for first_scale, size in [(4, (8, 16)), (2, (16, 32))]:
    c = models.tiny().stereo
    c.planes, c.first_scale = (8,), first_scale
    net = nnx.eval_shape(lambda c=c: stereo_net(c))  # shapes only: traced, never run
    volumes.clear()
    out = nnx.eval_shape(lambda m: m(images, sources, jnp.array([-0.24, 0.24])), net)
    assert [v[:2] for v in volumes] == [size] and out["levels"][0].shape == (1, 32, 64)
    channels = c.feature_channels[{4: 0, 2: 1}[first_scale]]
    assert volumes[0][-1] == channels == net.aggregations[0].dres0[0].conv.kernel.shape[-2]
  c.planes = (8, 8, 4)
  with pytest.raises(ValueError, match="1 to 2 cascade levels from 1/2"):
    stereo_net(c)
  c.first_scale = 8
  with pytest.raises(ValueError, match="first_scale"):
    stereo_net(c)


def test_yaw_roll_of_input_rolls_output(batch):
  """Seam padding makes both stages yaw-equivariant, for rolls by multiples of the total
  stride (32 columns here: the SPP's coarsest pooling window at 1/4 resolution).

  The coordinate channels of CoordNet encode longitude and so (by design) break the symmetry:
  they are switched off here to test the padding alone. DIBR's own equivariance is tested on
  smooth depth in test_dibr (with random per-pixel depth, float rounding near the poles can
  flip which of many near-equal splats wins).
  """
  images, _ = batch
  c = models.tiny()
  c.coarse.coords = False
  net = coordnet.CoordNet(**c.coarse, rngs=nnx.Rngs(1))
  net.head.kernel[...] = net.head.kernel[...] * 300.0  # a non-flat output
  net = nnx.view(net, use_running_average=True)
  fwd = nnx.jit(lambda m, *x: m(*x))
  a, b = np.asarray(fwd(net, images)), np.asarray(fwd(net, jnp.roll(images, 32, axis=2)))
  assert np.std(a) > 1e-2
  np.testing.assert_allclose(np.roll(a, 32, axis=2), b, rtol=1e-4, atol=1e-4 * np.abs(a).max())

  st = nnx.view(stereo_net(c.stereo, 2), use_running_average=True)
  src = jnp.stack([images * 0.9, jnp.flip(images, 1)], axis=1)
  base = jnp.array([-0.24, 0.24])
  out = fwd(st, images, src, base)
  rolled = fwd(st, jnp.roll(images, 32, axis=2), jnp.roll(src, 32, axis=3), base)
  for lvl, lvl_rolled in zip(out["levels"], rolled["levels"], strict=True):
    assert np.std(np.asarray(lvl)) > 1e-4
    np.testing.assert_allclose(np.roll(lvl, 32, axis=2), lvl_rolled, rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def tiny_loss_and_grad():
  """The tiny two-stage model and one compiled (loss, gradient) of it, the loss weights an
  argument, shared by the gradient tests (each compile takes most of half a minute)."""
  model = panodepth.PanoDepth.from_config(models.tiny(), rngs=nnx.Rngs(0))

  def loss_fn(m, images, gt, valid, weights):
    return losses.total_loss(
      m(images), gt, valid, coarse_weight=weights[0], stereo_weight=weights[1]
    )[0]

  return model, nnx.jit(nnx.value_and_grad(loss_fn))


def test_stereo_loss_gradient_reaches_coarse_through_dibr(batch, tiny_loss_and_grad):
  images, gt = batch
  model, loss_and_grad = tiny_loss_and_grad
  _, grads = loss_and_grad(model, images, gt, gt > 0, jnp.array([0.0, 1.0]))  # stereo only
  g = jax.tree.leaves(nnx.state(grads.coarse, nnx.Param))
  total = sum(float(jnp.sum(jnp.abs(x))) for x in g)
  assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
  assert total > 0


def test_dibr_of_coarse_depth_is_differentiable_in_depth():
  rng = np.random.default_rng(0)
  im = jnp.asarray(rng.uniform(size=(16, 32, 3)), jnp.float32)
  d = jnp.asarray(rng.uniform(1, 3, (16, 32)), jnp.float32)
  g = jax.jit(jax.grad(lambda dd: jnp.sum(dibr.render_view(im, dd, jnp.array([0, 0.2, 0.0]))[0])))(
    d
  )
  assert float(jnp.abs(g).sum()) > 0


def test_loss_is_finite_with_holes_and_invalid_depth(batch, tiny_loss_and_grad):
  images, gt = batch
  gt = gt.at[:, :10].set(0.0).at[:, -5:].set(20.0)  # invalid (0) and out-of-range depth
  images = images.at[:, 20:30, 40:60].set(0.0)  # and black holes in the image
  model, loss_and_grad = tiny_loss_and_grad
  valid = metrics.valid_depth(gt, 0.2, 8.0)
  loss, grads = loss_and_grad(model, images, gt, valid, jnp.array([1.0, 0.02]))
  assert np.isfinite(float(loss))
  assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(grads))


def test_prior_level1_starts_from_the_prior_and_refines_it(batch):
  """level1='prior': planes around the given depth, outputs = prior + upsampled inverse-depth
  correction. Untrained (zero final cost convolutions, so flat logits) every output is the prior
  itself, at full resolution, even where the plane window is clipped at a range bound; other
  head weights move it; a missing prior is refused."""
  images, gt = batch
  c = models.tiny().stereo
  c.level1 = "prior"
  net = stereo_net(c)
  sources = jnp.repeat(images[:, None], 2, axis=1)
  baselines = jnp.asarray([-0.24, 0.24])
  prior = jnp.clip(gt, 0.3, 7.0)
  levels = nnx.jit(lambda net, p: net(images, sources, baselines, p)["levels"])
  out = levels(net, prior)
  assert [d.shape for d in out] == [(2, H, W)] * 2
  for depth in out:
    np.testing.assert_allclose(np.asarray(depth), np.asarray(prior), rtol=1e-4)
  key = jax.random.key(1)
  for agg in net.aggregations:
    for head in agg.heads:
      key, sub = jax.random.split(key)
      head[1].kernel[...] = jax.random.normal(sub, head[1].kernel.shape)
  moved = np.asarray(levels(net, prior)[-1])
  assert np.all(np.isfinite(moved)) and np.abs(moved - np.asarray(prior)).max() > 1e-3
  with pytest.raises(ValueError, match="prior"):
    net(images, sources, baselines)
  two_stage = models.tiny()
  two_stage.stereo.level1 = "prior"
  model = nnx.eval_shape(lambda: panodepth.PanoDepth.from_config(two_stage, rngs=nnx.Rngs(0)))
  assert model.stereo.use_prior
  two_stage.mode = "stereo"
  with pytest.raises(ValueError, match="prior"):
    panodepth.PanoDepth.from_config(two_stage, rngs=nnx.Rngs(0))
