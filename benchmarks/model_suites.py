"""The model suites: the paper-scale and reference-equivalent models end to end
(`model_config`, `model_functions`, shared with the PyTorch pairing), and their parts."""

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import time_jitted


def model_config(name):
  """The model settings of "paper", "reference-equivalent" (below) or "tiny coarse" (the
  quick runs')."""
  from panojax.configs import models

  if name == "tiny coarse":
    return models.tiny("coarse")
  # The reference-equivalent model has the table's widths, as benchmarks/torch_reference.py.
  c = models.panodepth("table" if name == "reference-equivalent" else "paper")
  if name == "reference-equivalent":
    # What the public PyTorch code effectively computes: 12 planes per level, three stacked
    # hourglasses per level, one synthesised view.
    c.stereo.planes = (12, 12)
    c.views = ((0.0, 0.24, 0.0),)
  return c


def model_functions(name, height=256):
  """The models suite's functions for one config, with their inputs (batch 1, `height` x
  2 `height`) and the number of parameters: "forward" (state, images) -> final depth with
  BatchNorm on the batch's statistics (the forward of a training step), "inference" the same
  with BatchNorm's running averages (as `panojax.inference` runs the model), and "step"
  (state, images, gt) -> the total loss's gradient."""
  from flax import nnx

  from panojax import losses
  from panojax.models import panodepth

  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.uniform(size=(1, height, 2 * height, 3)), jnp.float32)
  gt = jnp.asarray(rng.uniform(0.5, 8.0, (1, height, 2 * height)), jnp.float32)
  model = panodepth.PanoDepth.from_config(model_config(name), rngs=nnx.Rngs(0))
  graphdef, state = nnx.split(model)
  eval_graphdef = nnx.split(nnx.view(model, use_running_average=True))[0]

  def forward(state, x):
    return nnx.merge(graphdef, state)(x)["depth"]

  def inference(state, x):
    return nnx.merge(eval_graphdef, state)(x)["depth"]

  def grad_step(state, x, y):
    def loss(st):
      return losses.total_loss(nnx.merge(graphdef, st)(x), y, y > 0)[0]

    return jax.grad(loss)(state)

  fns = {"forward": forward, "inference": inference, "step": grad_step}
  return fns, (state, images, gt), panodepth.num_params(model)


def models_suite(quick=False, configs=("reference-equivalent", "paper")):
  """Whole-model forward and training step at 256x512, batch 1, and the 3D aggregation alone."""
  from flax import nnx

  from panojax import ops
  from panojax.models import aggregation

  out = []
  rng = np.random.default_rng(0)
  h = 32 if quick else 256
  for name in ("tiny coarse",) if quick else configs:
    fns, (state, images, gt), params = model_functions(name, h)
    # One warm-up call (the first call also pays for first-touch page faults of its buffers),
    # then the median and the fastest of a few: more for the reference-equivalent config,
    # whose rows carry the speed targets.
    fwd_calls, step_calls = (5, 3) if name == "reference-equivalent" else (3, 2)
    if quick:
      fwd_calls = step_calls = 1
    out.append(
      time_jitted(
        f"PanoDepth {name} fwd {h}x{2 * h} b1",
        fns["forward"],
        state,
        images,
        repeat=fwd_calls,
        warmup=1,
        min_time=0,
        params=params,
      )
    )
    if name in ("reference-equivalent", "tiny coarse"):
      out.append(
        time_jitted(
          f"PanoDepth {name} inference {h}x{2 * h} b1",
          fns["inference"],
          state,
          images,
          repeat=fwd_calls,
          warmup=1,
          min_time=0,
        )
      )
    out.append(
      time_jitted(
        f"PanoDepth {name} fwd+bwd {h}x{2 * h} b1",
        fns["step"],
        state,
        images,
        gt,
        repeat=step_calls,
        warmup=1,
        min_time=0,
      )
    )
  # The 3D aggregation of level 1 (paper: D = 48 at 64x128, 32 channels, 3 hourglasses).
  d, vh, c = (8, 8, 4) if quick else (48, 64, 32)
  agg = aggregation.Aggregation(c, c, 3, rngs=nnx.Rngs(0))
  gd, st = nnx.split(agg)
  vol = jnp.asarray(rng.normal(size=(1, d, vh, 2 * vh, c)), jnp.float32)
  fwd = lambda st, v: nnx.merge(gd, st)(v)[-1]
  # 5 forward calls and 3 of the backward: they carry two targets.
  fwd_calls, bwd_calls = (1, 1) if quick else (5, 3)
  out.append(
    time_jitted(
      f"3D aggregation L1 ({d}x{vh}x{2 * vh}x{c}, 3 HG) fwd",
      fwd,
      st,
      vol,
      repeat=fwd_calls,
      min_time=0,
      kernels=ops.resolve(),
    )
  )
  bwd = lambda st, v: jax.grad(lambda s, vv: jnp.sum(nnx.merge(gd, s)(vv)[-1]), argnums=(0, 1))(
    st, v
  )
  out.append(time_jitted("3D aggregation L1 fwd+bwd", bwd, st, vol, repeat=bwd_calls, min_time=0))
  return out


def _module_timings(label, module, *inputs, repeat=3):
  """Forward and forward+backward (w.r.t. parameters) of an NNX module on `inputs`."""
  from flax import nnx

  gd, st = nnx.split(module)

  def fwd(st, *x):
    out = nnx.merge(gd, st)(*x)
    return out[-1] if isinstance(out, (list, tuple)) else out

  def bwd(st, *x):
    return jax.grad(
      lambda s: sum(jnp.sum(o.astype(jnp.float32)) for o in jax.tree.leaves(fwd(s, *x)))
    )(st)

  return [
    time_jitted(f"{label} fwd", fwd, st, *inputs, repeat=repeat, min_time=0),
    time_jitted(f"{label} fwd+bwd", bwd, st, *inputs, repeat=repeat, min_time=0),
  ]


def components_suite(quick=False):
  """The paper configuration's parts at 256x512, batch 1: the coarse CoordNet and the shared
  feature extractor on the 4 views."""
  from flax import nnx

  from panojax.models import coordnet, features

  name, h, repeat = ("tiny", 32, 1) if quick else ("paper", 256, 3)
  c = model_config("tiny coarse" if quick else "paper")
  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.uniform(size=(1, h, 2 * h, 3)), jnp.float32)
  out = _module_timings(
    f"CoordNet {name} {h}x{2 * h} b1",
    coordnet.CoordNet(**c.coarse, rngs=nnx.Rngs(0)),
    images,
    repeat=repeat,
  )
  views = jnp.asarray(rng.uniform(size=(4, h, 2 * h, 3)), jnp.float32)
  s = c.stereo
  extractor = features.FeatureExtractor(
    width=s.width,
    blocks=s.blocks,
    spp_scales=s.spp_scales,
    feature_channels=s.feature_channels,
    num_levels=len(s.planes),
    rngs=nnx.Rngs(0),
  )
  out += _module_timings(
    f"feature extractor {name}, 4 views {h}x{2 * h}", extractor, views, repeat=repeat
  )
  return out
