"""The pure, jitted steps: `train_step(state, batch)` and `eval_step(variables, batch)`.

A train step whose loss or gradient is not finite leaves the state unchanged and reports
`skipped = 1` (the loop decides what to do). The eval step runs the model alone, in inference
mode (BatchNorm's running averages), on its variables: the train state's entry 0 during
training, or what `inference.load_model` restores.
"""

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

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


def coarse_only_steps(config: ml_collections.ConfigDict) -> int:
  """How many first steps train the coarse network alone: `train.coarse_only_steps` for a
  staged mode (two_stage, refine), else 0."""
  return config.train.coarse_only_steps if panodepth.MODES[config.model.mode].staged else 0


def scored_outputs(mode: str) -> dict[str, str]:
  """{model output: its metrics' key prefix} of what an evaluation scores: the final depth,
  and the coarse depth where the mode refines one."""
  has = panodepth.MODES[mode]
  return {"depth": "", **({"coarse": "coarse/"} if has.coarse and has.refined else {})}


def _finite(tree):
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _freeze(x):
  """A hashable, comparable copy of a config value: dicts as sorted item tuples, lists and
  arrays as tuples."""
  if isinstance(x, dict):
    return tuple(sorted((k, _freeze(v)) for k, v in x.items()))
  if hasattr(x, "__array__"):
    x = np.asarray(x).tolist()
  if isinstance(x, (list, tuple)):
    return tuple(_freeze(v) for v in x)
  return x


@dataclasses.dataclass(frozen=True)
class StepSpec:
  """Everything a step reads, as jit's static argument: two specs that compare equal share one
  compiled step, so a field the step reads must be a compared field here. `key` is what the
  graphdef is built from (the model and optimizer settings); the graphdef itself is carried,
  not compared: graphdefs of equal settings differ only in the optimizer's function objects."""

  key: tuple
  mode: str
  d_min: float  # metres: the loss's valid range (train) or the metrics' (eval)
  d_max: float
  loss: tuple = ()  # `loss_kwargs` as sorted items (train)
  coarse_only: bool = False
  graphdef: nnx.GraphDef = dataclasses.field(default=None, compare=False, hash=False)


def _train_spec(graphdef, config, coarse_only):
  m = config.model
  return StepSpec(
    key=_freeze((m.to_dict(), config.optim.to_dict())),
    mode=m.mode,
    d_min=m.d_min,
    d_max=m.d_max,
    loss=_freeze(loss_kwargs(config)),
    coarse_only=bool(coarse_only),
    graphdef=graphdef,
  )


def _eval_spec(model_graphdef, config):
  m, ev = config.model, config.eval
  return StepSpec(
    key=_freeze(m.to_dict()), mode=m.mode, d_min=ev.d_min, d_max=ev.d_max, graphdef=model_graphdef
  )


def loss(model: nnx.Module, batch: dict, spec: StepSpec) -> tuple[jax.Array, dict[str, jax.Array]]:
  """(total loss, its terms) of `model` on `batch` (rgb, depth, optional mask and views) under
  `spec`'s loss settings: the function a train step differentiates."""
  # A refinement's own loss term: past the first stage only (its depth is the coarse one there).
  refined = panodepth.MODES[spec.mode].refined and not spec.coarse_only
  out = model(batch["rgb"], batch.get("views"), coarse_only=spec.coarse_only)
  valid = metrics.valid_depth(batch["depth"], spec.d_min, spec.d_max, batch.get("mask"))
  return losses.total_loss(out, batch["depth"], valid, refined=refined, **dict(spec.loss))


def _train_step(state, batch, spec):
  """One update of `state` on `batch` (see `make_train_step`)."""
  # The arrays before the update, to fall back on when the step is not finite (the merged
  # modules share their Variables with `state`, so it is updated in place below).
  old = jax.tree.leaves(state)
  model, optimizer = nnx.merge(spec.graphdef, state)
  (value, terms), grads = nnx.value_and_grad(functools.partial(loss, spec=spec), has_aux=True)(
    model, batch
  )
  grad_norm = optax.tree.norm(grads)
  optimizer.update(model, grads)
  new_state = nnx.state((model, optimizer))
  ok = jnp.isfinite(value) & jnp.isfinite(grad_norm) & _finite(new_state)
  if spec.coarse_only:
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
    "loss": value,
    "grad_norm": grad_norm,
    "skipped": (~ok).astype(jnp.int32),
    **terms,
  }


def _eval_step(variables, batch, spec):
  """(outputs, per-image metrics) of the model in inference mode (see `eval_step`)."""
  model = nnx.view(nnx.merge(spec.graphdef, variables), use_running_average=True)
  out = model(batch["rgb"], batch.get("views"))
  per_image = {}
  for key, prefix in scored_outputs(spec.mode).items():
    for protocol in metrics.PROTOCOLS:
      m = metrics.batch_metrics(
        out[key],
        batch["depth"],
        batch.get("mask"),
        d_min=spec.d_min,
        d_max=spec.d_max,
        protocol=protocol,
      )
      per_image.update({f"{prefix}{protocol}/{k}": v for k, v in m.items()})
  keep = {k: out[k] for k in ("depth", "coarse", "synth", "synth_masks") if k in out}
  return keep, per_image


def _compiler_options(config):
  return layers.remat_compiler_options(config.model.get("remat", "none"), jax.default_backend())


def make_train_step(
  graphdef: nnx.GraphDef, config: ml_collections.ConfigDict, *, coarse_only: bool = False
) -> Callable:
  """The pure step `(state, batch) -> (state, metrics)`, freshly jitted with the state donated.
  The training loop uses `train_steps`, which shares compiled steps; a fresh jit is for
  whoever must trace anew: under another kernel policy (the benchmarks), or to lower and
  inspect one compile (the memory tests).

  With `coarse_only` (the paper's first stage) the stereo group's optimizer state stays as it
  was: its Adam moments, bias-correction count and learning-rate schedule start when the
  second stage does. (Advancing them on zero gradients would leave Adam's second moment
  bias-corrected for thousands of steps it never saw, and the stereo net's first updates
  up to ~30x too large.)"""
  spec = _train_spec(graphdef, config, coarse_only)
  return jax.jit(
    functools.partial(_train_step, spec=spec),
    donate_argnums=0,
    compiler_options=_compiler_options(config),
  )


# The shared steps: module-level jits whose static `spec` keys jax's own cache, so runs with
# the same settings in one process (a notebook, a resume, the ablation rows, an evaluation
# after training) reuse the compiled step.
@functools.cache
def _shared_train_step(compiler_options: tuple) -> Callable:
  """The module-level jitted `_train_step` for one set of XLA compiler options (sorted items):
  jit takes them when it is made, and a rematerialised step on a CPU needs its own."""
  return jax.jit(
    _train_step,
    static_argnames="spec",
    donate_argnums=0,
    compiler_options=dict(compiler_options),
  )


_SHARED_EVAL = jax.jit(_eval_step, static_argnames="spec")


class TrainSteps(NamedTuple):
  """A run's two train steps: the whole model's, and the first stage's (`coarse_only`)."""

  full: Callable
  coarse_only: Callable


def train_steps(graphdef: nnx.GraphDef, config: ml_collections.ConfigDict) -> TrainSteps:
  """The train steps of `config` (`graphdef` from its `create_state`), compiled once per
  process for each distinct model, optimizer and loss."""
  jitted = _shared_train_step(tuple(sorted(_compiler_options(config).items())))
  step = lambda only: functools.partial(jitted, spec=_train_spec(graphdef, config, only))
  return TrainSteps(full=step(False), coarse_only=step(True))


def eval_step(model_graphdef: nnx.GraphDef, config: ml_collections.ConfigDict) -> Callable:
  """`(variables, batch) -> (outputs, per-image metrics)`, the model in inference mode,
  compiled once per process for each distinct model and evaluation depth range.
  `model_graphdef` is the model's alone (`nnx.split(model)`), `variables` its state."""
  return functools.partial(_SHARED_EVAL, spec=_eval_spec(model_graphdef, config))
