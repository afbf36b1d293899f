#!/usr/bin/env python
"""Benchmarks: writes bench.json and bench.md (a Markdown table) and prints the table.

  python bin/bench.py                      # every suite
  python bin/bench.py --suite foundation   # one suite (repeatable flag)
  python bin/bench.py --suite torch --torch python   # against PyTorch (not in "every")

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

from benchmarks import suites as benchmark  # noqa: E402


def main():
  parser = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument(
    "--suite",
    action="append",
    choices=sorted(benchmark.SUITES) + ["torch"],
    help="suite to run (default: all)",
  )
  parser.add_argument("--out", default=".", help="folder for bench.json and bench.md")
  parser.add_argument(
    "--torch", metavar="PYTHON", help="the interpreter (with torch installed) for --suite torch"
  )
  args = parser.parse_args()
  suites = args.suite or list(benchmark.SUITES)
  if ("torch" in suites) != bool(args.torch):
    parser.error("--suite torch and --torch PYTHON go together")
  if args.torch:
    try:
      print(f"PyTorch baseline: torch {benchmark.check_torch_python(args.torch)}", flush=True)
    except ValueError as e:
      parser.error(str(e))
  env = benchmark.environment()
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  results = [benchmark.matmul_peak()]
  for name in suites:
    print(f"running suite {name} ...", flush=True)
    results += benchmark.torch_suite(args.torch) if name == "torch" else benchmark.SUITES[name]()
    # Written after every suite, so a long run that is stopped keeps what it measured.
    (out / "bench.json").write_text(benchmark.to_json(results, env))
    (out / "bench.md").write_text(benchmark.to_markdown(results, env))
  results.append(benchmark.matmul_peak())  # again at the end: the machine's load drifts
  (out / "bench.json").write_text(benchmark.to_json(results, env))
  table = benchmark.to_markdown(results, env)
  (out / "bench.md").write_text(table)
  print(table)


if __name__ == "__main__":
  main()
