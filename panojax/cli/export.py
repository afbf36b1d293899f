"""panojax-export: one file to share a trained model.

  panojax-export runs/quickstart --out quickstart.safetensors              # latest step
  panojax-export runs/quickstart --step best --out best.safetensors
  panojax-export runs/quickstart --out model.jaxexport --batch-size 4      # compiled form

By the suffix of --out:
  .safetensors  the weights, the model config, the panojax version, the training resolution,
                the step and its validation metrics (`panojax.model_file`). Readable by the
                safetensors library and PyTorch; loading one runs no code.
  .jaxexport    the depth function with its weights, serialized by jax.export for the given
                platforms and batch size: runs without panojax's model code (jax only).
Both load with `panojax.inference.load_predictor(path)`. An existing --out is kept unless
--overwrite.
"""

import argparse
import pathlib
import sys

from panojax import cli, cpu_setup

SUFFIXES = (".safetensors", ".jaxexport")


def main(argv: list[str] | None = None) -> int:
  cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (nothing on GPU/TPU)
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("workdir", help="a panojax-train workdir")
  p.add_argument("--out", required=True, help=f"the file to write ({', '.join(SUFFIXES)})")
  p.add_argument("--step", default=None, help="latest (default), best, or a step number")
  p.add_argument("--resolution", type=int, default=None, help=".jaxexport: input height")
  p.add_argument("--batch-size", type=int, default=1, help=".jaxexport: images per call")
  p.add_argument(
    "--platforms", nargs="+", default=None, help=".jaxexport: cpu cuda tpu (default: all)"
  )
  p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
  args = p.parse_args(argv)
  out = pathlib.Path(args.out)
  if out.suffix not in SUFFIXES:
    p.error(f"--out {out}: the suffix says the format, one of {', '.join(SUFFIXES)}")
  if out.suffix == ".safetensors" and args.resolution is not None:
    p.error("--resolution: a .safetensors file keeps the training resolution (choose at load)")
  if out.exists() and not args.overwrite:
    p.error(f"{out} exists; --overwrite replaces it")

  from absl import logging

  logging.set_verbosity(logging.WARNING)
  from panojax import inference, model_file
  from panojax import workdir as wd

  try:
    config, graphdef, variables, step = inference.load_model(args.workdir, args.step)
    if out.suffix == model_file.SUFFIX:
      metrics = wd.eval_record(args.workdir, step)
      model_file.write(out, config, variables, step=step, metrics=metrics)
    else:
      predictor = inference.Predictor(config, graphdef, variables, step, resolution=args.resolution)
      kwargs = {"platforms": tuple(args.platforms)} if args.platforms else {}
      predictor.export(out, batch_size=args.batch_size, **kwargs)
  except cli.load_errors() as e:
    print(f"{p.prog}: {e}", file=sys.stderr)
    return 1
  size = out.stat().st_size / 2**20
  print(f"wrote {out} ({size:.1f} MiB): step {step} of {args.workdir}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
