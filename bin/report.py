#!/usr/bin/env python
"""Rebuilds docs/ablations/REPORT.md and its figures from the committed results, without
training: the same REPORT.md for the same results (figures need the `report` extra).

  python bin/report.py                                   # docs/ablations/results -> REPORT.md
  python bin/report.py --results runs/mine/results --out runs/mine
"""

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))


def main():
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument(
    "--results",
    default="docs/ablations/results",
    help="the folder of per-row, per-seed result files (bin/ablate.py --results)",
  )
  p.add_argument(
    "--out",
    default=None,
    help="folder for REPORT.md and figures (default: the results folder's parent)",
  )
  args = p.parse_args()
  from experiments import ablations, report, suites

  if not pathlib.Path(args.results).is_dir():
    print(
      f"{args.results}: no results folder; run bin/ablate.py --results {args.results}",
      file=sys.stderr,
    )
    return 1
  path = report.write_report(args.results, suites.SUITES, ablations.ROWS, out=args.out)
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
