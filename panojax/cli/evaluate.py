"""Evaluates a checkpoint on a split of any supported dataset (both protocols).

  panojax-evaluate runs/quickstart                       # its val split, latest ckpt
  panojax-evaluate runs/quickstart --split test --step best --save-predictions
  panojax-evaluate runs/x --config.data.name stanford2d3d --config.data.root /data/s2d3d
  panojax-evaluate runs/quickstart --baseline constant  # the constant-depth predictor
  panojax-evaluate runs/quickstart --lat-weighted       # also pixels weighted by cos(lat)

Prints the paper-style table and writes eval_SPLIT.json (and predictions/) into --out (default:
the workdir); existing ones are kept unless --overwrite.
"""

import argparse
import json
import sys

from panojax import cli, cpu_setup


def json_object(text: str) -> dict:
  """--data: a JSON object, e.g. '{"name": "stanford2d3d", "root": "/data/s2d3d"}'."""
  try:
    value = json.loads(text)
  except json.JSONDecodeError as e:
    raise argparse.ArgumentTypeError(f"not valid JSON ({e}): {text}") from None
  if not isinstance(value, dict):
    raise argparse.ArgumentTypeError(f"need a JSON object of config.data keys, got {text}")
  return value


def main(argv: list[str] | None = None) -> int:
  cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (nothing on GPU/TPU)
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("workdir")
  p.add_argument(
    "--split",
    default="val",
    choices=["train", "val", "test", "transfer"],
    help="transfer: the synthetic data's held-out scene family",
  )
  p.add_argument("--step", default=None, help="latest (default), best, or a step number")
  p.add_argument(
    "--data",
    type=json_object,
    default=None,
    help="JSON overrides of config.data (the same as --config.data.FIELD=VALUE)",
  )
  p.add_argument("--batch-size", type=int, default=None)
  p.add_argument("--max-images", type=int, default=None)
  p.add_argument("--save-predictions", action="store_true")
  p.add_argument(
    "--lat-weighted",
    action="store_true",
    help="also the metrics with pixels weighted by cos(latitude)",
  )
  p.add_argument(
    "--baseline",
    choices=["constant"],
    default=None,
    help="also evaluate a constant predictor (mean GT depth of 64 train images)",
  )
  p.add_argument("--out", default=None)
  p.add_argument(
    "--overwrite",
    action="store_true",
    help="replace an earlier evaluation's eval_SPLIT.json and predictions/",
  )
  from panojax import workdir as wd

  try:
    args, config = cli.parse_with_config(
      p, argv, load=lambda args: wd.load_config(wd.find_workdir(args.workdir)), only="data."
    )
  except (OSError, ValueError) as e:  # no such run, or an unreadable config.json
    print(f"{p.prog}: {e}", file=sys.stderr)
    return 1

  from absl import logging

  logging.set_verbosity(logging.WARNING)
  from panojax.training import evaluation

  try:
    result = evaluation.evaluate_workdir(
      args.workdir,
      split=args.split,
      step=args.step,
      config=config,
      data_overrides=args.data,
      batch_size=args.batch_size,
      max_images=args.max_images,
      save_predictions=args.save_predictions,
      lat_weighted=args.lat_weighted,
      baseline=args.baseline,
      out=args.out,
      overwrite=args.overwrite,
    )
  except (OSError, ValueError) as e:  # a missing run or step, existing outputs, bad data
    print(f"{p.prog}: {e}", file=sys.stderr)
    return 1
  print(result["table"])
  print(f"wrote {result['path']}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
