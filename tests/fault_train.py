"""Run as a script: `panojax-train` on the tiny config with one fault injected at a named point.

  python tests/fault_train.py WORKDIR POINT FAULT [--config.FIELD=VALUE ...]

POINT: start-up (the data and workdir are set up), restore (a resume reads its checkpoint),
open_log (metrics.jsonl opened), step (the 3rd step dispatched), evaluation (the first one
starts), save (the first checkpoint save started: an asynchronous write in flight), close
(the run's checkpoints are closed after the loop), stop-wait (a signal's stop waits for its
save). FAULT: sigterm (a SIGTERM to this process,
which goes on), kill9 (SIGKILL), enospc (an OSError "No space left on device" raised there),
pause (waits until WORKDIR.release exists), none. Exits with panojax-train's status.
"""

import errno
import functools
import os
import pathlib
import signal
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from panojax import checkpoint  # noqa: E402
from panojax import workdir as wd  # noqa: E402
from panojax.cli import train as cli_train  # noqa: E402
from panojax.training import loop  # noqa: E402


def inject(fault, workdir):
  if fault == "sigterm":
    os.kill(os.getpid(), signal.SIGTERM)
  elif fault == "kill9":
    os.kill(os.getpid(), signal.SIGKILL)
  elif fault == "enospc":
    raise OSError(errno.ENOSPC, "No space left on device (injected)")
  elif fault == "pause":
    release = pathlib.Path(str(workdir) + ".release")
    while not release.exists():
      time.sleep(0.1)


def at(owner, name, fault, workdir, *, before=False, nth=1):
  """Wraps owner.name so that its `nth` call injects `fault` (before or after the call)."""
  original = getattr(owner, name)
  calls = [0]

  @functools.wraps(original)
  def wrapped(*args, **kwargs):
    calls[0] += 1
    hit = calls[0] == nth
    if hit and before:
      inject(fault, workdir)
    out = original(*args, **kwargs)
    if hit and not before:
      inject(fault, workdir)
    return out

  setattr(owner, name, wrapped)


def main():
  workdir, point, fault, *overrides = sys.argv[1:]
  places = {
    "start-up": (loop, "_train_data", {}),
    "restore": (checkpoint.Checkpoints, "restore", {"before": True}),
    "open_log": (wd, "open_log", {}),
    "step": (loop.StepMetrics, "add", {"nth": 3}),
    "evaluation": (loop, "_evaluate", {"before": True}),
    "save": (checkpoint.Checkpoints, "save", {}),
    "close": (checkpoint.Checkpoints, "close", {"before": True}),
    # A fresh run's first wait for a save: the one a signal's stop makes.
    "stop-wait": (checkpoint.Checkpoints, "wait", {"before": True}),
  }
  if fault != "none":
    owner, name, kwargs = places[point]
    at(owner, name, fault, workdir, **kwargs)
  args = ["--config", "tiny", "--workdir", workdir, "--no-progress", *overrides]
  sys.exit(cli_train.main(args))


if __name__ == "__main__":
  main()
