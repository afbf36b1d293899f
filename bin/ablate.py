#!/usr/bin/env python
"""Runs ablation tables of experiments/ablations.py over their seeds, resumably, keeping each
row/seed's result in --results (committed: docs/ablations/results), then rebuilds REPORT.md.

  python bin/ablate.py --suite swl                     # a whole table, every seed
  python bin/ablate.py --suite all --max-runs 10       # a piece of the work: 10 row/seeds
  python bin/ablate.py --list

A row/seed with a result file is not run again, a partly trained one resumes from its
checkpoint in --workdir, and rows shared between tables are trained once; `--skip a,b` leaves
rows out. Each suite's time is in the report.
"""

import argparse
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from panojax import cpu_setup  # noqa: E402

cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (does nothing on GPU/TPU)


def main():
  from experiments import ablations, suites

  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--suite", action="append", choices=[*suites.SUITES, "all"])
  p.add_argument("--workdir", default="runs/ablations", help="the rows' training runs")
  p.add_argument(
    "--results",
    default="docs/ablations/results",
    help="one JSON file per row and seed (what the report is built from)",
  )
  p.add_argument("--max-runs", type=int, default=None, help="stop after this many row/seeds")
  p.add_argument("--list", action="store_true", help="print the suites and their rows")
  p.add_argument("--no-progress", action="store_true")
  p.add_argument(
    "--skip",
    default="",
    help="comma-separated rows to leave out this time "
    "(their comparisons are reported as not judged)",
  )
  args = p.parse_args()
  if args.list or not args.suite:
    for name, suite in suites.SUITES.items():
      print(f"{name}: {suite['title']}\n  rows: {', '.join(suite['rows'])}")
    return 0 if args.list else 2

  from absl import logging

  logging.set_verbosity(logging.WARNING)
  from experiments import runner

  skip = set(filter(None, args.skip.split(",")))
  if skip - set(ablations.ROWS):
    p.error(
      f"--skip: unknown rows {sorted(skip - set(ablations.ROWS))}; rows: "
      + ", ".join(ablations.ROWS)
    )
  names = list(suites.SUITES) if "all" in args.suite else args.suite
  left = args.max_runs
  for name in names:
    t0 = time.perf_counter()
    left_before = left
    n = runner.run_suite(
      name,
      suites.SUITES[name],
      ablations.row_config,
      args.workdir,
      args.results,
      skip=skip,
      max_runs=left,
      progress=not args.no_progress,
    )
    left = None if left is None else left - n
    print(f"[{name}] {n} row/seeds run in {(time.perf_counter() - t0) / 60:.1f} min")
    if left_before is not None and left <= 0:
      break
  from experiments import report

  path = report.write_report(
    args.results, suites.SUITES, ablations.ROWS, out=pathlib.Path(args.results).parent
  )
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
