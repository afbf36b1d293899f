"""Stopping a run cleanly on SIGTERM (SLURM preemption, `scancel`, spot VMs, TPU maintenance)
and SIGINT (Ctrl-C, a notebook's interrupt).

The sequence (`training.train`): the first signal only sets a flag. The loop finishes the
step in flight (and an evaluation or save that step was doing), saves a checkpoint of that
exact state (model, optimizer, data-iterator position, step), waits for the save to be on
disk, then raises `Preempted`. `panojax-train` prints one line and exits with `EXIT_PREEMPTED`,
so job scripts can requeue; a notebook sees a KeyboardInterrupt. A second signal while the
run is saving exits at once (status `EXIT_PREEMPTED` too): orbax writes a checkpoint into a
temporary folder and renames it when complete, so what is on disk is that checkpoint, whole,
or the previous one.

With several processes a local flag would stop each host at a different step. There the
stop goes through JAX's preemption service instead (`jax.distributed.initialize` installs its
SIGTERM handler, which this module leaves in place): every process calls
`multihost_utils.reached_preemption_sync_point(step)` after each step, and all of them see
True at the same step. SIGINT on one host is turned into a SIGTERM of that process, which the
service spreads to the others.
"""

import os
import signal
import threading
from collections.abc import Callable, Sequence

import jax
from jax.experimental import multihost_utils

EXIT_PREEMPTED = 75  # EX_TEMPFAIL (sysexits.h): interrupted, resume to continue


class Preempted(KeyboardInterrupt):
  """The run stopped on a signal after saving `step` (None: the save was not waited for)."""

  def __init__(self, signum: int, step: int | None, directory: str | os.PathLike):
    self.signum, self.step, self.directory = signum, step, directory
    name = signal.Signals(signum).name
    saved = (
      f"saved a checkpoint at step {step}"
      if step is not None
      else "did not finish saving in time; the previous checkpoint stands"
    )
    super().__init__(f"{name}: {saved} in {directory}; run the same command again to resume")


def _say(line: str) -> None:
  try:
    os.write(2, (line + "\n").encode())
  except OSError:  # a closed or full stderr: the exit status still says it
    pass


def _distributed():
  return jax.process_count() > 1


class StopSignals:
  """Turns SIGTERM and SIGINT into a request the loop reads with `requested(step)`.

  Used as a context manager around the loop; outside the main thread (where Python cannot
  install handlers) it installs nothing, and a signal acts as Python's default would.
  """

  def __init__(self, signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT)):
    self.signals = tuple(signals)
    self.signum = None  # the first signal received
    self.stopping = False  # set once the loop has started its final save
    self._previous = {}

  def _handle(self, signum, frame):
    # Only a flag and os.write: the signal may have interrupted a write to stderr (tqdm's),
    # where a print would raise "reentrant call".
    del frame
    name = signal.Signals(signum).name
    if self.stopping:
      _say(
        f"{name} again while saving: exiting now; the checkpoint on disk is the one being "
        "saved, whole, or the previous one"
      )
      os._exit(EXIT_PREEMPTED)
    if self.signum is None:
      self.signum = signum
      _say(f"{name}: finishing the step in flight, then saving (a second signal exits at once)")

  def _handle_distributed_sigint(self, signum, frame):
    del frame
    if self.signum is None:
      self.signum = signum
    os.kill(os.getpid(), signal.SIGTERM)  # to JAX's handler: every process stops together

  def __enter__(self):
    if threading.current_thread() is not threading.main_thread():
      return self
    for s in self.signals:
      if _distributed() and s == signal.SIGTERM:
        continue  # JAX's preemption notice handles it
      handler = (
        self._handle_distributed_sigint if _distributed() and s == signal.SIGINT else self._handle
      )
      self._previous[s] = signal.signal(s, handler)
    return self

  def __exit__(self, *exc):
    for s, handler in self._previous.items():
      signal.signal(s, handler)
    self._previous.clear()
    return False

  def requested(self, step: int) -> bool:
    """Whether the run should stop after `step` (every process gets the same answer)."""
    if _distributed():
      if multihost_utils.reached_preemption_sync_point(step):
        self.signum = self.signum or signal.SIGTERM
        return True
      return False
    return self.signum is not None


def wait_with_timeout(wait: Callable[[], None], timeout: float | None) -> bool:
  """Calls `wait()`; returns whether it finished within `timeout` seconds (None: no limit).
  Past the limit the wait is abandoned (it goes on in a daemon thread until the exit)."""
  if timeout is None:
    wait()
    return True
  done, error = threading.Event(), []

  def run():
    try:
      wait()
    except BaseException as e:  # noqa: BLE001 - re-raised in the caller
      error.append(e)
    finally:
      done.set()

  threading.Thread(target=run, daemon=True, name="panojax-save-wait").start()
  finished = done.wait(timeout)
  if error:
    raise error[0]
  return finished
