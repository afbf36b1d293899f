"""panojax-predict: depth for your own panoramas from a trained model.

  panojax-predict pano.jpg --out depth_out       # the default named model (--list-models)
  panojax-predict photos/ more/*.jpg --checkpoint runs/quickstart --out depth_out
  panojax-predict pano.png --checkpoint model.safetensors --out o --formats npy png16 exr \
      color ply views panel --ply-stride 1 --ply-max-depth 6 --png16-scale 512 --cmap viridis

Inputs are files, globs or folders (with their subfolders; hidden ones and --out are skipped);
the outputs mirror the inputs' tree under --out. A video file (mp4, mov, avi, mkv, webm) named
as an input gives NAME_depth.mp4, its frames' colour-mapped depth, and with npy
NAME_frames/NNNNNN_depth.npy; frames go through the model in batches of --batch-size, each on
its own (no temporal smoothing). Formats: npy (float32 metres), png16 (16-bit,
value / --png16-scale metres, with a .json sidecar that names the scale), exr (float metres),
color (colour-mapped PNG with a colour bar in metres), ply (binary coloured point cloud),
glb and obj (a coloured triangle mesh of the ERP grid, every --mesh-stride pixels, cut where
neighbours' depths jump by more than --mesh-max-jump; the seam closed, the poles open; needs
the mesh extra), views (the synthesised novel views), panel (side by side). Images that are
not 2:1 are refused unless --allow-resize (pads to 2:1). Existing outputs are kept unless
--overwrite. Exit code 1 if the model cannot be loaded or any input failed (an unreadable or
non-2:1 image, a missing file, a folder or a glob with no image); the others are still
predicted.
"""

import argparse
import sys

from panojax import cli, cpu_setup
from panojax import predict as predict_lib


def main(argv: list[str] | None = None) -> int:
  cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (nothing on GPU/TPU)
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("inputs", nargs="*")
  p.add_argument(
    "--checkpoint",
    help="a named model (--list-models; default: the default one), a panojax-train workdir, "
    "a panojax-export .safetensors or .jaxexport file",
  )
  p.add_argument("--list-models", action="store_true", help="print the named models, and exit")
  p.add_argument("--out")
  p.add_argument("--step", default=None, help="latest (default), best, or a step number")
  p.add_argument("--resolution", type=int, default=None, help="model input height")
  p.add_argument("--formats", nargs="+", default=["npy", "color"])
  p.add_argument("--batch-size", type=int, default=1, help="images per jitted call")
  p.add_argument("--cmap", default="turbo", help="colour map of color and panel outputs")
  p.add_argument(
    "--png16-scale",
    type=int,
    default=1000,
    choices=predict_lib.PNG16_SCALES,
    help="png16 units: value / scale metres (1000: mm; 512: Stanford2D3D; 4000: Matterport3D)",
  )
  p.add_argument("--ply-stride", type=int, default=2)
  p.add_argument("--ply-max-depth", type=float, default=None)
  p.add_argument("--mesh-stride", type=int, default=2, help="glb, obj: a vertex every N pixels")
  p.add_argument(
    "--mesh-max-jump",
    type=float,
    default=0.1,
    help="glb, obj: cut a triangle whose depths differ by more, relatively (max/min - 1)",
  )
  p.add_argument("--allow-resize", action="store_true")
  p.add_argument(
    "--max-pixels",
    type=int,
    default=predict_lib.MAX_IMAGE_PIXELS,
    help="refuse an image that declares more pixels, before decoding it (default: 16384x8192)",
  )
  p.add_argument("--overwrite", action="store_true")
  p.add_argument("--no-progress", action="store_true")
  args = p.parse_args(argv)
  if args.list_models:
    from panojax import pretrained

    print(pretrained.describe())
    return 0
  if not args.inputs or not args.out:
    p.error("give the inputs and --out (or --list-models)")

  from absl import logging

  logging.set_verbosity(logging.WARNING)
  from panojax import inference

  try:  # checked before the checkpoint is loaded
    opts = predict_lib.Options(
      formats=tuple(args.formats),
      overwrite=args.overwrite,
      allow_resize=args.allow_resize,
      ply_stride=args.ply_stride,
      ply_max_depth=args.ply_max_depth,
      cmap=args.cmap,
      png16_scale=args.png16_scale,
      batch_size=args.batch_size,
      max_pixels=args.max_pixels,
      mesh_stride=args.mesh_stride,
      mesh_max_jump=args.mesh_max_jump,
    )
  except ValueError as e:
    p.error(str(e))
  try:
    predictor = inference.load_predictor(
      cli.model_source(args.checkpoint, p.prog), step=args.step, resolution=args.resolution
    )
  except cli.load_errors() as e:
    print(f"{p.prog}: cannot load the model: {e}", file=sys.stderr)
    return 1
  report = predict_lib.predict_files(
    predictor, args.inputs, args.out, opts, progress=not args.no_progress
  )
  print(f"written {len(report['written'])} files to {args.out}")
  if report["skipped_existing"]:
    print(
      f"kept existing outputs of {len(report['skipped_existing'])} images (--overwrite to replace)"
    )
  for path, reason in report["failed"]:
    print(f"FAILED {path}: {reason}", file=sys.stderr)
  print(f"{len(report['failed'])} failed")
  return 1 if report["failed"] else 0


if __name__ == "__main__":
  sys.exit(main())
