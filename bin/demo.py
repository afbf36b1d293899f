#!/usr/bin/env python
"""`panojax-demo` from a checkout (panojax/cli/demo.py; `--help` for its usage)."""

import sys

from panojax.cli import demo

if __name__ == "__main__":
  sys.exit(demo.main())
