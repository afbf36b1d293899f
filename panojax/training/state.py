"""The train state: one pytree, `nnx.state((model, optimizer))`, and the optimizer.

Entry 0 of the state is the model's variables, entry 1 the optimizer's; the checkpoints keep
them as two items, so the model restores alone.
"""

import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import nnx

from panojax import workdir as wd
from panojax.models import panodepth


def param_group(module_key: Any) -> str:
  """The optimizer group of a parameter under the model's submodule `module_key`: 'coarse'
  for the first-stage network, 'stereo' for everything else."""
  return "coarse" if getattr(module_key, "key", None) == "coarse" else "stereo"


def param_labels(params: nnx.State) -> nnx.State:
  return jax.tree_util.tree_map_with_path(lambda path, _: param_group(path[0]), params)


def in_group(path: tuple, group: str) -> bool:
  """Whether a state leaf's path lies in optimizer parameter group `group` (the optax
  partition's `inner_states[group]`)."""
  keys = [getattr(k, "key", None) for k in path]
  return any(a == "inner_states" and b == group for a, b in zip(keys[:-1], keys[1:], strict=True))


def make_optimizer(optim: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """Adam (beta 0.9/0.999) with two parameter groups, each halved every `decay_every` steps."""

  def adam(lr):
    schedule = optax.exponential_decay(
      lr, transition_steps=optim.decay_every, decay_rate=0.5, staircase=True
    )
    return optax.adam(schedule, b1=0.9, b2=0.999)

  tx = optax.partition(
    {"coarse": adam(optim.lr_coarse), "stereo": adam(optim.lr_stereo)}, param_labels
  )
  if optim.clip_norm:
    tx = optax.chain(optax.clip_by_global_norm(optim.clip_norm), tx)
  return tx


def learning_rates(
  optim: ml_collections.ConfigDict, step: int, coarse_steps: int = 0
) -> dict[str, float]:
  """{"coarse": lr, "stereo": lr} of the update at step `step` (0-based): each group's schedule
  counts its own updates, and the stereo group is not updated in the first `coarse_steps`."""
  stereo_updates = max(step - coarse_steps, 0)
  return {
    "coarse": optim.lr_coarse * 0.5 ** (step // optim.decay_every),
    "stereo": optim.lr_stereo * 0.5 ** (stereo_updates // optim.decay_every),
  }


def create_state(config: ml_collections.ConfigDict) -> tuple[nnx.GraphDef, nnx.State]:
  """(graphdef, state) of the model and its optimizer."""
  model = panodepth.PanoDepth.from_config(config.model, rngs=nnx.Rngs(config.seed))
  optimizer = nnx.Optimizer(model, make_optimizer(config.optim), wrt=nnx.Param)
  return nnx.split((model, optimizer))


def abstract_state(config: ml_collections.ConfigDict) -> nnx.State:
  return nnx.eval_shape(lambda: create_state(config)[1])


def abstract_batch(
  config: ml_collections.ConfigDict, sharding: jax.sharding.Sharding | None = None
) -> dict:
  """The train step's batch as ShapeDtypeStructs (config.train.batch_size at data.height), for
  lowering it without data: rgb (uint8, as the pipeline gives it), depth and mask."""
  b, h = config.train.batch_size, config.data.height
  spec = lambda *shape, dtype=jnp.float32: jax.ShapeDtypeStruct(
    (b, h, 2 * h) + shape, dtype, sharding=sharding
  )
  return {"rgb": spec(3, dtype=jnp.uint8), "depth": spec(), "mask": spec(dtype=jnp.bool_)}


def warm_start(state: nnx.State, source: nnx.State) -> tuple[nnx.State, int, int]:
  """`state` with the model's variables (parameters, BatchNorm statistics) that `source`, another
  run's train state, has at the same path and shape copied from it, and the optimizer state of
  each parameter group whose parameters were copied: e.g. a two-stage model starting from a
  coarse-only run's CoordNet and its Adam state. Groups with nothing copied (the stereo net
  here) keep their fresh optimizer state, so their schedule and bias correction start at zero;
  so does the optimizer's own step. Returns (state, copied, total) array counts."""
  src = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(source)[0]}
  flat, treedef = jax.tree_util.tree_flatten_with_path(state)

  def matching(path, leaf):  # the source's array for this leaf, or None
    other = src.get(jax.tree_util.keystr(path))
    ok = other is not None and other.shape == leaf.shape and other.dtype == leaf.dtype
    return other if ok else None

  def model_variable(path):  # [0][module]...value: a Variable, not a plain attribute
    return getattr(path[0], "key", None) == 0 and getattr(path[-1], "name", None) == "value"

  found = [(path, leaf, matching(path, leaf)) for path, leaf in flat]
  groups = {
    param_group(path[1]) for path, _, other in found if other is not None and model_variable(path)
  }
  leaves, copied = [], 0
  for path, leaf, other in found:
    take = other is not None and (model_variable(path) or any(in_group(path, g) for g in groups))
    leaves.append(other if take else leaf)
    copied += take
  if not copied:
    raise ValueError(
      "init_from: the source checkpoint shares no parameter (same path and shape) with this model"
    )
  return jax.tree_util.tree_unflatten(treedef, leaves), copied, len(leaves)


def warm_start_source(path: str | pathlib.Path) -> tuple[nnx.State, int]:
  """(train-state-shaped source for `warm_start`, its step) of a `train.init_from` entry: a
  workdir's latest train state, or a model file's variables alone (then every optimizer
  state starts fresh: e.g. a run continued from a packaged model whose workdir is gone)."""
  from panojax import inference, model_file

  path = pathlib.Path(path)
  if path.suffix == model_file.SUFFIX:
    _, _, variables, step, _ = model_file.read(path, inference.abstract_model)
    return nnx.State({0: variables}), step
  _, _, source, step = load_state(path)
  return source, step


def load_state(
  path: str | pathlib.Path, step: int | str | None = None
) -> tuple[ml_collections.ConfigDict, nnx.GraphDef, nnx.State, int]:
  """(config, graphdef, state, step): a workdir's whole train state at a checkpoint (`step` as
  `checkpoint.Checkpoints.choose` takes it). A predictor needs the model only:
  `inference.load_model`."""
  with wd.open_run(path, step) as (config, ck, step):
    graphdef, _ = create_state(config)
    state, _ = ck.restore(step, abstract_state(config))
  return config, graphdef, state, int(step)
