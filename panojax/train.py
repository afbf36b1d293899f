"""Training: the train state, pure jitted train/eval steps, and the loop.

The state is one pytree, `nnx.state((model, optimizer))`: it is what orbax saves and what the
mesh replicates. `train_step(state, batch) -> (state, metrics)` is pure and jitted with the state
donated. A step whose loss or gradient is not finite leaves the state unchanged and reports
`skipped = 1`; the loop then stops with a clear message (the last checkpoint on disk is the last
good one), or counts and continues if `config.train.on_nonfinite == "skip"`.

Data parallelism: a `jax.sharding.Mesh` with a `data` axis over all devices; the batch is
sharded on it, the state replicated, so jit inserts the gradient all-reduce and BatchNorm sees
the global batch. With several processes (`jax.distributed.initialize()` is called when the
environment names a cluster), each host reads its own shard of the data and the global batch is
assembled from the local ones; every host evaluates the whole validation split, and process 0
writes the run's files (config.json, metrics.jsonl, samples/, summary.md).
"""

import dataclasses
import functools
import itertools
import json
import math
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from panojax import checkpoint, losses, metrics
from panojax.models import panodepth


class NonFiniteLossError(FloatingPointError):
  pass


# --- distributed set-up ----------------------------------------------------------------------

def maybe_initialize_distributed():
  """Calls jax.distributed.initialize() when the environment describes several processes.

  Recognised: JAX_COORDINATOR_ADDRESS + JAX_NUM_PROCESSES + JAX_PROCESS_ID (explicit), or a
  SLURM / Open MPI / Cloud TPU environment, which jax detects on its own.
  """
  env = os.environ
  explicit = "JAX_COORDINATOR_ADDRESS" in env and int(env.get("JAX_NUM_PROCESSES", "1")) > 1
  cluster = int(env.get("SLURM_NTASKS", "1")) > 1 or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
  if explicit:
    jax.distributed.initialize(env["JAX_COORDINATOR_ADDRESS"], int(env["JAX_NUM_PROCESSES"]),
                               int(env["JAX_PROCESS_ID"]))
  elif cluster:
    jax.distributed.initialize()


def make_mesh():
  """All devices on one `data` axis; Auto axis type: jit propagates shardings (no explicit
  sharding annotations are needed inside the model)."""
  return jax.make_mesh((jax.device_count(),), ("data",),
                       axis_types=(jax.sharding.AxisType.Auto,))


def shard_batch(batch, mesh):
  """Host-local numpy batch -> global jax arrays sharded over the `data` axis."""
  sharding = jax.NamedSharding(mesh, jax.P("data"))
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)),
                      batch)


def replicate(tree, mesh):
  return jax.device_put(tree, jax.NamedSharding(mesh, jax.P()))


# --- state and steps -------------------------------------------------------------------------

def param_group(module_key):
  """The optimizer group of a parameter under the model's submodule `module_key`: 'coarse'
  for the first-stage network, 'stereo' for everything else."""
  return "coarse" if getattr(module_key, "key", None) == "coarse" else "stereo"


def param_labels(params):
  return jax.tree_util.tree_map_with_path(lambda path, _: param_group(path[0]), params)


def make_optimizer(optim):
  """Adam (beta 0.9/0.999) with two parameter groups, each halved every `decay_every` steps."""
  def adam(lr):
    schedule = optax.exponential_decay(lr, transition_steps=optim.decay_every, decay_rate=0.5,
                                       staircase=True)
    return optax.adam(schedule, b1=0.9, b2=0.999)

  tx = optax.partition({"coarse": adam(optim.lr_coarse), "stereo": adam(optim.lr_stereo)},
                       param_labels)
  if optim.get("clip_norm"):
    tx = optax.chain(optax.clip_by_global_norm(optim.clip_norm), tx)
  return tx


def create_state(config):
  """(graphdef, state) of the model and its optimizer."""
  model = panodepth.PanoDepth(config.model, rngs=nnx.Rngs(config.seed))
  optimizer = nnx.Optimizer(model, make_optimizer(config.optim), wrt=nnx.Param)
  return nnx.split((model, optimizer))


def abstract_state(config):
  return nnx.eval_shape(lambda: create_state(config)[1])


def warm_start(state, source):
  """`state` with the model's variables (parameters, BatchNorm statistics) that `source`, another
  run's train state, has at the same path and shape copied from it, and the optimizer state of
  each parameter group whose parameters were copied: e.g. a two-stage model starting from a
  coarse-only run's CoordNet and its Adam state. Groups with nothing copied (the stereo net
  here) keep their fresh optimizer state, so their schedule and bias correction start at zero;
  so does the optimizer's own step. Returns (state, copied, total) array counts."""
  src = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(source)[0]}
  flat, treedef = jax.tree_util.tree_flatten_with_path(state)

  def matching(path, leaf):          # the source's array for this leaf, or None
    other = src.get(jax.tree_util.keystr(path))
    ok = other is not None and other.shape == leaf.shape and other.dtype == leaf.dtype
    return other if ok else None

  def model_variable(path):          # [0][module]...value: a Variable, not a plain attribute
    return getattr(path[0], "key", None) == 0 and getattr(path[-1], "name", None) == "value"

  found = [(path, leaf, matching(path, leaf)) for path, leaf in flat]
  groups = {param_group(path[1]) for path, _, other in found
            if other is not None and model_variable(path)}
  leaves, copied = [], 0
  for path, leaf, other in found:
    take = other is not None and (model_variable(path) or any(_in_group(path, g)
                                                              for g in groups))
    leaves.append(other if take else leaf)
    copied += take
  if not copied:
    raise ValueError("init_from: the source checkpoint shares no parameter (same path and "
                     "shape) with this model")
  return jax.tree_util.tree_unflatten(treedef, leaves), copied, len(leaves)


def loss_kwargs(config):
  lc = config.loss
  return dict(coarse_weight=lc.coarse_weight, stereo_weight=lc.stereo_weight,
              level_weights=tuple(lc.level_weights),
              intermediate_weights=tuple(lc.intermediate_weights))


def _finite(tree):
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _in_group(path, group):
  """Whether a state leaf's path lies in optimizer parameter group `group` (the optax
  partition's `inner_states[group]`)."""
  keys = [getattr(k, "key", None) for k in path]
  return any(a == "inner_states" and b == group for a, b in zip(keys[:-1], keys[1:], strict=True))


def make_train_step(graphdef, config, *, coarse_only=False):
  """The pure step `(state, batch) -> (state, metrics)`, jitted with the state donated.

  With `coarse_only` (the paper's first stage) the stereo group's optimizer state stays as it
  was: its Adam moments, bias-correction count and learning-rate schedule start when the
  second stage does. (Advancing them on zero gradients would leave Adam's second moment
  bias-corrected for thousands of steps it never saw, and the stereo net's first updates
  up to ~30x too large.)"""
  d_min, d_max = config.model.d_min, config.model.d_max
  kwargs = loss_kwargs(config)

  def train_step(state, batch):
    # The arrays before the update, to fall back on when the step is not finite (the merged
    # modules share their Variables with `state`, so it is updated in place below).
    old = jax.tree.leaves(state)
    model, optimizer = nnx.merge(graphdef, state)

    def loss_fn(model):
      out = model(batch["rgb"], batch.get("views"), coarse_only=coarse_only)
      valid = losses.valid_mask(batch["depth"], d_min, d_max, batch.get("mask"))
      return losses.total_loss(out, batch["depth"], valid, **kwargs)

    (loss, terms), grads = nnx.value_and_grad(loss_fn, has_aux=True)(model)
    grad_norm = optax.tree.norm(grads)
    optimizer.update(model, grads)
    new_state = nnx.state((model, optimizer))
    ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & _finite(new_state)
    if coarse_only:
      new_state = jax.tree_util.tree_map_with_path(
          lambda p, new, prev: prev if _in_group(p, "stereo") else new, new_state,
          jax.tree.unflatten(jax.tree.structure(new_state), old))
    leaves, treedef = jax.tree.flatten(new_state)
    # A conditional, not a per-leaf select: XLA fused selects into their producers and the
    # compile time exploded (minutes) on CPU.
    leaves = jax.lax.cond(ok, lambda: leaves, lambda: old)
    new_state = jax.tree.unflatten(treedef, leaves)
    return new_state, {"loss": loss, "grad_norm": grad_norm,
                       "skipped": (~ok).astype(jnp.int32), **terms}

  return jax.jit(train_step, donate_argnums=0)


def make_eval_step(graphdef, config):
  """`(state, batch) -> (outputs, per-image metrics)` in inference mode (BN running stats)."""
  ev = config.eval

  def eval_step(state, batch):
    model, _ = nnx.merge(graphdef, state)
    model = nnx.view(model, use_running_average=True)
    out = model(batch["rgb"], batch.get("views"))
    per_image = {}
    keys = ["depth"] + (["coarse"] if "coarse" in out and out["coarse"] is not out["depth"]
                        else [])
    for key in keys:
      for protocol in metrics.PROTOCOLS:
        m = metrics.batch_metrics(out[key], batch["depth"], batch.get("mask"), d_min=ev.d_min,
                                  d_max=ev.d_max, protocol=protocol)
        prefix = "" if key == "depth" else "coarse/"
        per_image.update({f"{prefix}{protocol}/{k}": v for k, v in m.items()})
    keep = {k: out[k] for k in ("depth", "coarse", "synth", "synth_masks") if k in out}
    return keep, per_image

  return jax.jit(eval_step)


_JITTED_STEPS = {}    # what the steps compile from (JSON) -> ({coarse_only: step}, eval_step)
_JITTED_STEPS_KEPT = 4


def _json_value(x):
  """A config value JSON cannot write: arrays in full (numpy's repr elides long ones)."""
  return np.asarray(x).tolist() if hasattr(x, "__array__") else repr(x)


def jitted_steps(graphdef, config):
  """({coarse_only: train_step}, eval_step) for `config` (`graphdef` from its `create_state`).

  The same functions for every call in this process whose model, optimizer, loss and eval
  depth range are the same (the steps depend on nothing else; batch shapes are jit's own
  cache key): a repeated `train` call, as in a notebook or a resume, neither traces the steps
  nor looks them up in the compilation cache again. Three tiny-config runs of 6 steps in one
  process on 2 cores, compiled programs cached on disk: 27.1 s for the first, 9.4 and 8.1 s
  for the others. The last few configurations are kept."""
  key = json.dumps({"model": config.model.to_dict(), "optim": config.optim.to_dict(),
                    "loss": config.loss.to_dict(),
                    "eval_range": [config.eval.d_min, config.eval.d_max]},
                   sort_keys=True, default=_json_value)
  if key not in _JITTED_STEPS:
    while len(_JITTED_STEPS) >= _JITTED_STEPS_KEPT:
      del _JITTED_STEPS[next(iter(_JITTED_STEPS))]
    _JITTED_STEPS[key] = ({only: make_train_step(graphdef, config, coarse_only=only)
                           for only in (False, True)}, make_eval_step(graphdef, config))
  return _JITTED_STEPS[key]


def pad_batch(batch, size):
  """Pads every array of a (last, short) batch to `size` along axis 0; returns (batch, n)."""
  n = len(next(iter(batch.values())))
  if n == size:
    return batch, n
  pad = lambda x: np.concatenate([x, np.zeros((size - n,) + x.shape[1:], x.dtype)])
  return {k: pad(np.asarray(v)) for k, v in batch.items()}, n


def process_rows(x):
  """This process's rows of a global array sharded on axis 0 over the `data` axis (what it fed
  `shard_batch`), as numpy; the whole array when one process holds all of it."""
  if x.is_fully_addressable:
    return np.asarray(x)
  shards = {}
  for shard in x.addressable_shards:    # replicas of a slice are the same rows: keep one
    shards.setdefault(shard.index[0].indices(x.shape[0])[:2], shard.data)
  return np.concatenate([np.asarray(shards[k]) for k in sorted(shards)])


MODEL_INPUTS = ("rgb", "depth", "mask", "views")


def model_inputs(batch):
  """The arrays of a loader batch that the steps take (the loader adds others, e.g. names)."""
  return {k: v for k, v in batch.items() if k in MODEL_INPUTS}


def eval_batches(eval_step, state, source_ds, mesh, batch_size, *, max_batches=None):
  """Runs `eval_step` over `source_ds`; yields (inputs, outputs, per_image) of each batch:
  the loader's arrays, a function giving the model's outputs, and the per-image metrics, as
  numpy, this process's rows (a short last batch is padded for the step and cut back after
  it). The outputs are maps, copied to the host only by the callers that call for them.

  With several processes each one feeds the whole of `source_ds` as its part of the global
  batch and reads back its own rows: every process evaluates every image (an evaluation is a
  small part of a run) and gets the same metrics, with no gather."""
  for batch in itertools.islice(source_ds, max_batches):
    inputs = model_inputs(batch)
    padded, n = pad_batch(inputs, batch_size)
    out, per_image = eval_step(state, shard_batch(padded, mesh))
    rows = functools.partial(jax.tree.map, lambda v, n=n: process_rows(v)[:n])
    yield inputs, functools.partial(rows, out), rows(per_image)


def evaluate(eval_step, state, source_ds, mesh, batch_size, *, max_batches=None,
             keep_first=False):
  """One pass of `eval_batches`; returns (averaged metrics, (outputs, inputs) of the first
  batch, or None)."""
  acc = metrics.Accumulator()
  first = None
  for inputs, out, per_image in eval_batches(eval_step, state, source_ds, mesh, batch_size,
                                             max_batches=max_batches):
    acc.add(per_image)
    if keep_first and first is None:
      first = (out(), inputs)
  return acc.result(), first


# --- the loop --------------------------------------------------------------------------------

@dataclasses.dataclass
class RunResult:
  step: int
  final_eval: dict
  history: list
  workdir: pathlib.Path
  skipped_steps: int


def _jsonable(d):
  return {k: (float(v) if isinstance(v, (np.floating, np.integer, float, int, jnp.ndarray,
                                         np.ndarray)) else v) for k, v in d.items()}


def check_loop_config(config):
  """Raises ValueError naming the first bad field of the loop's settings (config.train,
  config.eval).

  Checked before anything is written: a zero interval would stop the run with a
  ZeroDivisionError after its first step, and a misspelt on_nonfinite would skip bad steps.
  """
  tc, ev = config.train, config.eval
  fields = (("train.batch_size", tc.batch_size, 1), ("train.num_steps", tc.num_steps, 0),
            ("train.coarse_only_steps", tc.get("coarse_only_steps", 0), 0),
            ("train.log_every", tc.log_every, 1),
            ("train.checkpoint_every", tc.checkpoint_every, 1),
            ("eval.every", ev.every, 1), ("eval.batch_size", ev.batch_size, 1))
  if ev.get("max_batches") is not None:
    fields += (("eval.max_batches", ev.max_batches, 1),)
  for name, value, least in fields:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
      raise ValueError(f"{name}: need an integer >= {least}, got {value!r}")
  if tc.get("on_nonfinite", "stop") not in ("stop", "skip"):
    raise ValueError(f"train.on_nonfinite: expected 'stop' or 'skip', got {tc.on_nonfinite!r}")
  if not 0 <= ev.d_min < ev.d_max:
    raise ValueError(f"eval.d_min, eval.d_max: need 0 <= d_min < d_max, got {ev.d_min}, "
                     f"{ev.d_max}")


def _flat(d, prefix=""):
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(_flat(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


def resume_changes(saved, config):
  """[(key, saved value, new value)] where `config` differs from a run's saved config.json dict.

  Raises ValueError if config.model differs: the checkpoints hold that model's parameters, and
  the run's config.json must go on describing them (the predictor and the evaluation build the
  model from it). Other settings (the number of steps, learning rates, evaluation) may change.
  """
  old, new = _flat(saved), _flat(json.loads(config.to_json_best_effort()))
  changed = [(k, old.get(k), new.get(k)) for k in sorted(old.keys() | new.keys())
             if old.get(k) != new.get(k)]
  model = [c for c in changed if c[0].startswith("model.")]
  if model:
    listed = "; ".join(f"{k}: {a!r} in config.json, {b!r} now" for k, a, b in model[:5])
    raise ValueError(f"resume: the workdir's checkpoints are of another model ({listed}). Use "
                     "a new workdir (train.init_from copies the parameters that match)")
  return changed


def _claim_workdir(workdir, config, resume, *, write):
  """Whether the run resumes; writes `config` as the workdir's config.json where `write` (the
  run's files are process 0's; checkpoints are orbax's). Raises ValueError before anything is
  written where the workdir's files would no longer match its checkpoints (`train`'s resume)."""
  steps_there = checkpoint.saved_steps(workdir / "checkpoints")
  if resume is None:
    resume = bool(steps_there)
  if steps_there and not resume:
    raise ValueError(f"resume=False, but {workdir / 'checkpoints'} holds checkpoints at steps "
                     f"{steps_there}: a new run there would mix with them (and stop at the "
                     "first step that exists). Use a new workdir, or delete that folder to "
                     "start over")
  saved = workdir / "config.json"
  changed = (resume_changes(json.loads(saved.read_text()), config)
             if steps_there and saved.is_file() else [])
  if write:
    if changed:
      print("resuming with changed settings: " + "; ".join(
          f"{k} {a!r} -> {b!r}" for k, a, b in changed), flush=True)
    tmp = saved.with_name("config.json.tmp")    # replaced whole: other processes read it
    tmp.write_text(config.to_json_best_effort(indent=2))
    tmp.replace(saved)
  return resume


def _open_log(path, start):
  """metrics.jsonl for appending, holding only the records up to step `start` (all of them at a
  fresh start are dropped): an interrupted run logged steps after its last checkpoint, which the
  resumed run logs again."""
  kept = []
  if start and path.is_file():
    for line in path.read_text().splitlines():
      try:
        if json.loads(line)["step"] <= start:
          kept.append(line + "\n")
      except (ValueError, KeyError, TypeError):    # a line cut off by the interruption
        continue
  log = path.open("w")
  log.writelines(kept)
  log.flush()
  return log


def train(config, workdir, *, resume=None, max_steps=None, progress=True):
  """Trains `config` in `workdir` (created); resumes from its latest checkpoint by default.

  resume: None resumes where there are checkpoints; False refuses a workdir that has some (a
  fresh run would mix with them); True resumes if there are any. A resumed run may change any
  setting but config.model (see `resume_changes`).

  Writes config.json, metrics.jsonl (one object per log step and per evaluation), checkpoints/,
  samples/ (a panel per evaluation) and summary.md. Returns a `RunResult`.
  """
  from panojax import viz
  from panojax.data import pipeline, sources

  check_loop_config(config)
  workdir = pathlib.Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  proc, nproc = jax.process_index(), jax.process_count()
  tc = config.train
  resume = _claim_workdir(workdir, config, resume, write=proc == 0)
  mesh = make_mesh()
  n_dev = jax.device_count()
  if tc.batch_size % n_dev:
    raise ValueError(f"train.batch_size {tc.batch_size} must be divisible by the "
                     f"{n_dev} devices")
  local_batch = tc.batch_size // nproc
  train_src = sources.make_source(config.data, "train")
  if config.model.mode == "stereo" and "views" not in train_src[0]:   # else: when traced
    raise ValueError(f"model.mode='stereo' takes real extra views, and data {config.data.name!r}"
                     " gives none: data.with_views=True for synthetic scenes, "
                     "data.extra_views=('Up',) for 3D60")
  val_src = sources.make_source(config.data, "val")
  train_ds = pipeline.train_dataset(train_src, batch_size=local_batch, seed=config.seed,
                                    augment=pipeline.augment_from_config(config.data.augment),
                                    shard_index=proc, shard_count=nproc)
  it = pipeline.to_iterator(train_ds, num_workers=config.data.get("num_workers", 0))

  graphdef, state = create_state(config)
  ckpt = checkpoint.Checkpoints(workdir / "checkpoints", save_every=tc.checkpoint_every,
                                keep_latest=tc.get("keep_latest", 2),
                                keep_best=tc.get("keep_best", 3))
  start = 0
  latest = ckpt.latest_step()
  if resume and latest is not None:
    state, data_state = ckpt.restore(latest, abstract_state(config))
    it.set_state(data_state)
    start = latest
  elif tc.get("init_from"):
    from panojax import run
    _, _, source, source_step = run.load_state(tc.init_from)
    state, copied, n = warm_start(state, source)
    print(f"init_from: {copied} of {n} state arrays from {tc.init_from} (step {source_step})",
          flush=True)
  state = replicate(state, mesh)
  steps, eval_step = jitted_steps(graphdef, config)
  coarse_steps = tc.get("coarse_only_steps", 0) if config.model.mode in ("two_stage",
                                                                         "refine") else 0
  total = tc.num_steps if max_steps is None else min(tc.num_steps, max_steps)
  history, skipped, last_eval = [], 0, {}
  log = _open_log(workdir / "metrics.jsonl", start) if proc == 0 else open(os.devnull, "w")

  def run_eval(step):
    ds = pipeline.eval_dataset(val_src, batch_size=config.eval.batch_size)
    t0 = time.perf_counter()
    res, first = evaluate(eval_step, state, ds, mesh, config.eval.batch_size,
                          max_batches=config.eval.get("max_batches"), keep_first=True)
    res = {"kind": "eval", "step": step, "seconds": time.perf_counter() - t0, **res}
    log.write(json.dumps(_jsonable(res)) + "\n")
    log.flush()
    if first is not None and proc == 0:
      out, inp = first
      viz_panel = viz.training_panel(inp, out, d_max=config.model.d_max)
      from panojax import io
      io.write_image(workdir / "samples" / f"step_{step:07d}.png", viz_panel)
    return res

  bar = None
  if progress and proc == 0:
    from tqdm import tqdm
    bar = tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
  t_last, n_last = time.perf_counter(), start
  try:
    for step in range(start, total):
      batch = next(it)
      batch = model_inputs(batch)
      fn = steps[step < coarse_steps]
      state, m = fn(state, shard_batch(batch, mesh))
      if int(m["skipped"]):
        skipped += 1
        if tc.get("on_nonfinite", "stop") == "stop":
          raise NonFiniteLossError(
              f"non-finite loss or gradient at step {step + 1} (loss={float(m['loss'])}); "
              f"the state was not updated and the run stops. Last good checkpoint: step "
              f"{ckpt.latest_step()} in {ckpt.directory}. Set train.on_nonfinite='skip' to "
              "skip such steps instead.")
      done = step + 1
      if done % tc.log_every == 0 or done == total:
        now = time.perf_counter()
        rate = (done - n_last) / max(now - t_last, 1e-9)
        t_last, n_last = now, done
        rec = {"kind": "train", "step": done, "steps_per_s": rate, "skipped_total": skipped,
               "stage": "coarse" if step < coarse_steps else "full",
               **{k: float(v) for k, v in m.items()}}
        history.append(rec)
        log.write(json.dumps(rec) + "\n")
        log.flush()
        if bar is not None:
          bar.set_postfix(loss=f"{rec['loss']:.4f}", sps=f"{rate:.2f}")
      metrics_for_ckpt = None
      if done % config.eval.every == 0 or done == total:
        last_eval = run_eval(done)
        metrics_for_ckpt = {"abs_rel": float(last_eval.get("metric/abs_rel", math.inf))}
      ckpt.save(done, state, it.get_state(), metrics=metrics_for_ckpt, force=done == total)
      if bar is not None:
        bar.update(1)
  finally:
    if bar is not None:
      bar.close()
    ckpt.close()
    log.close()
  if not last_eval and start >= total:
    last_eval = run_eval(total)
  if proc == 0:
    write_summary(workdir, config, last_eval, history, skipped)
  return RunResult(total, last_eval, history, workdir, skipped)


def write_summary(workdir, config, final_eval, history, skipped):
  lines = [f"# Run summary: {workdir}", "",
           f"mode `{config.model.mode}`, data `{config.data.name}`, "
           f"{config.train.num_steps} steps, batch {config.train.batch_size}, "
           f"skipped steps {skipped}", ""]
  if final_eval:
    lines += [f"Validation at step {final_eval.get('step')} "
              f"({final_eval.get('num_images')} images):", "",
              "Final depth:", "", metrics.table(final_eval), ""]
    if "coarse/metric/abs_rel" in final_eval:
      lines += ["Coarse depth:", "", metrics.table(final_eval, prefix="coarse/"), ""]
  if history:
    lines += [f"Last training loss: {history[-1]['loss']:.4f} "
              f"({history[-1]['steps_per_s']:.2f} steps/s)"]
  (pathlib.Path(workdir) / "summary.md").write_text("\n".join(lines) + "\n")


# Re-exported for users composing their own loops.
__all__ = ["create_state", "make_train_step", "make_eval_step", "train", "evaluate",
           "make_mesh", "shard_batch", "NonFiniteLossError"]
