#!/usr/bin/env python
"""`panojax-export` from a checkout (panojax/cli/export.py; `--help` for its usage)."""

import sys

from panojax.cli import export

if __name__ == "__main__":
  sys.exit(export.main())
