"""orbax checkpoints of a training run, and the workdir that holds them.

A checkpoint holds the train state, `nnx.state((model, optimizer))`, as two items, "model"
(the model's variables: parameters and BatchNorm statistics) and "optimizer", so that a
predictor restores the model alone; and the grain iterator's state ("data", JSON), so that a
resumed run continues exactly. "Best" is by validation AbsRel; `best_fn` makes orbax persist
each checkpoint's metrics, so "best" survives a restart. Saves are asynchronous; `close()`
waits for them. A save that fails (a full disk) surfaces at the next save, `wait` or `close` as a
`CheckpointError` naming the last complete checkpoint: orbax writes each one into a temporary
folder and renames it when complete, so the earlier ones stay restorable.

Each state item is saved packed: one flat array per dtype and, in the item "layout" (JSON),
each leaf's path, shape and dtype in order: orbax and tensorstore pay a fixed cost per array
they write, whatever its size, and the paper model's state has some 1800 arrays
(`bin/bench.py --suite training` times both forms). Restoring checks the layout against the
model's and names the first leaf that differs. The state is replicated (data parallelism), so
every process holds all of it.

A workdir (`bin/train.py`'s output) is config.json + checkpoints/ + the run's logs.
"""

import contextlib
import json
import math
import pathlib
import shutil
import threading

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

PARTS = ("model", "optimizer")  # the train state's top-level entries 0 and 1, in order
_TMP_SUFFIX = ".orbax-checkpoint-tmp"  # a save in progress, renamed to its step when complete
_WRITE_TIMEOUT_S = 1200  # orbax's own limit on a save (AsyncOptions.timeout_secs)


class CheckpointError(RuntimeError):
  """A checkpoint that exists but cannot be restored (corrupt, partial or incompatible)."""


def pack(state):
  """({dtype name: 1-D numpy array}, layout) of a pytree of arrays: the leaves in tree order,
  flattened and concatenated per dtype (dtypes with no values left out); layout lists
  [path, shape, dtype name] per leaf."""
  flat = jax.tree_util.tree_flatten_with_path(state)[0]
  local = []
  for path, leaf in flat:
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
      raise TypeError(
        f"checkpoint: {jax.tree_util.keystr(path)} is a typed PRNG key array; "
        "store its jax.random.key_data instead"
      )
    if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
      if not leaf.is_fully_replicated:
        raise ValueError(
          f"checkpoint: {jax.tree_util.keystr(path)} is sharded across "
          "processes; the train state is expected replicated"
        )
      leaf = leaf.addressable_data(0)  # this process's copy
    local.append(leaf)
  groups, layout = {}, []
  for (path, _), value in zip(flat, jax.device_get(local), strict=True):
    value = np.asarray(value)
    groups.setdefault(value.dtype.name, []).append(value.ravel())
    layout.append([jax.tree_util.keystr(path), list(value.shape), value.dtype.name])
  packed = {k: np.concatenate(v) for k, v in groups.items()}
  return {k: v for k, v in packed.items() if v.size}, layout  # orbax refuses empty arrays


def unpack(packed, layout, abstract_state):
  """The pytree of `abstract_state` (arrays or ShapeDtypeStructs) from `pack`'s output; raises
  ValueError naming the first leaf whose path, shape or dtype differs from the layout's."""
  packed = {k: np.asarray(v) for k, v in packed.items()}
  flat, treedef = jax.tree_util.tree_flatten_with_path(abstract_state)
  want = [[jax.tree_util.keystr(p), list(x.shape), np.dtype(x.dtype).name] for p, x in flat]
  for i, (w, have) in enumerate(zip(want, layout, strict=False)):
    if list(have) != w:
      raise ValueError(
        f"leaf {i}: the model has {w[0]} {tuple(w[1])} {w[2]}, the checkpoint "
        f"{have[0]} {tuple(have[1])} {have[2]}"
      )
  if len(want) != len(layout):
    raise ValueError(f"the model has {len(want)} state arrays, the checkpoint {len(layout)}")
  need = {}
  for _, shape, dtype in layout:
    need[dtype] = need.get(dtype, 0) + math.prod(shape)
  have = {k: int(np.size(v)) for k, v in packed.items()}
  if {k: n for k, n in need.items() if n} != {k: n for k, n in have.items() if n}:
    raise ValueError(f"the packed arrays hold {have} values, the layout {need}")
  offsets = dict.fromkeys(need, 0)
  values = []
  for _, shape, dtype in layout:
    start, n = offsets[dtype], math.prod(shape)
    flat_values = packed[dtype] if n else np.zeros((0,), dtype)
    values.append(flat_values[start : start + n].reshape(shape))
    offsets[dtype] = start + n
  shardings = [getattr(x, "sharding", None) for _, x in flat]
  leaves = [
    jax.device_put(v, s) if s is not None else jnp.asarray(v)
    for v, s in zip(values, shardings, strict=True)
  ]
  return jax.tree_util.tree_unflatten(treedef, leaves)


def find_workdir(path) -> pathlib.Path:
  """The workdir holding config.json, given it or its checkpoints/ folder."""
  path = pathlib.Path(path)
  for cand in (path, path.parent):
    if (cand / "config.json").is_file() and (cand / "checkpoints").is_dir():
      return cand
  raise FileNotFoundError(
    f"{path}: not a panojax workdir (expected config.json and checkpoints/ from bin/train.py)"
  )


def load_config(workdir) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(json.loads((pathlib.Path(workdir) / "config.json").read_text()))


def step_choice(step):
  """None or "latest" -> None; "best" -> "best"; an int or its digits -> the int."""
  if step is None or step == "latest":
    return None
  if step == "best":
    return step
  if isinstance(step, (int, np.integer)) or (isinstance(step, str) and step.isdigit()):
    return int(step)
  raise ValueError(f"step: expected 'latest', 'best' or a step number, got {step!r}")


@contextlib.contextmanager
def open_run(path, step=None):
  """Yields (config, Checkpoints, the chosen step) of a workdir (or its checkpoints/ folder);
  `step` as `Checkpoints.choose` takes it, checked before anything is read. The manager is
  closed after the block."""
  step = step_choice(step)
  workdir = find_workdir(path)
  config = load_config(workdir)
  ck = Checkpoints(workdir / "checkpoints", save_every=1)
  try:
    yield config, ck, ck.choose(step)
  finally:
    ck.close()


def saved_steps(directory):
  """The sorted steps of the complete checkpoints in `directory` ([] if it does not exist).

  Read from the folder names (orbax renames a save's temporary folder to its step when it is
  complete), not through an orbax manager: opening one runs a collective, and the processes
  of a multi-process run, racing process 0's creation of the folder, would not all open one.
  """
  directory = pathlib.Path(directory)
  if not directory.is_dir():
    return []
  return sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit() and p.is_dir())


class Checkpoints:
  """A run's checkpoint folder. `writer=True` (the training loop) also removes the temporary
  folders of saves that never completed (a killed run's, a full disk's); a reader leaves them,
  as they may belong to a run still writing."""

  def __init__(
    self,
    directory,
    *,
    save_every,
    keep_latest=2,
    keep_best=3,
    metric="abs_rel",
    async_save=True,
    writer=False,
  ):
    self.directory = pathlib.Path(directory).absolute()
    self.metric = metric
    if writer and jax.process_index() == 0:
      # orbax's own clean-up (cleanup_tmp_directories) ran a collective that processes of a
      # multi-process run did not match; the leftovers are plain folders, removed here.
      for tmp in self.directory.glob(f"*{_TMP_SUFFIX}*"):
        shutil.rmtree(tmp, ignore_errors=True)
    cm = ocp.checkpoint_managers
    # Exactly the `keep_latest` newest and the `keep_best` best of the evaluated ones: orbax's
    # BestN would otherwise keep every checkpoint that has no metrics.
    policies = [cm.LatestN(keep_latest)]
    if keep_best:
      policies.append(
        cm.BestN(
          get_metric_fn=lambda m: m[metric],
          reverse=True,
          n=keep_best,
          keep_checkpoints_without_metrics=False,
        )
      )
    options = ocp.CheckpointManagerOptions(
      save_decision_policy=cm.FixedIntervalPolicy(save_every),
      preservation_policy=cm.AnyPreservationPolicy(policies),
      best_fn=lambda m: m[metric],
      best_mode="min",
      enable_async_checkpointing=async_save,
      create=True,
    )
    self.manager = ocp.CheckpointManager(
      self.directory, options=options, item_names=(*PARTS, "data", "layout")
    )

  def steps(self):
    return list(self.manager.all_steps())

  def latest_step(self):
    return self.manager.latest_step()

  def best_step(self):
    return self.manager.best_step()

  def choose(self, step=None) -> int:
    """The step of `step_choice(step)`: the latest, the best (validation AbsRel; the latest when
    none was recorded) or a given one, which must exist."""
    step = step_choice(step)
    steps = self.steps()
    if not steps:
      raise FileNotFoundError(f"{self.directory}: no checkpoints")
    if step is None:
      return self.latest_step()
    if step == "best":
      return self.best_step() or self.latest_step()
    if step not in steps:
      raise ValueError(f"step: {step} is not among the checkpoints {sorted(steps)}")
    return step

  def should_save(self, step, *, force=False):
    """Whether `save(step, ..., force=force)` would write a checkpoint."""
    return force or self.manager.should_save(step)

  def save(self, step, state, data_state, *, metrics=None, force=False):
    """Saves the train state `state` (entries 0: model, 1: optimizer) if the interval policy
    (or `force`) says so; returns whether it saved."""
    if not self.should_save(step, force=force):
      return False
    packed = {name: pack(state[i]) for i, name in enumerate(PARTS)}
    args = ocp.args.Composite(
      data=ocp.args.JsonSave(data_state),
      layout=ocp.args.JsonSave({name: layout for name, (_, layout) in packed.items()}),
      **{name: ocp.args.StandardSave(arrays) for name, (arrays, _) in packed.items()},
    )
    with self._saving(step):
      return self.manager.save(step, args=args, metrics=metrics, force=force)

  @contextlib.contextmanager
  def _saving(self, step=None):
    """Turns a failed save (this one, or an earlier asynchronous one surfacing now) into a
    CheckpointError that says what is left on disk."""
    try:
      yield
    except Exception as e:  # noqa: BLE001 - a write fails with OSError or tensorstore's errors
      at = f" (at step {step} or an earlier asynchronous save)" if step is not None else ""
      raise CheckpointError(
        f"saving a checkpoint in {self.directory} failed{at}: {type(e).__name__}: "
        f"{str(e)[:300]}. The last complete checkpoint is step {self.latest_step()}; a run "
        "resumed after the cause is fixed (e.g. disk space freed) continues from it."
      ) from e

  def _restore(self, step, parts, abstract):
    self.wait()
    path = self.directory / str(step)
    try:
      out = self.manager.restore(
        step,
        args=ocp.args.Composite(
          layout=ocp.args.JsonRestore(),
          data=ocp.args.JsonRestore(),
          **{name: ocp.args.StandardRestore() for name in parts},
        ),
      )
      return [
        unpack(out[name], out["layout"][name], a) for name, a in zip(parts, abstract, strict=True)
      ], out["data"]
    except Exception as e:  # noqa: BLE001 - orbax raises many types; all mean "unusable"
      others = [s for s in self.steps() if s != step]
      raise CheckpointError(
        f"checkpoint at step {step} ({path}) cannot be restored: {type(e).__name__}: "
        f"{str(e)[:300]}. Other checkpoints: {others or 'none'}. Delete the broken "
        f"folder to resume from an earlier one, or use a new workdir."
      ) from e

  def restore(self, step, abstract_state):
    """(state, data_state) of `step`, restored onto the structure of the train state
    `abstract_state` (arrays or ShapeDtypeStructs)."""
    parts, data = self._restore(step, PARTS, [abstract_state[i] for i in range(len(PARTS))])
    treedef = jax.tree.structure(abstract_state)
    return jax.tree.unflatten(treedef, [x for p in parts for x in jax.tree.leaves(p)]), data

  def restore_model(self, step, abstract_model_state):
    """The model's variables at `step` (no optimizer state is read), onto the structure of
    `abstract_model_state` (`nnx.state(model)` of an abstract model)."""
    return self._restore(step, ("model",), [abstract_model_state])[0][0]

  def wait(self):
    with self._saving():
      self.manager.wait_until_finished()

  def close(self):
    """Waits for the saves in flight, then for the writes a failed save left running: orbax
    stops waiting at a save's first failed write, and the others would go on writing into its
    temporary folder after `close` returned."""
    try:
      self.wait()
    finally:
      self.manager.close()
      for thread in threading.enumerate():  # orbax's per-save writer threads
        if type(thread).__module__.startswith("orbax.") and not thread.daemon and thread.is_alive():
          thread.join(timeout=_WRITE_TIMEOUT_S)
