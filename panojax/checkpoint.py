"""orbax checkpoints of the training state and the input iterator, with best-by-metric.

A checkpoint holds the whole train state (model + optimizer + step, one pytree) and the grain
iterator's state (JSON), so a resumed run continues exactly. "Best" is by validation AbsRel;
`best_fn` makes orbax persist each checkpoint's metrics, so "best" survives a restart. Saves
are asynchronous; `close()` waits for them.
"""

import pathlib

import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
  """A checkpoint that exists but cannot be restored (corrupt, partial or incompatible)."""


class Checkpoints:
  def __init__(self, directory, *, save_every, keep_latest=2, keep_best=3, metric="abs_rel",
               async_save=True):
    self.directory = pathlib.Path(directory).absolute()
    self.metric = metric
    cm = ocp.checkpoint_managers
    policies = [cm.LatestN(keep_latest)]
    if keep_best:
      policies.append(cm.BestN(get_metric_fn=lambda m: m[metric], reverse=True, n=keep_best))
    options = ocp.CheckpointManagerOptions(
        save_decision_policy=cm.FixedIntervalPolicy(save_every),
        preservation_policy=cm.AnyPreservationPolicy(policies),
        best_fn=lambda m: m[metric], best_mode="min",
        enable_async_checkpointing=async_save, create=True)
    self.manager = ocp.CheckpointManager(self.directory, options=options,
                                         item_names=("state", "data"))

  def steps(self):
    return list(self.manager.all_steps())

  def latest_step(self):
    return self.manager.latest_step()

  def best_step(self):
    return self.manager.best_step()

  def save(self, step, state, data_state, *, metrics=None, force=False):
    """Saves if the interval policy (or `force`) says so; returns whether it saved."""
    args = ocp.args.Composite(state=ocp.args.StandardSave(state),
                              data=ocp.args.JsonSave(data_state))
    return self.manager.save(step, args=args, metrics=metrics, force=force)

  def restore(self, step, abstract_state):
    """(state, data_state) of `step`, restored onto the structure of `abstract_state`."""
    self.manager.wait_until_finished()
    path = self.directory / str(step)
    try:
      out = self.manager.restore(step, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(abstract_state), data=ocp.args.JsonRestore()))
    except Exception as e:  # noqa: BLE001 - orbax raises many types; all mean "unusable"
      others = [s for s in self.steps() if s != step]
      raise CheckpointError(
          f"checkpoint at step {step} ({path}) cannot be restored: {type(e).__name__}: "
          f"{str(e)[:300]}. Other checkpoints: {others or 'none'}. Delete the broken "
          f"folder to resume from an earlier one, or use a new workdir.") from e
    return out["state"], out["data"]

  def wait(self):
    self.manager.wait_until_finished()

  def close(self):
    self.manager.wait_until_finished()
    self.manager.close()
