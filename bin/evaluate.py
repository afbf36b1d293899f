#!/usr/bin/env python
"""`panojax-evaluate` from a checkout (panojax/cli/evaluate.py; `--help` for its usage)."""

import sys

from panojax.cli import evaluate

if __name__ == "__main__":
  sys.exit(evaluate.main())
