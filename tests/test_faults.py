"""Faults injected into `panojax-train` at named points (tests/fault_train.py): a signal, a
kill -9 or a full disk at start-up, restore, open_log, a step, an evaluation, an asynchronous
save and the final close. Each run's outcome is checked (exit status, message, checkpoints),
and after a resume the run equals an uninterrupted one: its final state bit for bit, and
metrics.jsonl record for record (the timing fields aside). Also: one owner per workdir, and a
history that a resume only ever cuts at a record's end."""

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from panojax import checkpoint
from panojax import workdir as wd
from tests import test_train

TIMING = ("steps_per_s", "seconds")


def fault_run(workdir, point="-", fault="none", *overrides, wait=True):
  cmd = [sys.executable, "tests/fault_train.py", str(workdir), point, fault, *overrides]
  if not wait:
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


def records(workdir):
  lines = (workdir / "metrics.jsonl").read_text().splitlines()
  return [{k: v for k, v in json.loads(line).items() if k not in TIMING} for line in lines]


def same_state(a, b):
  c = test_train.tiny(6)
  (pa, da), (pb, db) = test_train.final_params(a, c), test_train.final_params(b, c)
  assert da == db
  for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb), strict=True):
    np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
  workdir = tmp_path_factory.mktemp("faults") / "straight"
  out = fault_run(workdir)
  assert out.returncode == 0, out.stderr[-3000:]
  return workdir


def steps(workdir):
  return checkpoint.saved_steps(workdir / "checkpoints")


def resumed_equals(straight, workdir, finished=False):
  """The run resumed to its end equals `straight`; a `finished` one, resumed, is evaluated
  once more (one more record, equal to its last evaluation)."""
  out = fault_run(workdir)
  assert out.returncode == 0, out.stderr[-3000:]
  same_state(straight, workdir)
  want = records(straight)
  if finished:
    want.append([r for r in want if r["kind"] == "eval"][-1])
  assert records(workdir) == want


# (point, fault, exit status, a phrase of stderr, the checkpoints left)
CASES = [
  ("start-up", "sigterm", 75, "saved a checkpoint at step 1", [1]),
  ("step", "sigterm", 75, "saved a checkpoint at step 3", [2, 3]),
  ("evaluation", "sigterm", 75, "saved a checkpoint at step 3", [2, 3]),
  ("save", "sigterm", 75, "saved a checkpoint at step 2", [2]),
  ("close", "sigterm", 75, "saved a checkpoint at step 6", [2, 4, 6]),
  ("step", "kill9", -9, "", None),
  ("open_log", "enospc", 1, "No space left on device (injected)", []),
  ("save", "enospc", 1, "error: [Errno 28] No space left on device", None),
]


@pytest.mark.slow
@pytest.mark.parametrize("point,fault,status,said,left", CASES)
def test_a_fault_at_a_named_point_loses_nothing(
  straight, tmp_path, point, fault, status, said, left
):
  workdir = tmp_path / "run"
  out = fault_run(workdir, point, fault)
  assert out.returncode == status, out.stderr[-3000:]
  assert said.lower() in out.stderr.lower(), out.stderr[-3000:]
  assert "Traceback" not in out.stderr, out.stderr[-3000:]
  if left is not None:
    assert steps(workdir) == left
  assert not list((workdir / "checkpoints").glob("*orbax-checkpoint-tmp*")) or fault == "kill9"
  resumed_equals(straight, workdir, finished=point == "close")


@pytest.mark.slow
@pytest.mark.parametrize("fault,status", [("sigterm", 75), ("kill9", -9)])
def test_a_fault_while_restoring_or_opening_the_log_of_a_resumed_run(
  straight, tmp_path, fault, status
):
  workdir = tmp_path / "run"
  assert fault_run(workdir, "step", "sigterm").returncode == 75  # checkpoints 2, 3
  kept = [r for r in records(straight) if r["step"] <= 3]
  for point in ("restore", "open_log"):
    out = fault_run(workdir, point, fault)
    assert out.returncode == status, out.stderr[-3000:]
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    assert records(workdir)[: len(kept)] == kept  # whatever stopped the resume
  resumed_equals(straight, workdir)


@pytest.mark.slow
def test_a_second_trainer_is_refused_and_a_killed_ones_lock_is_recovered(straight, tmp_path):
  workdir = tmp_path / "run"
  first = fault_run(workdir, "step", "pause", wait=False)  # holds the workdir at step 3
  deadline = time.time() + 300
  while not (workdir / wd.LOCK).is_file() or not (workdir / wd.LOCK).read_text():
    assert time.time() < deadline and first.poll() is None
    time.sleep(0.2)
  holder = (workdir / wd.LOCK).read_text().strip()
  assert holder.startswith(f"pid {first.pid} on ")
  second = fault_run(workdir)
  assert second.returncode == 1
  assert f"is in use by another training run ({holder})" in second.stderr
  assert "Traceback" not in second.stderr
  release = tmp_path / "run.release"
  release.touch()
  _, err = first.communicate(timeout=600)
  assert first.returncode == 0, err[-3000:]
  same_state(straight, workdir)  # the refused run changed nothing
  assert records(workdir) == records(straight)
  # A killed owner's lock dies with it: the next run takes the workdir.
  other = tmp_path / "other"
  killed = fault_run(other, "step", "pause", wait=False)
  while not (other / wd.LOCK).is_file() or not (other / wd.LOCK).read_text():
    assert killed.poll() is None
    time.sleep(0.2)
  killed.send_signal(signal.SIGKILL)
  killed.communicate(timeout=60)
  resumed_equals(straight, other)


def test_a_resume_cuts_the_history_at_a_record_end_and_appends(tmp_path):
  log = tmp_path / "metrics.jsonl"
  lines = [json.dumps({"kind": "train", "step": s}) + "\n" for s in (2, 4, 6)]
  log.write_text("".join(lines) + '{"kind": "train", "st')  # a line a kill cut short
  inode = os.stat(log).st_ino
  with wd.open_log(log, 4) as f:
    f.write(json.dumps({"kind": "train", "step": 6}) + "\n")
  assert log.read_text() == "".join(lines[:2]) + lines[2]
  assert os.stat(log).st_ino == inode  # cut and appended to, never rewritten as a new file
  assert wd.kept_log_bytes(log, 0) == 0 and wd.kept_log_bytes(log, 99) == log.stat().st_size


def test_an_odd_checkpoint_folder_or_an_edited_config_is_refused_by_name(tmp_path):
  from panojax import inference, training

  c = test_train.tiny(2)
  workdir = tmp_path / "run"
  training.train(c, workdir, progress=False)
  (workdir / "checkpoints" / "0006").mkdir()
  with pytest.raises(checkpoint.CheckpointError, match=r"0006: not a checkpoint folder"):
    training.train(test_train.tiny(6), workdir, progress=False)
  with pytest.raises(checkpoint.CheckpointError, match=r"0006: not a checkpoint folder"):
    inference.load_predictor(workdir)
  (workdir / "checkpoints" / "0006").rmdir()
  saved = workdir / "config.json"
  original = saved.read_text()
  edited = json.loads(original)
  edited["model"]["coarse"]["init_depth"] = 3.0  # the same shapes: it would load silently
  saved.write_text(json.dumps(edited))
  with pytest.raises(
    checkpoint.CheckpointError, match=r"model.coarse.init_depth: 2.5 in the checkpoint, 3.0 now"
  ):
    inference.load_predictor(workdir)
  saved.write_text(original[:-20])
  with pytest.raises(ValueError, match=r"config.json: not a readable config"):
    inference.load_predictor(workdir)
  shutil.rmtree(workdir)


def _children(pid):
  out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
  return [int(p) for p in out.split()]


def _alive(pid):
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  stat = pathlib.Path(f"/proc/{pid}/stat")
  return stat.is_file() and stat.read_text().split()[2] != "Z"


@pytest.mark.slow
def test_no_data_worker_outlives_a_trainer_that_exits_at_once(tmp_path):
  shm = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
  workdir = tmp_path / "run"
  run = fault_run(workdir, "stop-wait", "pause", "--config.data.num_workers=2", wait=False)
  deadline = time.time() + 300
  while len(_children(run.pid)) < 2:
    assert time.time() < deadline and run.poll() is None, run.stderr.read()[-3000:]
    time.sleep(0.2)
  workers = _children(run.pid)
  run.send_signal(signal.SIGTERM)  # the first: the run saves, and pauses waiting for it
  deadline = time.time() + 300
  while not list((workdir / "checkpoints").glob("*")):
    assert time.time() < deadline and run.poll() is None
    time.sleep(0.2)
  time.sleep(1.0)
  run.send_signal(signal.SIGTERM)  # the second, while saving: os._exit at once
  _, err = run.communicate(timeout=60)
  assert run.returncode == 75 and "again while saving" in err, err[-3000:]
  deadline = time.time() + 10
  while any(_alive(p) for p in workers) and time.time() < deadline:
    time.sleep(0.2)
  assert not any(_alive(p) for p in workers), workers
  if os.path.isdir("/dev/shm"):
    assert set(os.listdir("/dev/shm")) - shm == set()
