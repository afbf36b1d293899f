#!/usr/bin/env python
"""`panojax-train` from a checkout (panojax/cli/train.py; `--help` for its usage)."""

import sys

from panojax.cli import train

if __name__ == "__main__":
  sys.exit(train.main())
