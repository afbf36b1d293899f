"""Renders a panorama from a moved camera (DIBR, stage 1 of PanoDepth), e.g. VR parallax.

  panojax-render pano.png --depth out/pano_depth.npy --translation 0 0.1 0 --out moved.png
  panojax-render pano.png --checkpoint runs/quickstart --translation 0.2 0 0 --out m.png

The translation is the new camera centre in metres (x right, y up, z forward). Depth comes
from a file (npy / exr / 16-bit png) or is predicted with --checkpoint (without either, by
the default named model). Holes (disocclusions) are black; --mask writes them as a PNG too.
"""

import argparse
import pathlib
import sys

from panojax import cli, cpu_setup


def main(argv: list[str] | None = None) -> int:
  cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (nothing on GPU/TPU)
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("image")
  p.add_argument("--depth", help="depth file (metres)")
  p.add_argument(
    "--checkpoint",
    help="predict depth with this named model, workdir or model file (neither this nor "
    "--depth: the default named model)",
  )
  p.add_argument("--translation", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"))
  p.add_argument("--tau", type=float, default=0.1)
  p.add_argument("--out", required=True)
  p.add_argument("--mask", help="also write the hole mask here")
  p.add_argument("--overwrite", action="store_true", help="replace existing output files")
  args = p.parse_args(argv)
  if args.depth is not None and args.checkpoint is not None:
    p.error("give one of --depth or --checkpoint (neither: the default named model)")
  existing = [f for f in (args.out, args.mask) if f and pathlib.Path(f).exists()]
  if existing and not args.overwrite:
    p.error(f"{existing[0]} exists; --overwrite replaces it")

  import numpy as np

  from panojax import dibr, inference, io, validate

  try:
    image = io.read_image(args.image)
    if args.depth:
      depth = io.read_depth(args.depth)
      validate.check_erp_shape(*depth.shape, f"depth file {args.depth}")  # resized below
    else:
      try:
        predictor = inference.load_predictor(cli.model_source(args.checkpoint, p.prog))
      except cli.load_errors() as e:
        raise ValueError(f"cannot load the model: {e}") from None
      depth = predictor(image)
  except (OSError, ValueError) as e:
    print(f"{p.prog}: {e}", file=sys.stderr)
    return 1
  if depth.shape != image.shape[:2]:
    depth = io.resize(depth, *image.shape[:2], nearest=True)
  view, mask = dibr.render_view(
    image, depth, np.asarray(args.translation, np.float32), tau=args.tau
  )
  io.write_image(args.out, np.asarray(view))
  if args.mask:
    io.write_image(args.mask, np.repeat(np.asarray(mask)[..., None], 3, -1))
  print(f"wrote {args.out} ({100 * (1 - float(np.mean(mask))):.1f}% holes)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
