"""The model suites: the paper-scale and reference-equivalent models end to end
(`model_config`, `model_functions`, shared with the PyTorch pairing), and their parts."""

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import time_jitted


def model_config(name):
  from panojax.configs import models

  # The reference-equivalent model has the table's widths, as benchmarks/torch_reference.py.
  c = models.panodepth("table" if name == "reference-equivalent" else "paper")
  if name == "reference-equivalent":
    # What the public PyTorch code effectively computes: 12 planes per level, three stacked
    # hourglasses per level, one synthesised view.
    c.stereo.planes = (12, 12)
    c.views = ((0.0, 0.24, 0.0),)
  return c


def model_functions(name):
  """The models suite's functions for one config, with their inputs (256x512, batch 1) and the
  number of parameters: "forward" (state, images) -> final depth with BatchNorm on the batch's
  statistics (the forward of a training step), "inference" the same with BatchNorm's running
  averages (as `panojax.inference` runs the model), and "step" (state, images, gt) -> the total
  loss's gradient."""
  from flax import nnx

  from panojax import losses
  from panojax.models import panodepth

  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.uniform(size=(1, 256, 512, 3)), jnp.float32)
  gt = jnp.asarray(rng.uniform(0.5, 8.0, (1, 256, 512)), jnp.float32)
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


def models_suite(configs=("reference-equivalent", "paper")):
  """Whole-model forward and training step at 256x512, batch 1, and the 3D aggregation alone."""
  from flax import nnx

  from panojax import ops
  from panojax.models import aggregation

  out = []
  rng = np.random.default_rng(0)
  for name in configs:
    fns, (state, images, gt), params = model_functions(name)
    # Seconds to minutes per call on a CPU: one warm-up call (the first call also pays for
    # first-touch page faults of its buffers), then the median and the fastest of a few: 5
    # forward and 3 step calls (about 2-3 s and 8-14 s each) for the reference-equivalent
    # config, whose rows carry the speed targets, 3 and 2 for the paper's.
    fwd_calls, step_calls = (5, 3) if name == "reference-equivalent" else (3, 2)
    out.append(
      time_jitted(
        f"PanoDepth {name} fwd 256x512 b1",
        fns["forward"],
        state,
        images,
        repeat=fwd_calls,
        warmup=1,
        min_time=0,
        params=params,
      )
    )
    if name == "reference-equivalent":
      out.append(
        time_jitted(
          f"PanoDepth {name} inference 256x512 b1",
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
        f"PanoDepth {name} fwd+bwd 256x512 b1",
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
  agg = aggregation.Aggregation(32, 32, 3, rngs=nnx.Rngs(0))
  gd, st = nnx.split(agg)
  vol = jnp.asarray(rng.normal(size=(1, 48, 64, 128, 32)), jnp.float32)
  fwd = lambda st, v: nnx.merge(gd, st)(v)[-1]
  # 5 forward calls (about 2 s each) and 3 of the backward (6-8 s): they carry two targets.
  out.append(
    time_jitted(
      "3D aggregation L1 (48x64x128x32, 3 HG) fwd",
      fwd,
      st,
      vol,
      repeat=5,
      min_time=0,
      kernels=ops.resolve(),
    )
  )
  bwd = lambda st, v: jax.grad(lambda s, vv: jnp.sum(nnx.merge(gd, s)(vv)[-1]), argnums=(0, 1))(
    st, v
  )
  out.append(time_jitted("3D aggregation L1 fwd+bwd", bwd, st, vol, repeat=3, min_time=0))
  return out


def _module_timings(label, module, *inputs):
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
    time_jitted(f"{label} fwd", fwd, st, *inputs, repeat=3, min_time=0),
    time_jitted(f"{label} fwd+bwd", bwd, st, *inputs, repeat=3, min_time=0),
  ]


def components_suite():
  """The paper configuration's parts at 256x512, batch 1: the coarse CoordNet, the shared
  feature extractor on the 4 views, and DIBR + the level-1 cost volume at the paper's sizes."""
  from flax import nnx

  from panojax.configs import models
  from panojax.models import coordnet, features

  c = models.panodepth()
  rng = np.random.default_rng(0)
  images = jnp.asarray(rng.uniform(size=(1, 256, 512, 3)), jnp.float32)
  out = _module_timings(
    "CoordNet paper 256x512 b1", coordnet.CoordNet(**c.coarse, rngs=nnx.Rngs(0)), images
  )
  views = jnp.asarray(rng.uniform(size=(4, 256, 512, 3)), jnp.float32)
  s = c.stereo
  extractor = features.FeatureExtractor(
    width=s.width,
    blocks=s.blocks,
    spp_scales=s.spp_scales,
    feature_channels=s.feature_channels,
    num_levels=len(s.planes),
    rngs=nnx.Rngs(0),
  )
  out += _module_timings("feature extractor paper, 4 views 256x512", extractor, views)
  return out
