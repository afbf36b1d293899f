#!/usr/bin/env python
"""`panojax-check-data` from a checkout (panojax/cli/check_data.py; `--help` for its usage)."""

import sys

from panojax.cli import check_data

if __name__ == "__main__":
  sys.exit(check_data.main())
