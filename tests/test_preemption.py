"""SIGTERM and SIGINT stop a run after the step in flight with a checkpoint of that exact state;
a resumed run equals an uninterrupted one; a second signal, a save timeout and retention."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest

from panojax import checkpoint, training
from panojax.training import preemption
from tests import test_train, two_processes


def _evals(workdir):
  """metrics.jsonl's evaluation records, less their timing."""
  recs = [json.loads(line) for line in open(workdir / "metrics.jsonl")]
  return [{k: v for k, v in r.items() if k != "seconds"} for r in recs if r["kind"] == "eval"]


def test_the_first_signal_is_a_request_and_the_handlers_are_restored():
  before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
  stop = preemption.StopSignals()
  with stop:
    assert not stop.requested(1)
    os.kill(os.getpid(), signal.SIGTERM)
    assert stop.requested(2) and stop.signum == signal.SIGTERM
    os.kill(os.getpid(), signal.SIGINT)  # not a KeyboardInterrupt now
    assert stop.signum == signal.SIGTERM  # the first one is the one reported
  assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
  e = preemption.Preempted(signal.SIGINT, 7, "/runs/x/checkpoints")
  assert isinstance(e, KeyboardInterrupt)  # a notebook sees an interrupt
  assert str(e) == (
    "SIGINT: saved a checkpoint at step 7 in /runs/x/checkpoints; run the same "
    "command again to resume"
  )


def test_wait_with_timeout_gives_up_and_reraises_errors():
  assert preemption.wait_with_timeout(lambda: None, None)
  t0 = time.monotonic()
  assert not preemption.wait_with_timeout(lambda: time.sleep(5), 0.2)
  assert time.monotonic() - t0 < 2
  with pytest.raises(OSError, match="disk"):
    preemption.wait_with_timeout(lambda: (_ for _ in ()).throw(OSError("disk full")), 5)


_SECOND_SIGNAL = """
import os, signal, sys, threading
import numpy as np
sys.path.insert(0, {root!r})
from panojax import checkpoint
from panojax.training import preemption
ck = checkpoint.Checkpoints({directory!r}, save_every=1, writer=True)
state = ({{"w": np.full((4 << 20,), 1.0, np.float32)}}, {{"m": np.zeros(3, np.float32)}})
ck.save(1, state, {{"pos": 1}}, force=True)
ck.wait()
stop = preemption.StopSignals()
with stop:
  stop.stopping = True
  big = ({{"w": np.full((96 << 20,), 2.0, np.float32)}}, {{"m": np.ones(3, np.float32)}})
  ck.save(2, big, {{"pos": 2}}, force=True)       # asynchronous: still writing
  os.kill(os.getpid(), signal.SIGTERM)           # the second signal: exits at once
  ck.wait()
print("not reached")
"""


def test_a_second_signal_during_the_save_leaves_that_checkpoint_whole_or_the_previous(tmp_path):
  directory = tmp_path / "checkpoints"
  script = _SECOND_SIGNAL.format(root=os.getcwd(), directory=str(directory))
  out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
  assert out.returncode == preemption.EXIT_PREEMPTED, out.stderr[-2000:]
  assert "not reached" not in out.stdout and "again while saving" in out.stderr
  ck = checkpoint.Checkpoints(directory, save_every=1, writer=True)  # clears the leftovers
  try:
    latest = ck.latest_step()
    assert latest in (1, 2)
    abstract = (
      {"w": jax.ShapeDtypeStruct(((4 if latest == 1 else 96) << 20,), np.float32)},
      {"m": jax.ShapeDtypeStruct((3,), np.float32)},
    )
    (params, _), data = ck.restore(latest, abstract)
    assert data == {"pos": latest} and float(np.asarray(params["w"]).min()) == latest
  finally:
    ck.close()
  assert not list(directory.glob("*tmp*"))


def test_a_preemption_checkpoint_never_displaces_a_best_one(tmp_path):
  ck = checkpoint.Checkpoints(tmp_path, save_every=100, keep_latest=1, keep_best=1, writer=True)
  state = ({"w": np.zeros(2, np.float32)}, {"m": np.zeros(2, np.float32)})
  try:
    ck.save(100, state, {}, metrics={"abs_rel": 0.2}, force=True)
    ck.save(200, state, {}, metrics={"abs_rel": 0.3}, force=True)
    ck.save(237, state, {}, force=True)  # a signal's save: no metrics
    ck.wait()
    assert sorted(ck.steps()) == [100, 237]  # the best, and the latest
    assert ck.best_step() == 100 and ck.choose("best") == 100 and ck.latest_step() == 237
  finally:
    ck.close()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_saves_the_step_in_flight_and_the_resumed_run_equals_a_straight_one(
  tmp_path, signum
):
  c = test_train.tiny(6)
  training.train(c, tmp_path / "straight", progress=False)
  seen = []

  def signal_after_step_3(event, step):
    seen.append((event, step))
    if (event, step) == ("step", 3):
      os.kill(os.getpid(), signum)

  with pytest.raises(preemption.Preempted) as e:
    training.train(c, tmp_path / "stopped", progress=False, callback=signal_after_step_3)
  assert e.value.step == 3 and e.value.signum == signum
  assert ("step", 4) not in seen and ("save", 3) in seen  # checkpoint_every 2: forced
  assert checkpoint.saved_steps(tmp_path / "stopped" / "checkpoints") == [2, 3]
  resumed = training.train(c, tmp_path / "stopped", progress=False)
  assert [r["step"] for r in resumed.history] == [4, 6]
  a, data_a = test_train.final_params(tmp_path / "straight", c)
  b, data_b = test_train.final_params(tmp_path / "stopped", c)
  assert data_a == data_b
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_array_equal(x, y)
  assert _evals(tmp_path / "straight") == _evals(tmp_path / "stopped")


def test_a_save_past_the_timeout_is_not_waited_for(tmp_path, monkeypatch):
  c = test_train.tiny(6)
  c.train.save_on_signal_timeout = 0.5
  real_save = checkpoint.Checkpoints.save

  def slow_save(self, step, *a, **k):
    saved = real_save(self, step, *a, **k)
    if step == 3:
      real_wait = self.wait
      monkeypatch.setattr(self, "wait", lambda: (time.sleep(3), real_wait()))
    return saved

  monkeypatch.setattr(checkpoint.Checkpoints, "save", slow_save)
  signal_at_3 = lambda event, step: (
    (event, step) == ("step", 3) and os.kill(os.getpid(), signal.SIGTERM)
  )
  t0 = time.monotonic()
  with pytest.raises(preemption.Preempted) as e:
    training.train(c, tmp_path / "run", progress=False, callback=signal_at_3)
  assert e.value.step is None and "the previous checkpoint stands" in str(e.value)
  assert time.monotonic() - t0 < 120
  time.sleep(3)  # let the abandoned save end
  assert 2 in checkpoint.saved_steps(tmp_path / "run" / "checkpoints")


def test_save_on_signal_timeout_is_checked(tmp_path):
  c = test_train.tiny(6)
  c.train.save_on_signal_timeout = -1
  with pytest.raises(ValueError, match="save_on_signal_timeout"):
    training.train(c, tmp_path / "run", progress=False)
  assert not (tmp_path / "run").exists()


_WRAPPER = textwrap.dedent("""
    import os, runpy, signal, sys
    event, at = sys.argv[1], int(sys.argv[2])
    from panojax import training
    real = training.train
    def hook(e, step):
      if (e, step) == (event, at):
        os.kill(os.getpid(), signal.SIGTERM)
    training.train = lambda *a, **k: real(*a, callback=hook, **k)
    sys.argv = ["bin/train.py", *sys.argv[3:]]
    runpy.run_path("bin/train.py", run_name="__main__")
    """)


@pytest.mark.slow
def test_bin_train_interrupted_four_times_equals_an_uninterrupted_run(tmp_path):
  """bin/train.py on the tiny config: a SIGTERM after step 2, inside the evaluation at step 4,
  during the checkpoint save at step 6, and one at a random moment; each run saves the step
  in flight and exits 75, the next resumes at the step after it, and the end equals an
  uninterrupted run (weights, input position, metrics.jsonl's evaluations)."""
  overrides = {
    "train.num_steps": "12",
    "train.log_every": "1",
    "train.checkpoint_every": "3",
    "eval.every": "4",
  }
  args = ["--config", "configs/tiny.py", *(f"--config.{k}={v}" for k, v in overrides.items())]
  straight, stopped = tmp_path / "straight", tmp_path / "stopped"
  env = {**os.environ, "PYTHONPATH": os.getcwd()}
  run = lambda cmd, **k: subprocess.run(
    cmd, capture_output=True, text=True, env=env, timeout=600, **k
  )
  done = run([sys.executable, "bin/train.py", *args, "--workdir", str(straight)])
  assert done.returncode == 0, done.stderr[-2000:]
  for event, at in (("step", 2), ("eval", 4), ("save", 6)):
    out = run([sys.executable, "-c", _WRAPPER, event, str(at), *args, "--workdir", str(stopped)])
    assert out.returncode == preemption.EXIT_PREEMPTED, out.stderr[-2000:]
    assert f"SIGTERM: saved a checkpoint at step {at} in" in out.stderr
    assert max(checkpoint.saved_steps(stopped / "checkpoints")) == at
  proc = subprocess.Popen(
    [sys.executable, "bin/train.py", *args, "--workdir", str(stopped)],
    stdout=subprocess.DEVNULL,
    stderr=subprocess.PIPE,
    text=True,
    env=env,
  )
  deadline = time.monotonic() + 600
  while proc.poll() is None and test_train._logged_step(stopped) < 7:
    assert time.monotonic() < deadline
    time.sleep(0.02)
  time.sleep(np.random.default_rng().uniform(0, 1.5))
  proc.send_signal(signal.SIGTERM)
  err = proc.communicate(timeout=600)[1]
  if proc.returncode == preemption.EXIT_PREEMPTED:  # else it had finished all 12 steps
    saved = int(err.split("saved a checkpoint at step ")[1].split()[0])
    assert max(checkpoint.saved_steps(stopped / "checkpoints")) == saved
    done = run([sys.executable, "bin/train.py", *args, "--workdir", str(stopped)])
    assert done.returncode == 0, done.stderr[-2000:]
    records = [json.loads(line) for line in open(stopped / "metrics.jsonl")]
    assert [r["step"] for r in records if r["kind"] == "train"] == list(range(1, 13))
  else:
    assert proc.returncode == 0, err[-2000:]
  c = test_train.tiny(12)
  a, data_a = test_train.final_params(straight, c)
  b, data_b = test_train.final_params(stopped, c)
  assert data_a == data_b
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_array_equal(x, y)

  assert _evals(straight) == _evals(stopped)
  assert [r["step"] for r in _evals(straight)] == [4, 8, 12]


@pytest.mark.slow
def test_two_processes_one_signalled_both_save_the_same_step(tmp_path):
  res = two_processes.run(
    "tests/two_processes_preempt.py",
    tmp_path / "run",
    timeout=900,
    returncode=preemption.EXIT_PREEMPTED,
  )
  assert res[0]["saved"] == res[1]["saved"] and res[0]["saved"] >= 3
  assert max(checkpoint.saved_steps(tmp_path / "run" / "checkpoints")) == res[0]["saved"]
