"""Stanford2D3D panoramas: `area_N/pano/rgb/*_rgb.png` + `area_N/pano/depth/*_depth.png`,
or the published split lists (UniFuse's `stanford2d3d_{train,test}.txt`: "rgb depth" paths per
line, relative to the root, in whatever layout they name).

Depth is uint16, metres = value / 512, 65535 = invalid. The official fold 1: areas 1, 2, 3, 4
and 6 train, 5a + 5b test (373 panoramas). Model selection never sees the test areas: "val" is
every `VAL_EVERY`-th panorama of each training area (by sorted file name, the 10th, 20th, ...),
held out of "train" (common code selects on the test areas; we don't). With split lists and
no validation list, "val" is likewise every `VAL_EVERY`-th row of the training list.
Images are resized to (height, 2 height): RGB by area averaging, depth by nearest neighbour (an
area or linear resize would mix the invalid 65535 into valid pixels). The blank top and bottom
rows of the panoramas have invalid depth, so they stay masked.
"""

import pathlib
from collections.abc import Sequence

from panojax import io
from panojax.data import readers

TRAIN_AREAS = ("area_1", "area_2", "area_3", "area_4", "area_6")
FOLD1 = {"train": TRAIN_AREAS, "val": TRAIN_AREAS, "test": ("area_5a", "area_5b")}
VAL_EVERY = 10
DEPTH_SCALE = 512.0
INVALID = 65535


class Stanford2D3D(readers.FileDataset):
  name = "Stanford2D3D"

  def __init__(
    self,
    root: str | pathlib.Path,
    split: str,
    *,
    split_list: str | pathlib.Path | None = None,
    hold_out: bool = False,
    height: int = 256,
    areas: Sequence[str] | None = None,
    on_error: str = "raise",
    cache_dir: str | pathlib.Path | None = None,
  ):
    """split_list: read the entries from this list instead of the area folders; hold_out: the
    list is the training list, and `split` ("train" or "val") takes its held-out rows or the
    others."""
    super().__init__(height=height, on_error=on_error, cache_dir=cache_dir)
    root = pathlib.Path(root)
    if split_list:
      self._from_list(root, split, split_list, hold_out)
      return
    if split not in FOLD1 and areas is None:
      raise ValueError(f"split: expected one of {sorted(FOLD1)}, got {split!r}")
    areas = areas or FOLD1[split]
    missing = [a for a in areas if not (root / a / "pano" / "rgb").is_dir()]
    if missing:
      raise readers.DataError(
        f"Stanford2D3D at {root}: missing folders "
        f"{readers._first(str(root / a / 'pano' / 'rgb') for a in missing)}"
        " (expected area_N/pano/rgb and area_N/pano/depth)"
      )
    rows = []
    for a in areas:
      for i, rgb in enumerate(sorted((root / a / "pano" / "rgb").glob("*_rgb.png"))):
        held_out = i % VAL_EVERY == VAL_EVERY - 1
        if split in ("train", "val") and held_out != (split == "val"):
          continue
        depth = root / a / "pano" / "depth" / rgb.name.replace("_rgb.png", "_depth.png")
        rows.append(((str(rgb), str(depth)), None, [str(rgb), str(depth)]))
    self.add_entries(rows, f"Stanford2D3D ({split})")
    self.validate()

  def _from_list(self, root, split, split_list, hold_out):
    rows = readers.read_split_list(split_list, root)
    if len(rows[0][1]) < 2:
      raise readers.DataError(
        f"{rows[0][0]}: expected two columns (rgb depth), got {len(rows[0][1])}: {rows[0][1]}"
      )
    if hold_out:
      if split not in ("train", "val"):
        raise ValueError(f"hold_out: splits train and val only, got {split!r}")
      held = lambda i: i % VAL_EVERY == VAL_EVERY - 1
      rows = [r for i, r in enumerate(rows) if held(i) == (split == "val")]
    self.add_entries(
      [((c[0], c[1]), where, c[:2]) for where, c in rows], f"Stanford2D3D ({split_list})"
    )
    self.validate()

  def load(self, entry: tuple) -> dict:
    rgb_path, depth_path = entry
    rgb = io.read_image(rgb_path)
    depth = io.read_depth_png(depth_path, scale=DEPTH_SCALE, invalid=INVALID)
    return readers.finish(rgb, depth, self.height)
