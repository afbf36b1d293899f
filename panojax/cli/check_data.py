"""panojax-check-data: checks a dataset before a long run.

  panojax-check-data --config panodepth_stanford2d3d --config.data.root /data/s2d3d
  panojax-check-data --config panodepth_3d60 --config.data.root /data/3d60 \
      --config.data.train_list lists/3d60_train.txt --splits train --max-examples 500

Builds each split's source as training does and prints its size, the first example's shapes
and depth range, then reads every example (or the first --max-examples) and lists each
problem by file: missing files, undecodable images, a depth map of another size, negative or
no valid depth. Exit status 1 if there was any problem.
"""

import argparse
import sys
from collections.abc import Callable

import ml_collections

from panojax import cli, cpu_setup


def describe(ex: dict) -> str:
  """One line: the shapes and dtypes of an example, its valid depth range and coverage."""
  depth, mask = ex["depth"], ex["mask"]
  shapes = ", ".join(f"{k} {tuple(v.shape)} {v.dtype}" for k, v in ex.items())
  valid = depth[mask]
  span = f"{valid.min():.3g}-{valid.max():.3g} m" if valid.size else "none"
  return f"{shapes}; valid depth {span} on {100 * mask.mean():.1f}% of the pixels"


def check_split(
  cfg: ml_collections.ConfigDict,
  split: str,
  max_examples: int | None,
  out: Callable[[str], None] = print,
) -> int:
  """Prints one split's report; returns its number of problems."""
  from panojax.data import readers, sources

  lenient = cfg.copy_and_resolve_references()
  lenient.on_error = "skip"  # drop the entries with missing files, and list them below
  try:
    source = sources.make_source(lenient, split)
  except (OSError, ValueError) as e:
    out(f"{split}: cannot build the source: {e}")
    return 1
  missing = list(getattr(source, "missing_files", []))
  out(f"{split}: {len(source)} examples" + (f", {len(missing)} missing files" if missing else ""))
  for name in missing:
    out(f"  missing: {name}")
  out(f"  first: {describe(source[0])}")
  if not isinstance(source, readers.FileDataset):
    out("  (generated examples: no files to check)")
    return len(missing)
  n = len(source) if max_examples is None else min(max_examples, len(source))
  found = 0
  for e in source.problems(range(n)):
    found += 1
    out(f"  problem: {e}")
  out(f"  read {n} of {len(source)} examples: {found} problems")
  return len(missing) + found


def main(argv: list[str] | None = None) -> int:
  cpu_setup.apply()
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("--config", default="quickstart", help="a packaged config or a config file")
  p.add_argument("--splits", nargs="+", default=["train", "val", "test"])
  p.add_argument("--max-examples", type=int, default=None, help="read only the first N")
  args, config = cli.parse_with_config(p, argv)
  print(f"{config.data.name} at height {config.data.height} ({args.config})")
  problems = sum(check_split(config.data, s, args.max_examples) for s in args.splits)
  print(f"{problems} problems")
  return 1 if problems else 0


if __name__ == "__main__":
  sys.exit(main())
