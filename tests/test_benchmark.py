import json
import sys
import time

import jax.numpy as jnp
import pytest

from benchmarks import suites as benchmark


def test_rows_carry_the_matmul_rate_of_their_moment():
  a = jnp.ones((64, 64), jnp.float32)
  r = benchmark.time_jitted("small matmul", lambda x: x @ x, a, repeat=2, min_time=0)
  assert r.gflop > 0 and r.ms > 0
  assert 0 < r.min_ms <= r.ms
  assert r.matmul_gflops > 0
  assert abs(r.pct_of_matmul - 100.0 * r.gflops / r.matmul_gflops) < 1e-9
  no_flops = benchmark.Result("no flops", 1.0)
  assert no_flops.pct_of_matmul is None
  env = benchmark.environment()
  assert env["cpu"] and env["cpus"] >= 1  # the CPU's name, as rates differ by machine
  table = benchmark.to_markdown([r, no_flops], env)
  assert "| % of matmul |" in table
  assert f"| {r.pct_of_matmul:.0f} |" in table
  assert f"| {r.ms:.1f} | {r.min_ms:.1f} |" in table and "| 1.0 |  |" in table
  assert r.faults_per_call >= 0 and r.cpu_s_per_call >= 0
  assert f"faults/call={r.faults_per_call:.0f}, CPU s/call={r.cpu_s_per_call:.2f}" in table
  row = json.loads(benchmark.to_json([r], {}))["results"][0]
  assert row["pct_of_matmul"] == r.pct_of_matmul and row["min_ms"] == r.min_ms
  assert row["faults_per_call"] == r.faults_per_call


def test_slow_rows_time_the_matmul_between_their_calls_fast_rows_after_them(monkeypatch):
  calls = []
  real = benchmark._Matmul.call
  monkeypatch.setattr(benchmark._Matmul, "call", lambda self: (calls.append(1), real(self))[1])
  a = jnp.ones((64, 64), jnp.float32)
  monkeypatch.setattr(benchmark, "_INTERLEAVE_S", 0.0)  # every call counts as slow
  r = benchmark.time_jitted("interleaved", lambda x: x @ x, a, repeat=3, min_time=0)
  assert len(calls) == 3 and r.matmul_gflops > 0
  calls.clear()
  monkeypatch.setattr(benchmark, "_INTERLEAVE_S", 1e9)  # every call counts as fast
  r = benchmark.time_jitted("after", lambda x: x @ x, a, repeat=3, min_time=0)
  assert len(calls) == 5 and r.matmul_gflops > 0


def test_checkpoint_rows_time_packed_and_per_leaf_saves():
  from panojax.configs.tiny import get_config

  rows = benchmark.checkpoint_rows({"tiny": get_config()}, repeat=1)
  assert [r.name for r in rows] == [
    "checkpoint save tiny state, packed",
    "checkpoint save tiny state, one orbax array per leaf",
  ]
  for r in rows:
    assert r.ms > 0 and r.extra["arrays"] > 100 and r.extra["MB"] > 0
  assert rows[0].extra["restore_s"] > 0


FAKE_TORCH_SERVER = """
import json, sys
print(json.dumps({"torch": "0.fake", "threads": 2, "params": {"all": 7}}), flush=True)
for line in sys.stdin:
  print(json.dumps({"wall_s": {"forward": 0.5, "step": 2.0}[line.strip()], "cpu_s": 1.0}),
        flush=True)
"""


def test_the_pytorch_comparison_alternates_its_calls(tmp_path):
  script = tmp_path / "server.py"
  script.write_text(FAKE_TORCH_SERVER)
  worker = benchmark.TorchWorker(sys.executable, str(script))
  assert worker.info == {"torch": "0.fake", "threads": 2, "params": {"all": 7}}
  order = []
  call = worker.call
  worker.call = lambda kind: (order.append(("torch", kind)), call(kind))[1]
  ours = {
    k: (lambda k=k: (order.append(("ours", k)), time.sleep(0.02))) for k in ("forward", "step")
  }
  res = benchmark.paired_rounds(ours, worker, {"forward": 3, "step": 1})
  worker.close()
  assert [w for w, k in order if k == "forward"] == [
    "ours",
    "torch",
    "torch",
    "ours",
    "ours",
    "torch",
  ]
  assert res["forward"]["torch"] == [(0.5, 1.0)] * 3 and res["step"]["torch"] == [(2.0, 1.0)]
  assert 0.02 / 0.5 <= res["forward"]["ratio"] < 0.5 and 0.01 <= res["step"]["ratio"] < 0.5
  assert len(res["forward"]["ours"]) == 3
  dead = tmp_path / "dead.py"
  dead.write_text("import sys; sys.exit(3)")
  with pytest.raises(RuntimeError, match="stopped \\(exit code 3\\)"):
    benchmark.TorchWorker(sys.executable, str(dead))
  with pytest.raises(ValueError, match="cannot run it"):
    benchmark.check_torch_python(str(tmp_path / "missing"))
  no_torch = tmp_path / "python"
  no_torch.write_text(
    "#!/bin/sh\necho \"ModuleNotFoundError: No module named 'torch'\" >&2\nexit 1\n"
  )
  no_torch.chmod(0o755)
  with pytest.raises(
    ValueError, match="cannot import torch .ModuleNotFoundError: No module named 'torch'"
  ):
    benchmark.check_torch_python(str(no_torch))
