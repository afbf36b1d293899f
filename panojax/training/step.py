"""The pure, jitted steps: `train_step(state, batch)` and `eval_step(variables, batch)`.

A train step whose loss or gradient is not finite leaves the state unchanged and reports
`skipped = 1` (the loop decides what to do). The eval step runs the model alone, in inference
mode (BatchNorm's running averages), on its variables: the train state's entry 0 during
training, or what `inference.load_model` restores.
"""

import json
from collections.abc import Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx

from panojax import losses, metrics
from panojax.models import layers, panodepth
from panojax.training.state import in_group


def loss_kwargs(config: ml_collections.ConfigDict) -> dict:
  lc = config.loss
  return dict(
    coarse_weight=lc.coarse_weight,
    stereo_weight=lc.stereo_weight,
    level_weights=tuple(lc.level_weights),
    intermediate_weights=tuple(lc.intermediate_weights),
  )


def _finite(tree):
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def make_train_step(
  graphdef: nnx.GraphDef, config: ml_collections.ConfigDict, *, coarse_only: bool = False
) -> Callable:
  """The pure step `(state, batch) -> (state, metrics)`, jitted with the state donated.

  With `coarse_only` (the paper's first stage) the stereo group's optimizer state stays as it
  was: its Adam moments, bias-correction count and learning-rate schedule start when the
  second stage does. (Advancing them on zero gradients would leave Adam's second moment
  bias-corrected for thousands of steps it never saw, and the stereo net's first updates
  up to ~30x too large.)"""
  d_min, d_max = config.model.d_min, config.model.d_max
  kwargs = loss_kwargs(config)
  # A refinement's own loss term: past the first stage only (its depth is the coarse one there).
  refined = panodepth.MODES[config.model.mode].refined and not coarse_only

  def train_step(state, batch):
    # The arrays before the update, to fall back on when the step is not finite (the merged
    # modules share their Variables with `state`, so it is updated in place below).
    old = jax.tree.leaves(state)
    model, optimizer = nnx.merge(graphdef, state)

    def loss_fn(model):
      out = model(batch["rgb"], batch.get("views"), coarse_only=coarse_only)
      valid = metrics.valid_depth(batch["depth"], d_min, d_max, batch.get("mask"))
      return losses.total_loss(out, batch["depth"], valid, refined=refined, **kwargs)

    (loss, terms), grads = nnx.value_and_grad(loss_fn, has_aux=True)(model)
    grad_norm = optax.tree.norm(grads)
    optimizer.update(model, grads)
    new_state = nnx.state((model, optimizer))
    ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & _finite(new_state)
    if coarse_only:
      new_state = jax.tree_util.tree_map_with_path(
        lambda p, new, prev: prev if in_group(p, "stereo") else new,
        new_state,
        jax.tree.unflatten(jax.tree.structure(new_state), old),
      )
    leaves, treedef = jax.tree.flatten(new_state)
    # A conditional, not a per-leaf select: XLA fused selects into their producers and the
    # compile time exploded (minutes) on CPU.
    leaves = jax.lax.cond(ok, lambda: leaves, lambda: old)
    new_state = jax.tree.unflatten(treedef, leaves)
    return new_state, {
      "loss": loss,
      "grad_norm": grad_norm,
      "skipped": (~ok).astype(jnp.int32),
      **terms,
    }

  return jax.jit(
    train_step,
    donate_argnums=0,
    compiler_options=layers.remat_compiler_options(
      config.model.get("remat", "none"), jax.default_backend()
    ),
  )


def make_eval_step(model_graphdef: nnx.GraphDef, config: ml_collections.ConfigDict) -> Callable:
  """`(variables, batch) -> (outputs, per-image metrics)`, the model in inference mode.

  `model_graphdef` is the model's alone (`nnx.split(model)`), `variables` its state."""
  ev = config.eval
  has = panodepth.MODES[config.model.mode]

  def eval_step(variables, batch):
    model = nnx.view(nnx.merge(model_graphdef, variables), use_running_average=True)
    out = model(batch["rgb"], batch.get("views"))
    per_image = {}
    keys = ["depth"] + (["coarse"] if has.coarse and has.refined else [])
    for key in keys:
      for protocol in metrics.PROTOCOLS:
        m = metrics.batch_metrics(
          out[key],
          batch["depth"],
          batch.get("mask"),
          d_min=ev.d_min,
          d_max=ev.d_max,
          protocol=protocol,
        )
        prefix = "" if key == "depth" else "coarse/"
        per_image.update({f"{prefix}{protocol}/{k}": v for k, v in m.items()})
    keep = {k: out[k] for k in ("depth", "coarse", "synth", "synth_masks") if k in out}
    return keep, per_image

  return jax.jit(eval_step)


_CACHE = {}  # what the steps compile from (JSON) -> the jitted step
_CACHE_KEPT = 12


def _json_value(x):
  """A config value JSON cannot write: arrays in full (numpy's repr elides long ones)."""
  return np.asarray(x).tolist() if hasattr(x, "__array__") else repr(x)


def _cached(kind, fields, make):
  """`make()` once per (kind, fields) in this process: a repeated `train` call (a notebook, a
  resume, an evaluation after training) neither traces its steps nor looks them up in the
  compilation cache again. The last few are kept."""
  key = json.dumps({"kind": kind, **fields}, sort_keys=True, default=_json_value)
  if key not in _CACHE:
    while len(_CACHE) >= _CACHE_KEPT:
      del _CACHE[next(iter(_CACHE))]
    _CACHE[key] = make()
  return _CACHE[key]


def train_steps(graphdef: nnx.GraphDef, config: ml_collections.ConfigDict) -> dict[bool, Callable]:
  """{coarse_only: train_step} for `config` (`graphdef` from its `create_state`), shared by
  every call in this process with the same model, optimizer and loss."""
  fields = {
    "model": config.model.to_dict(),
    "optim": config.optim.to_dict(),
    "loss": config.loss.to_dict(),
  }
  return _cached(
    "train",
    fields,
    lambda: {only: make_train_step(graphdef, config, coarse_only=only) for only in (False, True)},
  )


def eval_step(model_graphdef: nnx.GraphDef, config: ml_collections.ConfigDict) -> Callable:
  """`make_eval_step`, shared by every call in this process with the same model and
  evaluation depth range."""
  fields = {"model": config.model.to_dict(), "range": [config.eval.d_min, config.eval.d_max]}
  return _cached("eval", fields, lambda: make_eval_step(model_graphdef, config))
