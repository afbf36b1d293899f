"""3D60 (360D and the Omnidirectional Stereo Dataset) reader.

Layout (docs/design.md, section 5): `*_color_0_{Left_Down,Right,Up}_0.0.png` and
`*_depth_0_{...}_0.0.exr` (metres, single channel), 512x256. Split lists in circulation give one
path per line or several columns (rgb, depth, ...); a rotation suffix other than `_0.0`
(e.g. `_90.0`) means "the `_0.0` file rolled by that yaw": +theta degrees rolls the panorama
by round(theta / 360 W) columns to the right (increasing longitude).

Extra views for the stereo ablations: "Up" sits 0.26 m above Left_Down (translation (0, 0.26,
0)); "Right" 0.26 m to its right ((0.26, 0, 0)).
"""

import pathlib
import re
from collections.abc import Sequence

import numpy as np

from panojax import io
from panojax.data import readers

VIEWS = {"Up": (0.0, 0.26, 0.0), "Right": (0.26, 0.0, 0.0)}
_NAME = re.compile(
  r"^(?P<prefix>.*)_(?P<kind>color|depth)_0_(?P<view>Left_Down|Right|Up)_"
  r"(?P<angle>-?[0-9.]+)\.(?P<ext>png|exr)$"
)


def parse(path: str, where: str = "") -> tuple[str, str, float]:
  """(prefix, view, angle) of a 3D60 file name, or DataError (naming `where` it was read)."""
  m = _NAME.match(str(path))
  if not m:
    raise readers.DataError(
      f"{where + ': ' if where else ''}not a 3D60 file name: {path} "
      "(expected *_color_0_Left_Down_0.0.png or *_depth_0_Left_Down_0.0.exr)"
    )
  return m["prefix"], m["view"], float(m["angle"])


def file_of(prefix: str, kind: str, view: str) -> str:
  return f"{prefix}_{kind}_0_{view}_0.0.{'png' if kind == 'color' else 'exr'}"


class ThreeD60(readers.FileDataset):
  name = "3D60"

  def __init__(
    self,
    root: str | pathlib.Path,
    split_list: str | pathlib.Path,
    *,
    height: int = 256,
    views: Sequence[str] = (),
    on_error: str = "raise",
    max_depth: float | None = None,
    cache_dir: str | pathlib.Path | None = None,
  ):
    super().__init__(height=height, on_error=on_error, cache_dir=cache_dir)
    for v in views:
      if v not in VIEWS:
        raise ValueError(f"views: expected names from {sorted(VIEWS)}, got {v!r}")
    self.views = tuple(views)
    self.max_depth = max_depth
    rows = []
    for where, cols in readers.read_split_list(split_list, root):
      prefix, view, angle = parse(cols[0], where)
      if view != "Left_Down":
        raise readers.DataError(
          f"{where}: entries must be Left_Down (the reference view), got {cols[0]}"
        )
      files = [
        file_of(prefix, kind, v) for v in ("Left_Down",) + self.views for kind in ("color", "depth")
      ]
      rows.append(((prefix, angle), where, files))
    self.add_entries(rows, f"3D60 ({split_list})")
    self.translations = np.asarray([VIEWS[v] for v in self.views], np.float32).reshape(-1, 3)
    self.validate()

  def _read(self, prefix, view, angle):
    rgb = io.read_image(file_of(prefix, "color", view))
    depth = io.read_exr_depth(file_of(prefix, "depth", view))
    ex = readers.finish(rgb, depth, self.height, self.max_depth)
    if angle:
      k = int(round(angle / 360.0 * ex["rgb"].shape[1]))
      ex = {key: np.roll(v, k, axis=1) for key, v in ex.items()}
    return ex

  def load(self, entry: tuple) -> dict:
    prefix, angle = entry
    ex = self._read(prefix, "Left_Down", angle)
    if self.views:
      extra = [self._read(prefix, v, angle) for v in self.views]
      ex["views"] = np.stack([e["rgb"] for e in extra])
      ex["view_depths"] = np.stack([e["depth"] for e in extra])
      ex["translations"] = self.translations.copy()
    return ex
