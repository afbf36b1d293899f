"""Matterport3D panoramas in the UniFuse layout: a split list of "rgb depth" path pairs
(relative to the root), depth as 16-bit PNG with metres = value / 4000 (0 = invalid)."""

import pathlib

from panojax import io
from panojax.data import readers

DEPTH_SCALE = 4000.0


class Matterport3D(readers.FileDataset):
  name = "Matterport3D"

  def __init__(
    self,
    root: str | pathlib.Path,
    split_list: str | pathlib.Path,
    *,
    height: int = 256,
    max_depth: float | None = None,
    on_error: str = "raise",
    cache_dir: str | pathlib.Path | None = None,
  ):
    super().__init__(height=height, on_error=on_error, cache_dir=cache_dir)
    rows = readers.read_split_list(split_list, root)
    if len(rows[0][1]) < 2:
      raise readers.DataError(
        f"{rows[0][0]}: expected two columns (rgb depth), got {len(rows[0][1])}: {rows[0][1]}"
      )
    self.max_depth = max_depth
    self.add_entries(
      [((c[0], c[1]), where, c[:2]) for where, c in rows], f"Matterport3D ({split_list})"
    )
    self.validate()

  def load(self, entry: tuple) -> dict:
    rgb = io.read_image(entry[0])
    depth = io.read_depth_png(entry[1], scale=DEPTH_SCALE)
    return readers.finish(rgb, depth, self.height, self.max_depth)
