#!/usr/bin/env python
"""`panojax-render` from a checkout (panojax/cli/render.py; `--help` for its usage)."""

import sys

from panojax.cli import render

if __name__ == "__main__":
  sys.exit(render.main())
