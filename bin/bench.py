#!/usr/bin/env python
"""Benchmarks: writes bench.json, bench.md (a Markdown table) and, with matplotlib (the `report`
extra), bench.png; prints the table.

  python bin/bench.py                      # every suite
  python bin/bench.py --suite foundation   # one suite (repeatable flag)
  python bin/bench.py --suite torch --torch python   # against PyTorch (not in "every")
  python bin/bench.py --quick              # every suite at its smallest size: a smoke test

The torch suite times the reference-equivalent model against the same layers in eager PyTorch
(benchmarks/torch_reference.py, run by the interpreter `--torch` names, which has torch installed),
call for call in alternation, and reports panojax's time over PyTorch's.
"""

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from panojax import cpu_setup  # noqa: E402

cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (does nothing on GPU/TPU)

from benchmarks import harness, suites, torch_pairing  # noqa: E402


def main():
  parser = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument(
    "--suite",
    action="append",
    choices=sorted(suites.SUITES) + ["torch"],
    help="suite to run (default: all)",
  )
  parser.add_argument("--out", default=".", help="folder for bench.json and bench.md")
  parser.add_argument(
    "--quick",
    action="store_true",
    help="tiny models and inputs, one call each (numbers mean nothing)",
  )
  parser.add_argument(
    "--torch", metavar="PYTHON", help="the interpreter (with torch installed) for --suite torch"
  )
  args = parser.parse_args()
  chosen = args.suite or list(suites.SUITES)
  if ("torch" in chosen) != bool(args.torch):
    parser.error("--suite torch and --torch PYTHON go together")
  if args.torch:
    try:
      print(f"PyTorch baseline: torch {torch_pairing.check_torch_python(args.torch)}", flush=True)
    except ValueError as e:
      parser.error(str(e))
  env = harness.environment()
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  results = [harness.matmul_peak()]
  for name in chosen:
    print(f"running suite {name} ...", flush=True)
    if name == "torch":
      results += torch_pairing.torch_suite(args.torch)
    else:
      results += suites.SUITES[name](quick=args.quick)
    # Written after every suite, so a long run that is stopped keeps what it measured.
    (out / "bench.json").write_text(harness.to_json(results, env))
    (out / "bench.md").write_text(harness.to_markdown(results, env))
  results.append(harness.matmul_peak())  # again at the end: the machine's load drifts
  (out / "bench.json").write_text(harness.to_json(results, env))
  table = harness.to_markdown(results, env)
  (out / "bench.md").write_text(table)
  print(table)
  if harness.draw_figure(results, env, out / "bench.png"):
    print(f"figure: {out / 'bench.png'}")


if __name__ == "__main__":
  main()
