"""The embedded dataset: procedural indoor scenes, ray cast exactly into ERP (numpy).

Scenes come from a world (`WORLDS`): "basic", one rectangular room of boxes, cylinders and
spheres with value-noise textures and white point lights (what the committed ablations train
on); "varied", the broader training world (`world/varied.py`: rooms of several layouts,
furniture, thin objects and clutter, five texture families, coloured point, directional and
ambient light, any camera yaw); and "transfer", a held-out family used only for evaluation
(`world/transfer.py`: other layouts, textures and lights, sharing no sampling code with the
training worlds). Scenes are deterministic in (world, seed, index), and `world.raycast`
renders any of them exactly from any camera centre.
"""

from collections.abc import Sequence

import numpy as np

from panojax.data.world import basic, transfer, varied
from panojax.data.world.raycast import Scene, render_scene

WORLDS = {"basic": basic.make_scene, "varied": varied.make_scene, "transfer": transfer.make_scene}
TRAIN_WORLDS = ("basic", "varied")  # what data.world may name: "transfer" is for evaluation
make_scene = basic.make_scene  # today's world, by its former name

__all__ = ["TRAIN_WORLDS", "WORLDS", "Scene", "SyntheticScenes", "make_scene", "render_scene"]


class SyntheticScenes:
  """Random-access procedural panoramas (a grain data source: `__len__`, `__getitem__`).

  Example i is scene (seed, start + i) of `world`. Each example is a dict of numpy arrays:
    rgb [H, W, 3] float32, depth [H, W] float32 metres, mask [H, W] bool,
    and with `translations` (metres, [M, 3]) also
    views [M, H, W, 3], view_depths [M, H, W], translations [M, 3].
  """

  def __init__(
    self,
    *,
    seed: int = 0,
    height: int = 256,
    width: int = 512,
    start: int = 0,
    length: int = 1000,
    translations: Sequence[Sequence[float]] | np.ndarray = (),
    doorway_probability: float = 0.5,
    world: str = "basic",
  ):
    if width != 2 * height:
      raise ValueError(f"height, width: need W == 2H, got {height}x{width}")
    if length < 1 or start < 0:
      raise ValueError(f"start, length: need start >= 0 and length >= 1, got {start}, {length}")
    self.seed, self.height, self.width = seed, height, width
    self.start, self.length = start, length
    self.translations = np.asarray(translations, np.float32).reshape(-1, 3)
    self.doorway_probability = doorway_probability
    if world not in WORLDS:
      raise ValueError(f"world: expected one of {sorted(WORLDS)}, got {world!r}")
    self.world = world

  def scene(self, index: int) -> Scene:
    """The scene of example `index`."""
    if self.world == "basic":
      return basic.make_scene(
        self.seed, self.start + index, doorway_probability=self.doorway_probability
      )
    return WORLDS[self.world](self.seed, self.start + index)

  def __len__(self):
    return self.length

  def __getitem__(self, index):
    index = int(index)
    if not 0 <= index < self.length:
      raise IndexError(f"index {index} out of range for {self.length} synthetic scenes")
    scene = self.scene(index)
    rgb, depth = render_scene(scene, self.height, self.width)
    out = {"rgb": rgb, "depth": depth, "mask": depth > 0}
    if len(self.translations):
      views = [render_scene(scene, self.height, self.width, t) for t in self.translations]
      out["views"] = np.stack([v[0] for v in views])
      out["view_depths"] = np.stack([v[1] for v in views])
      out["translations"] = self.translations.copy()
    return out

  def __repr__(self):
    return (
      f"SyntheticScenes({self.world}, seed={self.seed}, {self.height}x{self.width}, "
      f"indices [{self.start}, {self.start + self.length}), "
      f"{len(self.translations)} extra views)"
    )
