"""orbax checkpoints of a training run (its workdir's checkpoints/ folder, `panojax.workdir`).

A checkpoint holds the train state, `nnx.state((model, optimizer))`, as two items, "model"
(the model's variables: parameters and BatchNorm statistics) and "optimizer", so that a
predictor restores the model alone; and the grain iterator's state ("data", JSON), so that a
resumed run continues exactly. "Best" is by validation AbsRel; `best_fn` makes orbax persist
each checkpoint's metrics, so "best" survives a restart. Saves are asynchronous; `close()`
waits for them. A save that fails (a full disk) surfaces at the next save, `wait` or `close` as a
`CheckpointError` naming the last complete checkpoint: orbax writes each one into a temporary
folder and renames it when complete, so the earlier ones stay restorable.

Each state item is saved packed (`panojax.packing`): one flat array per dtype, and the item
"layout" (JSON). Restoring checks the layout against the model's and names the first leaf that
differs. The state is replicated (data parallelism), so every process holds all of it.
"""

import contextlib
import json
import pathlib
import shutil
import threading
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from panojax import packing

PARTS = ("model", "optimizer")  # the train state's top-level entries 0 and 1, in order
_TMP_SUFFIX = ".orbax-checkpoint-tmp"  # a save in progress, renamed to its step when complete
_WRITE_TIMEOUT_S = 1200  # orbax's own limit on a save (AsyncOptions.timeout_secs)


class CheckpointError(RuntimeError):
  """A checkpoint that exists but cannot be restored (corrupt, partial or incompatible)."""


def _differences(saved: dict, now: dict, prefix: str = "") -> list[tuple[str, Any, Any]]:
  """(dotted key, saved, now) of each setting `saved` holds that `now` sets otherwise: a
  field added to panojax since the checkpoint was saved is not a difference."""
  out = []
  for k, v in saved.items():
    w = now.get(k)
    if isinstance(v, dict) and isinstance(w, dict):
      out += _differences(v, w, f"{prefix}{k}.")
    elif v != w:
      out.append((f"{prefix}{k}", v, w))
  return out


def step_choice(step: int | str | None) -> int | str | None:
  """None or "latest" -> None; "best" -> "best"; an int or its digits -> the int."""
  if step is None or step == "latest":
    return None
  if step == "best":
    return step
  if isinstance(step, (int, np.integer)) or (isinstance(step, str) and step.isdigit()):
    return int(step)
  raise ValueError(f"step: expected 'latest', 'best' or a step number, got {step!r}")


def saved_steps(directory: str | pathlib.Path) -> list[int]:
  """The sorted steps of the complete checkpoints in `directory` ([] if it does not exist).

  Read from the folder names (orbax renames a save's temporary folder to its step when it is
  complete), not through an orbax manager: opening one runs a collective, and the processes
  of a multi-process run, racing process 0's creation of the folder, would not all open one.
  One listing for panojax and orbax: a step folder is named by its step's digits as orbax
  writes them ("6", never "0006"), and any other folder but a save in progress is refused by
  name (a CheckpointError), since orbax would not see it as a step while panojax did.
  """
  directory = pathlib.Path(directory)
  if not directory.is_dir():
    return []
  steps = []
  for p in directory.iterdir():
    if not p.is_dir() or _TMP_SUFFIX in p.name:
      continue
    if not (p.name.isdigit() and str(int(p.name)) == p.name):
      raise CheckpointError(
        f"{p}: not a checkpoint folder (steps are named 2, 4, ...; orbax would not read this "
        "one): move it out of the checkpoints folder"
      )
    steps.append(int(p.name))
  return sorted(steps)


class Checkpoints:
  """A run's checkpoint folder. `writer=True` (the training loop) also removes the temporary
  folders of saves that never completed (a killed run's, a full disk's); a reader leaves them,
  as they may belong to a run still writing."""

  def __init__(
    self,
    directory: str | pathlib.Path,
    *,
    save_every: int,
    keep_latest: int = 2,
    keep_best: int = 3,
    metric: str = "abs_rel",
    async_save: bool = True,
    writer: bool = False,
    model_config: dict | None = None,
  ):
    self.directory = pathlib.Path(directory).absolute()
    self.metric = metric
    # Saved into each checkpoint, and compared with the checkpoint's on restore.
    self.model_config = None if model_config is None else json.loads(json.dumps(model_config))
    saved_steps(self.directory)  # an odd folder is refused before orbax lists it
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

  def steps(self) -> list[int]:
    return list(self.manager.all_steps())

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def best_step(self) -> int | None:
    return self.manager.best_step()

  def choose(self, step: int | str | None = None) -> int:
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

  def should_save(self, step: int, *, force: bool = False) -> bool:
    """Whether `save(step, ..., force=force)` would write a checkpoint."""
    return force or self.manager.should_save(step)

  def save(
    self,
    step: int,
    state: Any,
    data_state: Any,
    *,
    metrics: dict | None = None,
    force: bool = False,
  ) -> bool:
    """Saves the train state `state` (entries 0: model, 1: optimizer) if the interval policy
    (or `force`) says so; returns whether it saved."""
    if not self.should_save(step, force=force):
      return False
    packed = {name: packing.pack(state[i]) for i, name in enumerate(PARTS)}
    args = ocp.args.Composite(
      data=ocp.args.JsonSave(data_state),
      layout=ocp.args.JsonSave(
        {name: layout for name, (_, layout) in packed.items()}
        | ({} if self.model_config is None else {"model_config": self.model_config})
      ),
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
      saved = out["layout"].get("model_config")
      restored = [
        packing.unpack(out[name], out["layout"][name], a)
        for name, a in zip(parts, abstract, strict=True)
      ]
    except Exception as e:  # noqa: BLE001 - orbax raises many types; all mean "unusable"
      others = [s for s in self.steps() if s != step]
      raise CheckpointError(
        f"checkpoint at step {step} ({path}) cannot be restored: {type(e).__name__}: "
        f"{str(e)[:300]}. Other checkpoints: {others or 'none'}. Delete the broken "
        f"folder to resume from an earlier one, or use a new workdir."
      ) from e
    differ = _differences(saved, self.model_config) if saved and self.model_config else []
    if differ:
      listed = "; ".join(f"model.{k}: {a!r} in the checkpoint, {b!r} now" for k, a, b in differ[:3])
      raise CheckpointError(
        f"checkpoint at step {step} ({path}) was trained with another model than the run's "
        f"config.json says ({listed}): the config was edited after training. Restore "
        "config.json's model settings, or export the checkpoint with the settings it has."
      )
    return restored, out["data"]

  def restore(self, step: int, abstract_state: Any) -> tuple[Any, Any]:
    """(state, data_state) of `step`, restored onto the structure of the train state
    `abstract_state` (arrays or ShapeDtypeStructs)."""
    parts, data = self._restore(step, PARTS, [abstract_state[i] for i in range(len(PARTS))])
    treedef = jax.tree.structure(abstract_state)
    return jax.tree.unflatten(treedef, [x for p in parts for x in jax.tree.leaves(p)]), data

  def restore_model(self, step: int, abstract_model_state: Any) -> Any:
    """The model's variables at `step` (no optimizer state is read), onto the structure of
    `abstract_model_state` (`nnx.state(model)` of an abstract model)."""
    return self._restore(step, ("model",), [abstract_model_state])[0][0]

  def wait(self) -> None:
    with self._saving():
      self.manager.wait_until_finished()

  def close(self) -> None:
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
