#!/usr/bin/env python
"""Runs an ablation table of experiments/ablations.py: trains its unfinished rows, evaluates each on
the held-out synthetic test split (both protocols), then refreshes REPORT.md.

  python bin/ablate.py --suite swl --workdir runs/ablations
  python bin/ablate.py --suite all --workdir runs/ablations     # every table, in order
  python bin/ablate.py --list

Resumable: a finished row (rows/NAME/row.json) is not re-run, a partly trained row resumes
from its checkpoint, and rows shared between tables are trained once; `--skip a,b` leaves rows
out. Time here (2 cores), in the order of `all`, each row counted in the first suite that
trains it: stages 18.9 min (4 rows), swl 13.0, cascade 17.7, directions 17.9, sampling 10.5,
warp 0 (its rows are shared): 78 min in all. A one-level stereo row takes 3-4 min, a
two-level one 4-6.5, a whole-pipeline row 6.5-8.
"""

import argparse
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from panojax import cpu_setup  # noqa: E402

cpu_setup.apply()    # XLA:CPU's process settings, before jax starts (does nothing on GPU/TPU)


def main():
  from experiments import ablations

  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--suite", action="append", choices=[*ablations.SUITES, "all"])
  p.add_argument("--workdir", default="runs/ablations")
  p.add_argument("--list", action="store_true", help="print the suites and their rows")
  p.add_argument("--no-progress", action="store_true")
  p.add_argument("--skip", default="", help="comma-separated rows to leave out this time "
                 "(their comparisons are reported as not judged)")
  args = p.parse_args()
  if args.list or not args.suite:
    for name, suite in ablations.SUITES.items():
      print(f"{name}: {suite['title']}\n  rows: {', '.join(suite['rows'])}")
    return 0 if args.list else 2

  from absl import logging
  logging.set_verbosity(logging.WARNING)
  from experiments import runner

  skip = set(filter(None, args.skip.split(",")))
  if skip - set(ablations.ROWS):
    p.error(f"--skip: unknown rows {sorted(skip - set(ablations.ROWS))}; rows: "
            + ", ".join(ablations.ROWS))
  names = list(ablations.SUITES) if "all" in args.suite else args.suite
  descriptions = {k: v[0] for k, v in ablations.ROWS.items()}
  for name in names:
    t0 = time.perf_counter()
    runner.run_suite(name, ablations.SUITES[name], ablations.row_config, args.workdir,
                       progress=not args.no_progress, skip=skip)
    print(f"[{name}] finished in {(time.perf_counter() - t0) / 60:.1f} min")
  path = runner.write_report(args.workdir, ablations.SUITES, descriptions)
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
