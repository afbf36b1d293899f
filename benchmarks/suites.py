"""The benchmark suites of `bin/bench.py` (the model, its parts, inference and memory here; the
training side in training_suites.py; PyTorch pairing in torch_pairing.py), and SUITES, by
name. Each returns a list of `harness.Result` rows."""

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import Result, compiled_peak_mb, process_peak_rss_mb, time_jitted
from benchmarks.model_suites import components_suite, models_suite
from benchmarks.training_suites import input_suite, training_suite


def foundation_suite():
  """DIBR (3 views) and the variance cost volume (issue 2 targets)."""
  from panojax import dibr, swl

  out = []
  ts = dibr.vertical_translations([-0.24, 0.24, 0.4])
  rng = np.random.default_rng(0)
  for h in (256, 512):
    image = jnp.asarray(rng.uniform(size=(h, 2 * h, 3)), jnp.float32)
    depth = jnp.asarray(rng.uniform(0.5, 8.0, (h, 2 * h)), jnp.float32)
    fwd = lambda im, d: dibr.render_views(im, d, ts)
    out.append(time_jitted(f"render_views 3 views {h}x{2 * h} fwd", fwd, image, depth))
    loss = lambda im, d: jnp.sum(dibr.render_views(im, d, ts)[0] ** 2)
    out.append(
      time_jitted(
        f"render_views 3 views {h}x{2 * h} fwd+bwd", jax.grad(loss, argnums=(0, 1)), image, depth
      )
    )
  h, w, d, c = 64, 128, 48, 32
  ref = jnp.asarray(rng.normal(size=(h, w, c)), jnp.float32)
  src = jnp.asarray(rng.normal(size=(3, h, w, c)), jnp.float32)
  baselines = jnp.asarray([-0.24, 0.24, 0.4], jnp.float32)
  planes = swl.hypothesis_planes(0.2, 8.0, d)
  for mode in ("linear", "exact"):
    vol = lambda r, s, m=mode: swl.variance_cost_volume(r, s, baselines, planes, mode=m)
    out.append(time_jitted(f"variance_cost_volume {h}x{w}x{d}x{c} M=3 {mode} fwd", vol, ref, src))
    vloss = lambda r, s, m=mode: jnp.sum(
      swl.variance_cost_volume(r, s, baselines, planes, mode=m) ** 2
    )
    out.append(
      time_jitted(
        f"variance_cost_volume {h}x{w}x{d}x{c} M=3 {mode} fwd+bwd",
        jax.grad(vloss, argnums=(0, 1)),
        ref,
        src,
      )
    )
  return out


def inference_suite():
  """Predictor latency (first call with compile, then steady) and images/s over 16 images, for
  the quickstart model (freshly initialised weights: the timing does not depend on them)."""
  from flax import nnx

  from panojax import inference
  from panojax.configs import quickstart
  from panojax.models import panodepth

  qs = quickstart.get_config()
  out = []
  for h in (256, 512):
    qs.data.height = h
    model = panodepth.PanoDepth.from_config(qs.model, rngs=nnx.Rngs(0))
    pred = inference.Predictor(qs, *nnx.split(model), 0)
    image = np.random.default_rng(0).uniform(size=(h, 2 * h, 3)).astype(np.float32)
    t = time.perf_counter()
    pred(image)
    first = time.perf_counter() - t
    times = []
    for _ in range(3):
      t = time.perf_counter()
      pred(image)
      times.append(time.perf_counter() - t)
    t = time.perf_counter()
    for _ in range(16):
      pred(image)
    rate = 16 / (time.perf_counter() - t)
    model_in = jnp.asarray(image[None])
    peak = compiled_peak_mb(pred.fn.lower(pred.variables, model_in).compile())
    out.append(
      Result(
        f"predictor quickstart model {h}x{2 * h}",
        1e3 * float(np.median(times)),
        compile_s=first,
        peak_mb=peak,
        min_ms=1e3 * min(times),
        extra={
          "first_call_s": round(first, 2),
          "images_per_s_16": round(rate, 2),
          "process_peak_rss_mb": round(process_peak_rss_mb()),
        },
      )
    )
  return out


def memory_suite(
  batches=(1, 8), variants=(("float32", "none"), ("bfloat16", "none"), ("bfloat16", "blocks"))
):
  """XLA's memory estimate of the paper model's training step (256x512, the real
  `train_step`: model, loss, gradients, Adam) per batch size, compute dtype and
  rematerialisation: compiled, not run. The estimate is the backend's (on a CPU, XLA:CPU's
  buffer assignment; a GPU's differs). The ms column is the compile time."""
  from panojax.configs import panodepth_3d60
  from panojax.training import state as state_lib
  from panojax.training import step as step_lib

  out = []
  for b in batches:
    for dtype, remat in variants:
      c = panodepth_3d60.get_config()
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
          f"paper train step {h}x{2 * h} b{b} {dtype} remat={remat}",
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
