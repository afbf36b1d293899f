#!/usr/bin/env python
"""Writes REPORT.md for an ablation workdir (bin/ablate.py): one table per suite in the
paper's columns, the paper's numbers beside them, training-curve PNGs and, per suite, whether
the paper's ordering held here.

  python bin/report.py runs/ablations                       # -> runs/ablations/REPORT.md
  python bin/report.py runs/ablations --out docs/ablations  # the committed report
"""

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))


def main():
  p = argparse.ArgumentParser(description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("workdir")
  p.add_argument("--out", default=None, help="folder for REPORT.md and plots (default: workdir)")
  p.add_argument("--command", default=None, help="the command line to quote in the report")
  args = p.parse_args()
  from experiments import ablations, runner

  if not (pathlib.Path(args.workdir) / "rows").is_dir():
    print(f"{args.workdir}: no rows/ folder; run bin/ablate.py --workdir {args.workdir} first",
          file=sys.stderr)
    return 1
  descriptions = {k: v[0] for k, v in ablations.ROWS.items()}
  path = runner.write_report(args.workdir, ablations.SUITES, descriptions, out=args.out,
                               command=args.command)
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
