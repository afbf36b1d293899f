import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from panojax import checkpoint, configs, inference, training
from panojax.configs import models
from panojax.configs.tiny import get_config
from panojax.data import pipeline, sources
from panojax.training import state as state_lib
from panojax.training import step as step_lib
from tests import test_checkpoint, two_processes
from tests.leaves import assert_leaves_close


def tiny(num_steps=6, mode="two_stage"):
  c = get_config(mode)
  c.train.num_steps = num_steps
  return c


def final_params(workdir, config):
  ck = checkpoint.Checkpoints(workdir / "checkpoints", save_every=1)
  state, data = ck.restore(ck.latest_step(), state_lib.abstract_state(config))
  ck.close()
  return jax.tree.map(np.asarray, state), data


@pytest.mark.parametrize(
  "field,value,match",
  [
    ("train.log_every", 0, "train.log_every: need an integer >= 1, got 0"),
    ("eval.every", 0, "eval.every: need an integer >= 1"),
    ("train.checkpoint_every", -5, "train.checkpoint_every: need an integer >= 1"),
    ("train.batch_size", 0, "train.batch_size: need an integer >= 1, got 0"),
    ("train.num_steps", -1, "train.num_steps: need an integer >= 0"),
    ("eval.max_batches", 0, "eval.max_batches: need an integer >= 1"),
    ("train.on_nonfinite", "skipp", "train.on_nonfinite: expected 'stop' or 'skip'"),
    ("eval.d_max", 0.05, "need 0 <= d_min < d_max"),
    ("train.keep_latest", 0, "train.keep_latest: need an integer >= 1, got 0"),
    ("train.keep_best", 0, "train.keep_best: need an integer >= 1, got 0"),
    ("train.save_on_signal_timeout", 1e12, r"train.save_on_signal_timeout: need seconds in \(0, "),
  ],
)
def test_bad_loop_settings_are_refused_before_anything_is_written(tmp_path, field, value, match):
  # A zero interval stopped the run with a ZeroDivisionError after its first step; a misspelt
  # on_nonfinite skipped non-finite steps instead of stopping.
  c = tiny()
  group, key = field.split(".")
  with c.unlocked():
    c[group][key] = value
  with pytest.raises(ValueError, match=match):
    training.train(c, tmp_path / "run", progress=False)
  assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
  "overrides,match",
  [
    ({"model.mode": "bogus"}, "config.model: mode: expected one of"),
    ({"model.kernels": "gpu"}, "config.model: kernels: expected one of"),
    ({"data.height": "40"}, "data.height: the stereo network needs a multiple of 16, got 40"),
    ({"model.mode": "coarse", "data.height": "8"}, r"model.coarse.aspp_dilations: \(2, 4, 6\)"),
    ({"data.name": "nope"}, "data.name: unknown dataset 'nope'"),
    ({"train.coarse_only_steps": "6"}, r"train.coarse_only_steps \(6\) >= train.num_steps \(6\)"),
  ],
)
def test_bad_model_and_data_settings_are_refused_before_anything_is_written(
  tmp_path, overrides, match
):
  c = tiny()
  for name, text in overrides.items():
    configs.override(c, name, text)
  with pytest.raises(ValueError, match=match):
    training.train(c, tmp_path / "run", progress=False)
  assert not (tmp_path / "run").exists()


def test_the_paper_model_at_32x64_is_refused_by_name(tmp_path):
  # It failed with an unclear TypeError from a concatenate, deep in the ASPP.
  c = tiny()
  c.model = models.panodepth()
  c.data.views = c.model.views
  c.data.height = 32
  with pytest.raises(
    ValueError,
    match=r"aspp_dilations: \(6, 12, 18\) need .* at least 18 "
    r"pixels wide; data.height 32 gives 16",
  ):
    training.train(c, tmp_path / "run", progress=False)
  assert not (tmp_path / "run").exists()


def test_a_stereo_model_without_real_views_is_a_clear_error(tmp_path):
  c = tiny(2, mode="stereo")
  c.data.with_views = False
  with pytest.raises(ValueError, match="takes real extra views.*data.with_views=True"):
    training.train(c, tmp_path / "run", progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_a_few_dozen_steps_lower_the_loss(tmp_path, dtype):
  c = tiny(30)
  c.model.dtype = dtype
  # The tiny net (4-channel layers) at these rates: the mean of the last 5 losses over that of
  # the first 5 was 0.64-0.75 for seeds 1-5 and 1.15 (no progress) for seed 0, with flax's
  # he_normal 0.68-0.80 for seeds 0-4. Seed 1 keeps the check about the loop, not the draw.
  c.seed = 1
  c.optim.lr_coarse = 3e-3
  c.optim.lr_stereo = 2e-3
  c.train.log_every = 1
  c.train.checkpoint_every = 30  # checkpoints are not what this test is about (1-2 s each)
  c.eval.every = 30
  res = training.train(c, tmp_path / "run", progress=False)
  losses = [r["loss"] for r in res.history]
  assert len(losses) == 30
  assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5]), losses
  records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").open()]
  assert {r["kind"] for r in records} == {"train", "eval"}
  evals = [r for r in records if r["kind"] == "eval"]
  assert "metric/abs_rel" in evals[-1] and "median/abs_rel" in evals[-1]
  assert (tmp_path / "run" / "config.json").exists()
  assert list((tmp_path / "run" / "samples").glob("step_*.png"))
  assert "Abs Rel" in (tmp_path / "run" / "summary.md").read_text()


def test_a_full_disk_stops_the_run_and_resuming_continues_exactly(tmp_path, monkeypatch):
  c = tiny(4)
  c.train.checkpoint_every = 2  # straight: 2 and 4; stopped: 2 (4 fails); resumed: 4
  c.eval.every = 4
  training.train(c, tmp_path / "straight", progress=False)
  with monkeypatch.context() as m:
    test_checkpoint.no_space(m, steps=(4,))
    with pytest.raises(
      checkpoint.CheckpointError, match="No space left.*last complete checkpoint is step 2"
    ):
      training.train(c, tmp_path / "stopped", progress=False)
  assert checkpoint.saved_steps(tmp_path / "stopped" / "checkpoints") == [2]
  stopped = tmp_path / "stopped"
  saved = (stopped / "config.json").read_text()
  with open(stopped / "metrics.jsonl", "a") as f:  # as if killed after logging step 3
    f.write(json.dumps({"kind": "train", "step": 3, "loss": 999.0}) + "\n" + '{"kind": "tr')
  # Refused before anything is written: a fresh run over these checkpoints, another model.
  with pytest.raises(ValueError, match="resume=False, but .* holds checkpoints at steps \\[2\\]"):
    training.train(c, stopped, progress=False, resume=False)
  other = tiny(6)
  other.model.coarse.width *= 2
  with pytest.raises(ValueError, match="another model .*model.coarse.width"):
    training.train(other, stopped, progress=False)
  assert (stopped / "config.json").read_text() == saved
  c.train.keep_latest = 3  # may change on resume
  res = training.train(c, stopped, progress=False)  # resumes at 2
  assert res.history[0]["step"] == 4
  assert json.loads((stopped / "config.json").read_text())["train"]["keep_latest"] == 3
  records = [json.loads(line) for line in (stopped / "metrics.jsonl").read_text().splitlines()]
  assert 999.0 not in [r.get("loss") for r in records]  # the step-3 record dropped
  assert len({(r["kind"], r["step"]) for r in records}) == len(records)
  c.train.num_steps = 3  # fewer steps than the checkpoints hold: refused
  with pytest.raises(ValueError, match="train.num_steps: 3, but .* already holds step 4"):
    training.train(c, stopped, progress=False)
  c.train.num_steps = 4
  a, data_a = final_params(tmp_path / "straight", c)
  b, data_b = final_params(tmp_path / "stopped", c)
  assert data_a == data_b
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)


def test_the_loop_reads_nothing_from_the_device_between_logs(tmp_path):
  # A read (int(), np.asarray, device_get) of any jax array between two steps would make the
  # host wait for the step, instead of reading and transferring the next batch meanwhile.
  script = pathlib.Path(__file__).with_name("host_reads.py")
  env = {k: v for k, v in os.environ.items() if k != "PANOJAX_CPU_SETUP"}
  out = subprocess.run(
    [sys.executable, str(script), str(tmp_path)],
    capture_output=True,
    text=True,
    env=env,
    timeout=600,
  )
  assert out.returncode == 0, out.stderr[-3000:]
  res = json.loads(out.stdout.strip().splitlines()[-1])
  assert res["steps"] == 6
  assert res["waited"] == [3], res  # after step 3 only: its log, evaluation and checkpoint


def test_runs_with_the_same_steps_share_their_compiled_steps():
  a, b = tiny(6), tiny(30)
  b.train.checkpoint_every, b.eval.every, b.seed = 2, 3, 5  # the steps do not depend on these
  graphdef_a, state = state_lib.create_state(a)
  graphdef_b, _ = state_lib.create_state(b)  # another run's: a graphdef of its own
  same = lambda f, g: f.func is g.func and f.keywords == g.keywords  # one jit, equal static spec
  steps_a, steps_b = step_lib.train_steps(graphdef_a, a), step_lib.train_steps(graphdef_b, b)
  assert same(steps_a.full, steps_b.full) and same(steps_a.coarse_only, steps_b.coarse_only)
  assert not same(steps_a.full, steps_a.coarse_only)
  model_graphdef = inference.abstract_model(a.model)[0]
  eval_a, eval_b = step_lib.eval_step(model_graphdef, a), step_lib.eval_step(model_graphdef, b)
  assert same(eval_a, eval_b)
  # What equal specs mean: b's call runs the step compiled for a's, with nothing traced again.
  src = sources.make_source(a.data, "val")
  batch = {k: np.stack([src[i][k] for i in range(2)]) for k in ("rgb", "depth", "mask")}
  eval_a(state[0], batch)
  compiled = eval_a.func._cache_size()
  eval_b(state[0], batch)
  assert eval_a.func._cache_size() == compiled
  c = tiny(6)
  c.optim.lr_coarse *= 2
  assert not same(step_lib.train_steps(graphdef_a, c).full, steps_a.full)
  assert same(step_lib.eval_step(model_graphdef, c), eval_a)  # the model alone decides it
  d = tiny(6)
  d.eval.d_max = 5.0
  assert not same(step_lib.eval_step(model_graphdef, d), eval_a)


def test_a_run_from_before_a_new_field_loads_and_resumes_with_its_default(tmp_path):
  from panojax import workdir as wd

  c = tiny(6)
  saved = json.loads(c.to_json_best_effort())
  del saved["model"]["stereo"]["first_scale"], saved["train"]["init_from"]  # fields added later
  (tmp_path / "config.json").write_text(json.dumps(saved))
  (tmp_path / "checkpoints" / "2").mkdir(parents=True)
  loaded = wd.load_config(tmp_path)
  assert loaded.model.stereo.first_scale == 4 and loaded.train.init_from == ""
  assert loaded.model.to_dict() == json.loads(c.model.to_json_best_effort())
  assert wd.claim(tmp_path, c, None, write=False)  # resumes: the same model as before


@pytest.mark.slow
def test_corrupt_checkpoint_is_a_clear_error_and_newer_good_one_resumes(tmp_path):
  c = tiny(4)
  training.train(c, tmp_path / "run", progress=False)
  ckdir = tmp_path / "run" / "checkpoints"
  # Corrupt the older checkpoint (step 2): resuming uses the newer, good one (step 4).
  corrupted = [f for f in (ckdir / "2").rglob("*") if f.is_file() and f.parent.name != "2"]
  assert corrupted  # the item folders hold files to corrupt
  for f in corrupted:
    f.write_bytes(b"garbage")
  c8 = tiny(6)
  res = training.train(c8, tmp_path / "run", progress=False)
  assert res.history[0]["step"] == 6
  # Now corrupt the newest: a clear error naming it.
  latest = max(int(p.name) for p in ckdir.iterdir() if p.name.isdigit())
  shutil.rmtree(ckdir / str(latest) / "model")
  (ckdir / str(latest) / "model").mkdir()
  with pytest.raises(checkpoint.CheckpointError, match=f"step {latest}.*cannot be restored"):
    training.train(tiny(8), tmp_path / "run", progress=False)


class _Poisoned:
  """Wraps a source: every example's image is NaN."""

  def __init__(self, src):
    self.src = src

  def __len__(self):
    return len(self.src)

  def __getitem__(self, i):
    ex = dict(self.src[i])
    ex["rgb"] = np.full_like(ex["rgb"], np.nan)
    return ex


@pytest.mark.parametrize("policy", ["stop", pytest.param("skip", marks=pytest.mark.slow)])
def test_nan_stops_with_last_good_checkpoint_or_is_skipped(tmp_path, monkeypatch, policy):
  # float images on the wire, which can carry the NaN (uint8 ones refuse it: test_pipeline)
  monkeypatch.setattr(pipeline, "to_wire", lambda ex: ex)
  c = tiny(8)
  c.train.on_nonfinite = policy
  c.train.checkpoint_every = 4
  c.eval.every = 8
  training.train(c, tmp_path / "run", progress=False, max_steps=4)  # 4 good steps, saved
  good, _ = final_params(tmp_path / "run", c)
  real = sources.make_source
  monkeypatch.setattr(
    sources,
    "make_source",
    lambda cfg, split: _Poisoned(real(cfg, split)) if split == "train" else real(cfg, split),
  )
  if policy == "stop":
    with pytest.raises(training.NonFiniteLossError, match="step 5.*Last good checkpoint: step 4"):
      training.train(c, tmp_path / "run", progress=False)
    state, _ = final_params(tmp_path / "run", c)
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(good), strict=True):
      np.testing.assert_array_equal(x, y)
  else:
    res = training.train(c, tmp_path / "run", progress=False)
    assert res.skipped_steps == 4
    state, _ = final_params(tmp_path / "run", c)
    # Every poisoned step was skipped: the parameters are those of step 4.
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(good), strict=True):
      if np.issubdtype(x.dtype, np.floating):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_two_devices_equal_one_device():
  out = subprocess.run(
    [sys.executable, "tests/two_devices.py"], capture_output=True, text=True, timeout=900
  )
  assert out.returncode == 0, out.stderr[-3000:]
  line = [x for x in out.stdout.splitlines() if x.startswith("LOSS=")][-1]
  print("\n", line)
  vals = dict(kv.split("=") for kv in line.split())
  l1, l2 = map(float, vals["LOSS"].split(","))
  g1, g2 = map(float, vals["GRAD_NORM"].split(","))
  assert abs(l1 - l2) < 1e-5 * abs(l1)
  assert abs(g1 - g2) < 1e-4 * abs(g1)
  assert float(vals["BN_DIFF"]) < 1e-5  # BatchNorm saw the global batch on both
  # Adam's first step moves each parameter by about lr * sign(gradient): parameters with a
  # near-zero gradient may differ by up to 2 lr from float rounding, nothing more.
  assert float(vals["PARAM_DIFF"]) <= 2 * 5e-4 + 1e-6


@pytest.mark.slow
def test_two_processes_train_stop_and_resume(tmp_path):
  wd = tmp_path / "run"
  res = two_processes.run("tests/two_processes_train.py", wd, timeout=900)
  assert [r["devices"] for r in res] == [2, 2]
  assert [r["steps"] for r in res] == [[2, 4], [2, 4]]  # resumed at 2 on both
  # Both processes evaluated every validation image and agree.
  assert res[0]["abs_rel"] == res[1]["abs_rel"] and np.isfinite(res[0]["abs_rel"])
  assert res[0]["num_images"] == res[1]["num_images"] == 4
  # The run's files are written once (by process 0), not once per process.
  records = [json.loads(line) for line in (wd / "metrics.jsonl").open()]
  assert [(r["kind"], r["step"]) for r in records] == [
    ("train", 2),
    ("eval", 2),
    ("train", 4),
    ("eval", 4),
  ]
  assert (wd / "summary.md").exists() and sorted(
    int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit()
  ) == [2, 4]


def test_first_stage_leaves_the_stereo_optimizer_untouched():
  """The coarse-alone stage must not advance the stereo group's Adam count, moments or
  schedule, so the second stage starts it fresh; the coarse group does advance. (The
  "refine" mode has the same two groups and compiles in a fraction of the two-stage time.)"""

  c = tiny(mode="refine")
  graphdef, state = state_lib.create_state(c)
  rng = np.random.default_rng(0)
  batch = {
    "rgb": jnp.asarray(rng.uniform(size=(2, 64, 128, 3)), jnp.float32),
    "depth": jnp.asarray(rng.uniform(1, 3, size=(2, 64, 128)), jnp.float32),
  }
  counts = lambda st, group: sorted(
    int(x)
    for p, x in jax.tree_util.tree_leaves_with_path(st)
    if state_lib.in_group(p, group) and jax.tree_util.keystr(p).endswith("['count'].value")
  )
  before = jax.tree.map(np.asarray, state)
  state, m = step_lib.make_train_step(graphdef, c, coarse_only=True)(state, batch)
  assert int(m["skipped"]) == 0
  assert counts(state, "coarse") == [1, 1] and counts(state, "stereo") == [0, 0]
  for (p, x), y in zip(
    jax.tree_util.tree_leaves_with_path(state), jax.tree.leaves(before), strict=True
  ):
    if state_lib.in_group(p, "stereo"):
      np.testing.assert_array_equal(np.asarray(x), y)
  state, _ = step_lib.make_train_step(graphdef, c)(state, batch)
  assert counts(state, "coarse") == [2, 2] and counts(state, "stereo") == [1, 1]


def test_warm_start_takes_the_coarse_net_and_its_adam_state_only():
  src_cfg = get_config()
  src_cfg.model.mode, src_cfg.seed = "coarse", 1
  _, source = state_lib.create_state(src_cfg)
  # A source that has trained: its Adam counts and the optimizer step are non-zero.
  source = jax.tree_util.tree_map_with_path(
    lambda p, x: (
      x + 7 if "count" in jax.tree_util.keystr(p) or "step" in jax.tree_util.keystr(p) else x
    ),
    source,
  )
  cfg = get_config()
  cfg.model.views = ((0.0, 0.3, 0.0),)
  _, fresh = state_lib.create_state(cfg)
  out, copied, total = state_lib.warm_start(fresh, source)
  flat = lambda t: {
    jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(t)[0]
  }
  o, s, f = flat(out), flat(source), flat(fresh)
  coarse = [k for k in o if k.startswith("[0]['coarse']")]
  stereo = [k for k in o if k.startswith("[0]['stereo']")]
  assert coarse and stereo and 0 < copied < total
  for k in coarse:
    np.testing.assert_array_equal(o[k], s[k])
  for k in stereo + ["[0]['baselines']", "[0]['translations']", "[1]['step'].value"]:
    np.testing.assert_array_equal(o[k], f[k])
  counts = {k: int(v) for k, v in o.items() if k.endswith("['count'].value")}
  assert counts and all(v == (7 if "['coarse']" in k else 0) for k, v in counts.items()), counts
  with pytest.raises(ValueError, match="shares no parameter"):
    state_lib.warm_start(fresh, {"other": np.zeros(3)})


def test_init_from_takes_each_stage_from_its_own_run(tmp_path):
  """`train.init_from="a,b"`: a two-stage model's CoordNet from a coarse run, its stereo net
  from a stereo run (as saved: no training is needed to check what is copied)."""
  from panojax.training import loop

  saved = {}
  for mode, seed in (("coarse", 1), ("stereo", 2)):
    c = get_config()
    c.model.mode, c.seed = mode, seed
    _, saved[mode] = state_lib.create_state(c)
    (tmp_path / mode).mkdir()
    (tmp_path / mode / "config.json").write_text(c.to_json_best_effort())
    ck = checkpoint.Checkpoints(tmp_path / mode / "checkpoints", save_every=1, writer=True)
    ck.save(1, saved[mode], {}, force=True)
    ck.close()
  c = get_config()
  c.train.init_from = f"{tmp_path / 'coarse'},{tmp_path / 'stereo'}"

  class Empty:
    def latest_step(self):
      return None

  _, state, start = loop._initial_state(c, Empty(), None, resume=False)
  flat = lambda t: {
    jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(t)[0]
  }
  out, coarse, stereo = flat(state[0]), flat(saved["coarse"][0]), flat(saved["stereo"][0])
  assert start == 0
  for stage, source in (("coarse", coarse), ("stereo", stereo)):
    keys = [k for k in out if k.startswith(f"['{stage}']")]
    assert keys
    for k in keys:
      np.testing.assert_array_equal(out[k], source[k])


@pytest.mark.slow  # the default run's 10 minutes from an empty cache
def test_init_from_a_model_file_takes_its_variables_and_a_fresh_optimizer(tmp_path):
  """A packaged model continues training from its file alone (its workdir gone): every model
  variable is the file's, every optimizer array fresh."""
  from panojax import model_file
  from panojax.training import loop

  c = get_config()
  c.seed = 3
  _, saved = state_lib.create_state(c)
  model_file.write(tmp_path / "m.safetensors", c, saved[0], step=7)
  c = get_config()
  c.train.init_from = str(tmp_path / "m.safetensors")

  class Empty:
    def latest_step(self):
      return None

  _, state, start = loop._initial_state(c, Empty(), None, resume=False)
  _, fresh = state_lib.create_state(get_config())
  flat = lambda t: {
    jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(t)[0]
  }
  assert start == 0
  assert any(not np.array_equal(v, flat(fresh[0])[k]) for k, v in flat(saved[0]).items())
  for k, v in flat(state[0]).items():
    np.testing.assert_array_equal(v, flat(saved[0])[k])
  for k, v in flat(state[1]).items():
    np.testing.assert_array_equal(v, flat(fresh[1])[k])


def _logged_step(workdir):
  """The last training step metrics.jsonl records (0 before any)."""
  path = workdir / "metrics.jsonl"
  steps = [0]
  if path.is_file():
    for line in path.read_text().splitlines():
      try:
        rec = json.loads(line)
      except ValueError:  # a line being written
        continue
      if rec.get("kind") == "train":
        steps.append(rec["step"])
  return max(steps)


@pytest.mark.slow
def test_killed_three_times_then_resumed_equals_an_uninterrupted_run_bit_for_bit(tmp_path):
  """`kill -9` of bin/train.py right after steps 2, 4 and 6 are logged (each step's async
  checkpoint save is then in flight), then a run to the end: the final weights and input
  position equal an uninterrupted run's exactly."""
  overrides = {
    "train.num_steps": "8",
    "train.log_every": "1",
    "train.checkpoint_every": "1",
    "eval.every": "8",
  }
  c = tiny()
  for name, text in overrides.items():
    configs.override(c, name, text)
  training.train(c, tmp_path / "straight", progress=False)
  killed = tmp_path / "killed"
  cmd = [
    sys.executable,
    "bin/train.py",
    "--config",
    "configs/tiny.py",
    "--workdir",
    str(killed),
    *(f"--config.{k}={v}" for k, v in overrides.items()),
  ]
  for kill_after in (2, 4, 6):
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 600
    while proc.poll() is None and _logged_step(killed) < kill_after:
      assert time.monotonic() < deadline, "the run made no progress"
      time.sleep(0.02)
    assert proc.poll() is None, proc.stderr.read().decode()[-2000:]  # still running: kill it
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
  done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-2000:]
  a, data_a = final_params(tmp_path / "straight", c)
  b, data_b = final_params(killed, c)
  assert data_a == data_b
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_array_equal(x, y)
  steps = [
    json.loads(line)["step"]
    for line in (killed / "metrics.jsonl").read_text().splitlines()
    if json.loads(line)["kind"] == "train"
  ]
  assert steps == list(range(1, 9))  # each step logged once, none lost


@pytest.mark.slow
def test_rematerialised_blocks_give_the_same_loss_and_gradients():
  """Remat is a memory trade: the loss, its gradients and BatchNorm's statistics are the
  function's own, whatever is recomputed. (Parameters after an Adam step are not compared:
  Adam's first step moves each parameter by about +-lr whatever its gradient's size, so a zero
  gradient's rounding noise decides a whole step.)"""
  from flax import nnx

  from panojax.data import synthetic
  from panojax.models import layers

  ds = synthetic.SyntheticScenes(seed=5, height=64, width=128, length=2)
  batch = {k: np.stack([ds[i][k] for i in range(2)]) for k in ("rgb", "depth", "mask")}
  grads, stats, temp = {}, {}, {}
  for remat in ("none", "blocks"):
    c = tiny()
    c.model.remat = remat
    graphdef, state = state_lib.create_state(c)
    compiled = step_lib.make_train_step(graphdef, c).lower(state, batch).compile()
    temp[remat] = compiled.memory_analysis().temp_size_in_bytes
    new, m = compiled(state, batch)
    model_state = nnx.state(nnx.merge(graphdef, new)[0], nnx.BatchStat)
    stats[remat] = jax.tree.map(np.asarray, model_state), {k: float(v) for k, v in m.items()}
    model = nnx.merge(graphdef, state_lib.create_state(c)[1])[0]
    spec = step_lib._train_spec(graphdef, c, coarse_only=False)
    value_and_grad = jax.jit(
      lambda m, b, spec=spec: nnx.value_and_grad(step_lib.loss, has_aux=True)(m, b, spec),
      compiler_options=layers.remat_compiler_options(remat, jax.default_backend()),
    )
    (value, _), g = value_and_grad(model, batch)
    grads[remat] = float(value), jax.tree.map(np.asarray, g)
  assert temp["blocks"] < 0.92 * temp["none"], temp  # 55 MB against 63
  (bn_a, ma), (bn_b, mb) = stats["none"], stats["blocks"]
  assert ma["loss"] == pytest.approx(mb["loss"], rel=1e-6)
  assert ma["grad_norm"] == pytest.approx(mb["grad_norm"], rel=1e-5)
  assert grads["none"][0] == pytest.approx(grads["blocks"][0], rel=1e-6)
  assert_leaves_close(grads["none"][1], grads["blocks"][1], rtol=1e-4)
  assert_leaves_close(bn_a, bn_b, rtol=1e-5)
  # The comparison is immune to rounding: one ulp on every gradient changes nothing.
  ulp = jax.tree.map(lambda x: np.nextafter(x, np.float32(np.inf)), grads["none"][1])
  assert_leaves_close(grads["none"][1], ulp, rtol=1e-4)


def test_without_progress_the_run_prints_plain_log_and_evaluation_lines(tmp_path, capsys):
  training.train(tiny(4), tmp_path / "run", progress=False)
  out = capsys.readouterr().out.splitlines()
  assert [line.split(":")[0] for line in out if line.startswith("step ")] == [
    "step 2/4",
    "step 4/4",
  ]
  evals = [line for line in out if line.startswith("eval step ")]
  assert [line.split(" (")[0] for line in evals] == ["eval step 3", "eval step 4"]
  assert "(4 images): Abs Rel " in evals[0] and "median protocol" in evals[0]
  assert "; coarse Abs Rel " in evals[0] and "\r" not in "".join(out)
