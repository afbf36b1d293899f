"""The benchmark suites of `bin/bench.py` (the model, its parts, inference and memory here; the
training side in training_suites.py; PyTorch pairing in torch_pairing.py), and SUITES, by
name. Each returns a list of `harness.Result` rows; `quick=True` runs it at its smallest size
(tiny models and inputs, one timed call), which the tests do so that no suite can break
unseen."""

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import Result, compiled_peak_mb, process_peak_rss_mb, time_jitted
from benchmarks.model_suites import components_suite, models_suite
from benchmarks.training_suites import input_suite, training_suite


def calls(quick):
  """`time_jitted`'s call counts: one timed call when `quick`."""
  return {"repeat": 1, "min_time": 0} if quick else {}


def foundation_suite(quick=False):
  """DIBR (3 views) and the variance cost volume (issue 2 targets)."""
  from panojax import dibr, swl

  out = []
  ts = dibr.vertical_translations([-0.24, 0.24, 0.4])
  rng = np.random.default_rng(0)
  for h in (16,) if quick else (256, 512):
    image = jnp.asarray(rng.uniform(size=(h, 2 * h, 3)), jnp.float32)
    depth = jnp.asarray(rng.uniform(0.5, 8.0, (h, 2 * h)), jnp.float32)
    fwd = lambda im, d: dibr.render_views(im, d, ts)
    out.append(
      time_jitted(f"render_views 3 views {h}x{2 * h} fwd", fwd, image, depth, **calls(quick))
    )
    loss = lambda im, d: jnp.sum(dibr.render_views(im, d, ts)[0] ** 2)
    out.append(
      time_jitted(
        f"render_views 3 views {h}x{2 * h} fwd+bwd",
        jax.grad(loss, argnums=(0, 1)),
        image,
        depth,
        **calls(quick),
      )
    )
  h, w, d, c = (8, 16, 4, 4) if quick else (64, 128, 48, 32)
  ref = jnp.asarray(rng.normal(size=(h, w, c)), jnp.float32)
  src = jnp.asarray(rng.normal(size=(3, h, w, c)), jnp.float32)
  baselines = jnp.asarray([-0.24, 0.24, 0.4], jnp.float32)
  planes = swl.hypothesis_planes(0.2, 8.0, d)
  for mode in ("linear", "exact"):
    vol = lambda r, s, m=mode: swl.variance_cost_volume(r, s, baselines, planes, mode=m)
    name = f"variance_cost_volume {h}x{w}x{d}x{c} M=3 {mode}"
    out.append(time_jitted(f"{name} fwd", vol, ref, src, **calls(quick)))
    vloss = lambda r, s, m=mode: jnp.sum(
      swl.variance_cost_volume(r, s, baselines, planes, mode=m) ** 2
    )
    out.append(
      time_jitted(f"{name} fwd+bwd", jax.grad(vloss, argnums=(0, 1)), ref, src, **calls(quick))
    )
  return out


def inference_suite(quick=False):
  """Predictor latency (first call with compile, then steady) and images/s over 16 images, for
  the quickstart model (freshly initialised weights: the timing does not depend on them)."""
  from flax import nnx

  from panojax import inference
  from panojax.configs import quickstart, tiny
  from panojax.models import panodepth

  qs = tiny.get_config("coarse") if quick else quickstart.get_config()
  name = "tiny coarse" if quick else "quickstart"
  steady, batch = (1, 2) if quick else (3, 16)
  out = []
  for h in (32,) if quick else (256, 512):
    qs.data.height = h
    model = panodepth.PanoDepth.from_config(qs.model, rngs=nnx.Rngs(0))
    pred = inference.Predictor(qs, *nnx.split(model), 0)
    image = np.random.default_rng(0).uniform(size=(h, 2 * h, 3)).astype(np.float32)
    t = time.perf_counter()
    pred(image)
    first = time.perf_counter() - t
    times = []
    for _ in range(steady):
      t = time.perf_counter()
      pred(image)
      times.append(time.perf_counter() - t)
    t = time.perf_counter()
    for _ in range(batch):
      pred(image)
    rate = batch / (time.perf_counter() - t)
    model_in = jnp.asarray(image[None])
    peak = compiled_peak_mb(pred.fn.lower(pred.variables, model_in).compile())
    out.append(
      Result(
        f"predictor {name} model {h}x{2 * h}",
        1e3 * float(np.median(times)),
        compile_s=first,
        peak_mb=peak,
        min_ms=1e3 * min(times),
        extra={
          "first_call_s": round(first, 2),
          f"images_per_s_{batch}": round(rate, 2),
          "process_peak_rss_mb": round(process_peak_rss_mb()),
        },
      )
    )
  return out


def memory_suite(
  quick=False,
  batches=(1, 8),
  variants=(("float32", "none"), ("bfloat16", "none"), ("bfloat16", "blocks")),
):
  """XLA's memory estimate of the paper model's training step (256x512, the real
  `train_step`: model, loss, gradients, Adam) per batch size, compute dtype and
  rematerialisation: compiled, not run. The estimate is the backend's (on a CPU, XLA:CPU's
  buffer assignment; a GPU's differs). The ms column is the compile time."""
  from panojax.configs import panodepth_3d60, tiny
  from panojax.training import state as state_lib
  from panojax.training import step as step_lib

  out = []
  if quick:
    batches, variants = (1,), variants[-1:]
  for b in batches:
    for dtype, remat in variants:
      c = tiny.get_config("coarse") if quick else panodepth_3d60.get_config()
      c.model.dtype, c.model.remat, c.train.batch_size = dtype, remat, b
      h = c.data.height
      graphdef, _ = state_lib.create_state(c)
      t0 = time.perf_counter()
      # LLVM's optimisation level changes the code, not XLA's buffer assignment (the same
      # estimate), and compiles the paper step several times faster.
      compiled = (
        step_lib.make_train_step(graphdef, c)
        .lower(state_lib.abstract_state(c), state_lib.abstract_batch(c))
        .compile(compiler_options={"xla_backend_optimization_level": 0})
      )
      seconds = time.perf_counter() - t0
      mem = compiled.memory_analysis()
      out.append(
        Result(
          f"{'tiny coarse' if quick else 'paper'} train step {h}x{2 * h} b{b} {dtype} "
          f"remat={remat}",
          1e3 * seconds,
          compile_s=seconds,
          peak_mb=compiled_peak_mb(compiled),
          extra={
            "temp_MB": round(mem.temp_size_in_bytes / 2**20),
            "backend": jax.default_backend(),
          },
        )
      )
      print(f"  {out[-1].name}: temp {out[-1].extra['temp_MB']} MB", flush=True)
  return out


SUITES = {
  "foundation": foundation_suite,
  "components": components_suite,
  "models": models_suite,
  "training": training_suite,
  "inference": inference_suite,
  "memory": memory_suite,
  "input": input_suite,
}
