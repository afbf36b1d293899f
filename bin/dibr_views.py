#!/usr/bin/env python
"""Renders a procedural scene, synthesises the three default novel views by DIBR from its
ground-truth depth, and writes a PNG panel: input, depth, and each view next to the exactly
rendered one.

  python bin/dibr_views.py --out views.png [--seed 0 --index 0 --height 256]
"""

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from panojax import cpu_setup  # noqa: E402

cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (does nothing on GPU/TPU)


def main():
  parser = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument("--out", default="demo.png")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--index", type=int, default=0)
  parser.add_argument("--height", type=int, default=256)
  parser.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
  args = parser.parse_args()
  if pathlib.Path(args.out).exists() and not args.overwrite:
    parser.error(f"{args.out} exists; --overwrite replaces it")

  import numpy as np

  from panojax import dibr, io, viz
  from panojax.data import synthetic

  baselines = (-0.24, 0.24, 0.4)
  ts = np.asarray(dibr.vertical_translations(baselines))
  ds = synthetic.SyntheticScenes(
    seed=args.seed,
    height=args.height,
    width=2 * args.height,
    start=args.index,
    length=1,
    translations=ts,
  )
  ex = ds[0]
  views, masks = dibr.render_views(ex["rgb"], ex["depth"], ts)
  tiles = [("input", ex["rgb"]), ("depth (GT)", viz.colorize_depth(ex["depth"]))]
  for b, v, m, gt in zip(baselines, np.asarray(views), np.asarray(masks), ex["views"], strict=True):
    err = np.abs(v - gt).mean(-1)
    tiles += [(f"DIBR b={b:+.2f} m", v), (f"rendered b={b:+.2f} m", gt)]
    print(
      f"baseline {b:+.2f} m: holes {100 * (1 - m.mean()):.1f}%, "
      f"mean |DIBR - render| on valid pixels {err[m > 0].mean():.4f}"
    )
  io.write_image(args.out, viz.panel(tiles, columns=2))
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
