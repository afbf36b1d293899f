import json
import subprocess
import sys
import time

import jax.numpy as jnp
import pytest

from benchmarks import harness, torch_pairing, training_suites


def _table(markdown):
  """The Markdown table's rows as {column: cell} (the line above the table is skipped)."""
  rows = [line.strip("|").split("|") for line in markdown.splitlines() if line.startswith("|")]
  head = [c.strip() for c in rows[0]]
  return [dict(zip(head, (c.strip() for c in row), strict=True)) for row in rows[2:]]


def test_a_row_reports_its_rate_against_the_matmul_peak_of_its_moment():
  r = harness.Result(
    "x", 2.0, gflop=4.0, matmul_gflops=4000.0, min_ms=1.5, faults_per_call=3, cpu_s_per_call=0.25
  )
  assert r.gflops == 2000.0 and r.pct_of_matmul == 50.0  # 4 GFLOP in 2 ms, half the peak
  assert harness.Result("no flops", 1.0).pct_of_matmul is None
  assert _table(harness.to_markdown([r, harness.Result("no flops", 1.0)], {"cpu": "c"})) == [
    {
      "benchmark": "x",
      "ms": "2.0",
      "fastest ms": "1.5",
      "compile s": "",
      "GFLOP": "4.00",
      "GFLOP/s": "2000.0",
      "% of matmul": "50",
      "peak MB": "",
      "notes": "faults/call=3, CPU s/call=0.25",
    },
    {
      "benchmark": "no flops",
      "ms": "1.0",
      "fastest ms": "",
      "compile s": "",
      "GFLOP": "",
      "GFLOP/s": "",
      "% of matmul": "",
      "peak MB": "",
      "notes": "",
    },
  ]
  row = json.loads(harness.to_json([r], {"cpu": "c"}))
  assert row["environment"] == {"cpu": "c"}
  assert row["results"][0] | {"extra": None} == {
    "name": "x",
    "ms": 2.0,
    "compile_s": None,
    "gflop": 4.0,
    "peak_mb": None,
    "extra": None,
    "matmul_gflops": 4000.0,
    "min_ms": 1.5,
    "faults_per_call": 3,
    "cpu_s_per_call": 0.25,
    "gflops": 2000.0,
    "pct_of_matmul": 50.0,
  }


def test_the_figure_draws_every_row(tmp_path):
  from panojax import io

  rows = [harness.Result(f"row {i}", 10.0**i, min_ms=0.8 * 10.0**i) for i in range(3)]
  assert harness.draw_figure(rows, {"device": "cpu", "jax": "0"}, tmp_path / "bench.png")
  figure = io.read_image(tmp_path / "bench.png")
  assert figure.shape == (int(110 * (0.28 * 3 + 1.2)), 990, 3) and figure.std() > 0.05


def test_a_timed_matmul_counts_its_flops_and_its_fastest_call():
  n = 64
  r = harness.time_jitted("small matmul", lambda x: x @ x, jnp.ones((n, n)), repeat=2, min_time=0)
  assert r.gflop == pytest.approx(2 * n**3 / 1e9)  # XLA's cost analysis of one n x n matmul
  assert 0 < r.min_ms <= r.ms and r.matmul_gflops > 0 and r.compile_s > 0
  assert r.faults_per_call >= 0 and r.cpu_s_per_call >= 0
  env = harness.environment()
  assert env["cpu"] and env["cpus"] >= 1  # the CPU's name, as rates differ by machine


def test_slow_rows_time_the_matmul_between_their_calls_fast_rows_after_them(monkeypatch):
  calls = []
  real = harness._Matmul.call
  monkeypatch.setattr(harness._Matmul, "call", lambda self: (calls.append(1), real(self))[1])
  a = jnp.ones((64, 64), jnp.float32)
  monkeypatch.setattr(harness, "_INTERLEAVE_S", 0.0)  # every call counts as slow
  r = harness.time_jitted("interleaved", lambda x: x @ x, a, repeat=3, min_time=0)
  assert len(calls) == 3 and r.matmul_gflops > 0
  calls.clear()
  monkeypatch.setattr(harness, "_INTERLEAVE_S", 1e9)  # every call counts as fast
  r = harness.time_jitted("after", lambda x: x @ x, a, repeat=3, min_time=0)
  assert len(calls) == 5 and r.matmul_gflops > 0


def test_checkpoint_rows_time_packed_and_per_leaf_saves():
  from panojax.configs.tiny import get_config

  rows = training_suites.checkpoint_rows({"tiny": get_config()}, repeat=1)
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
  worker = torch_pairing.TorchWorker(sys.executable, str(script))
  assert worker.info == {"torch": "0.fake", "threads": 2, "params": {"all": 7}}
  order = []
  call = worker.call
  worker.call = lambda kind: (order.append(("torch", kind)), call(kind))[1]
  ours = {
    k: (lambda k=k: (order.append(("ours", k)), time.sleep(0.02))) for k in ("forward", "step")
  }
  res = torch_pairing.paired_rounds(ours, worker, {"forward": 3, "step": 1})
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
    torch_pairing.TorchWorker(sys.executable, str(dead))
  with pytest.raises(ValueError, match="cannot run it"):
    torch_pairing.check_torch_python(str(tmp_path / "missing"))
  no_torch = tmp_path / "python"
  no_torch.write_text(
    "#!/bin/sh\necho \"ModuleNotFoundError: No module named 'torch'\" >&2\nexit 1\n"
  )
  no_torch.chmod(0o755)
  with pytest.raises(
    ValueError, match="cannot import torch .ModuleNotFoundError: No module named 'torch'"
  ):
    torch_pairing.check_torch_python(str(no_torch))


@pytest.mark.slow
def test_every_suite_runs_at_its_smallest_size(tmp_path):
  """bin/bench.py --quick runs every suite end to end, so a moved function cannot break one
  unseen; its rows are written to bench.json."""
  from benchmarks import suites

  out = subprocess.run(
    [sys.executable, "bin/bench.py", "--quick", "--out", str(tmp_path)],
    capture_output=True,
    text=True,
    timeout=900,
  )
  assert out.returncode == 0, out.stderr[-3000:]
  names = [r["name"] for r in json.loads((tmp_path / "bench.json").read_text())["results"]]
  for suite in suites.SUITES:
    assert f"running suite {suite} ..." in out.stdout
  assert any(n.startswith("train step tiny:coarse, 2 host devices") for n in names), names
  assert any(n.startswith("input Stanford2D3D") for n in names), names
  assert len(names) > 2 * len(suites.SUITES)
