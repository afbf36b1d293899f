#!/usr/bin/env python
"""`panojax-predict` from a checkout (panojax/cli/predict.py; `--help` for its usage)."""

import sys

from panojax.cli import predict

if __name__ == "__main__":
  sys.exit(predict.main())
