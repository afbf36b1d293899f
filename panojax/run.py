"""A finished (or running) training workdir: its config and its checkpoints."""

import json
import pathlib

import ml_collections
import numpy as np

from panojax import checkpoint, train


def find_workdir(path):
  """The workdir holding config.json, given it or its checkpoints/ folder."""
  path = pathlib.Path(path)
  for cand in (path, path.parent):
    if (cand / "config.json").is_file() and (cand / "checkpoints").is_dir():
      return cand
  raise FileNotFoundError(f"{path}: not a panojax workdir (expected config.json and "
                          "checkpoints/ from bin/train.py)")


def load_config(workdir):
  return ml_collections.ConfigDict(json.loads((pathlib.Path(workdir) / "config.json").read_text()))


def _step_choice(step):
  """None or "latest" -> None; "best" -> "best"; an int or its digits -> the int."""
  if step is None or step == "latest":
    return None
  if step == "best":
    return step
  if isinstance(step, (int, np.integer)) or (isinstance(step, str) and step.isdigit()):
    return int(step)
  raise ValueError(f"step: expected 'latest', 'best' or a step number, got {step!r}")


def load_state(path, step=None):
  """(config, graphdef, state, step) of a workdir's checkpoint.

  step: None or "latest", "best" (best validation AbsRel; the latest when none was recorded), or
  a step number (an int, or its digits as a string, as a command line gives it).
  """
  step = _step_choice(step)
  workdir = find_workdir(path)
  config = load_config(workdir)
  ck = checkpoint.Checkpoints(workdir / "checkpoints", save_every=1)
  try:
    steps = ck.steps()
    if not steps:
      raise FileNotFoundError(f"{workdir / 'checkpoints'}: no checkpoints")
    if step is None:
      step = ck.latest_step()
    elif step == "best":
      step = ck.best_step() or ck.latest_step()
    elif int(step) not in steps:
      raise ValueError(f"step: {step} is not among the checkpoints {sorted(steps)}")
    graphdef, _ = train.create_state(config)
    state, _ = ck.restore(int(step), train.abstract_state(config))
  finally:
    ck.close()
  return config, graphdef, state, int(step)
