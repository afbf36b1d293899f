"""panojax against eager PyTorch, call for call: a worker process running
benchmarks/torch_reference.py under an interpreter that has torch, timed in alternation with
panojax's calls (`bin/bench.py --suite torch --torch PYTHON`)."""

import json
import pathlib
import time

import jax
import numpy as np

from benchmarks import model_suites
from benchmarks.harness import Result, block

# The targets against the public PyTorch code, as ratios of panojax's time to PyTorch's (their
# origin is in docs/benchmarks.md).
TORCH_TARGET_RATIOS = {"forward": 2.1 / 3.2, "inference": 2.1 / 3.2, "step": 10.0 / 14.9}


def check_torch_python(python):
  """Raises ValueError unless `python` runs and imports torch (checked before a long run)."""
  import subprocess

  try:
    proc = subprocess.run(
      [python, "-c", "import torch; print(torch.__version__)"],
      capture_output=True,
      text=True,
      timeout=300,
    )
  except OSError as e:
    raise ValueError(f"--torch {python}: cannot run it ({e})") from None
  if proc.returncode:
    last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    raise ValueError(f"--torch {python}: it cannot import torch ({last})")
  return proc.stdout.strip()


class TorchWorker:
  """`benchmarks/torch_reference.py --serve` in a subprocess: `call(name)` runs one "forward" or
  "step" there and returns its {"wall_s", "cpu_s"}; `info` is its first line (torch version,
  threads, parameter counts), printed after its warm-up."""

  def __init__(self, python, script=None):
    import subprocess

    script = script or str(pathlib.Path(__file__).with_name("torch_reference.py"))
    self.proc = subprocess.Popen(
      [python, script, "--serve"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    self.info = self._read()

  def _read(self):
    line = self.proc.stdout.readline()
    if not line:
      raise RuntimeError(f"benchmarks/torch_reference.py stopped (exit code {self.proc.wait()})")
    return json.loads(line)

  def call(self, name):
    self.proc.stdin.write(name + "\n")
    self.proc.stdin.flush()
    return self._read()

  def close(self):
    self.proc.stdin.close()
    self.proc.wait(timeout=60)


def paired_rounds(ours, worker, rounds):
  """Times panojax's and PyTorch's call of each kind in alternation (who goes first alternates
  too), so that each pair shares the machine's speed of the moment; the ratio of a kind is the
  median of its rounds' ratios. `ours`: kind -> a callable that blocks until done. Returns
  kind -> {"ours": [(wall_s, cpu_s)], "torch": [...], "ratio": float}."""
  out = {}
  for kind, n in rounds.items():
    pairs = {"ours": [], "torch": []}
    for i in range(n):
      for who in ("ours", "torch") if i % 2 == 0 else ("torch", "ours"):
        if who == "ours":
          c0, t0 = time.process_time(), time.perf_counter()
          ours[kind]()
          pairs["ours"].append((time.perf_counter() - t0, time.process_time() - c0))
        else:
          r = worker.call(kind)
          pairs["torch"].append((r["wall_s"], r["cpu_s"]))
    ratios = [a[0] / b[0] for a, b in zip(pairs["ours"], pairs["torch"], strict=True)]
    out[kind] = {**pairs, "ratio": float(np.median(ratios))}
  return out


def _paired_result(name, calls, **extra):
  walls = [1e3 * t for t, _ in calls]
  return Result(
    name,
    float(np.median(walls)),
    min_ms=min(walls),
    cpu_s_per_call=float(np.mean([c for _, c in calls])),
    extra=extra,
  )


def torch_suite(python, rounds=None):
  """The reference-equivalent model, panojax against the same layers in eager PyTorch
  (`benchmarks/torch_reference.py`, run by `python`), call for call in alternation: 9 rounds of the
  forward (BatchNorm on the batch's statistics, both sides), 9 of inference (eval mode, both
  sides) and 3 of the training step, the slowest. Refuses a PyTorch model with another
  parameter count."""
  rounds = rounds or {"forward": 9, "inference": 9, "step": 3}
  fns, (state, images, gt), params = model_suites.model_functions("reference-equivalent")
  args = {"forward": (state, images), "inference": (state, images), "step": (state, images, gt)}
  compiled = {k: jax.jit(fns[k]).lower(*args[k]).compile() for k in rounds}
  ours = {k: (lambda k=k: block(compiled[k](*args[k]))) for k in rounds}
  for fn in ours.values():
    fn()  # warm-up
  worker = TorchWorker(python)
  try:
    got = sum(worker.info["params"].values())
    if got != params:
      raise ValueError(
        f"benchmarks/torch_reference.py: {got} parameters "
        f"({worker.info['params']}), but panojax's reference-equivalent model "
        f"has {params}: not the same network"
      )
    res = paired_rounds(ours, worker, rounds)
  finally:
    worker.close()
  out = []
  for kind, r in res.items():
    label = {"forward": "fwd", "inference": "inference", "step": "fwd+bwd"}[kind]
    out.append(
      _paired_result(
        f"panojax reference-equivalent {label}, paired with PyTorch", r["ours"], params=params
      )
    )
    out.append(
      _paired_result(
        f"PyTorch {worker.info['torch']} eager, same model {label}",
        r["torch"],
        threads=worker.info["threads"],
        **{
          "panojax/torch": round(r["ratio"], 3),
          "target": f"<= {TORCH_TARGET_RATIOS[kind]:.3f}",
          "pairs_s": [
            [round(a[0], 2), round(b[0], 2)] for a, b in zip(r["ours"], r["torch"], strict=True)
          ],
        },
      )
    )
  return out
