"""Builds the data source named by a config (`config.data`), for every supported dataset."""

import pathlib
from collections.abc import Sequence

import ml_collections
import numpy as np

from panojax.data import synthetic

SPLITS = ("train", "val", "test")
TRANSFER = "transfer"  # the synthetic data's held-out world, for evaluation only


def check_split(split: str, *, synthetic: bool = False) -> None:
  if split == TRANSFER and not synthetic:
    raise ValueError(
      "split transfer: the held-out scene family of the embedded synthetic data "
      "(data.name=synthetic); a real dataset has train, val and test"
    )
  if split not in SPLITS and split != TRANSFER:
    raise ValueError(f"split: expected train, val, test or transfer, got {split!r}")


VIEWS_FROM = ("render", "dibr")


class DibrViews:
  """A source whose extra views are DIBR renders of its reference image from its ground-truth
  depth (`dibr.render_views`, holes black) instead of exact renders: the paper's setting for
  its view ablations, and an upper bound for views synthesised from a predicted depth."""

  def __init__(self, source: Sequence[dict]):
    import jax

    from panojax import dibr

    self.source = source
    self._render = jax.jit(dibr.render_views)

  def __len__(self):
    return len(self.source)

  def __getitem__(self, index):
    ex = dict(self.source[index])
    views, _ = self._render(ex["rgb"], ex["depth"], ex["translations"])
    ex["views"] = np.asarray(views)
    return ex


def check_world(cfg: ml_collections.ConfigDict) -> str:
  """`data.world` of a synthetic config (default "basic"); ValueError for one that is not a
  training world (`synthetic.TRAIN_WORLDS`)."""
  world = cfg.get("world", "basic")
  if world not in synthetic.TRAIN_WORLDS:
    raise ValueError(
      f"data.world: expected one of {synthetic.TRAIN_WORLDS}, got {world!r} (the transfer "
      "world is for evaluation only: --split transfer)"
    )
  return world


def synthetic_split(cfg: ml_collections.ConfigDict, split: str) -> Sequence[dict]:
  """Train / val / test index ranges of `data.world` that never overlap: [0, n_train), then
  val, then test; "transfer" is `data.num_transfer` scenes (default: as many as test) of the
  held-out transfer world, whatever the training world."""
  check_split(split, synthetic=True)
  world = check_world(cfg)
  n = {"train": cfg.num_train, "val": cfg.num_val, "test": cfg.num_test}
  n[TRANSFER] = cfg.get("num_transfer", 0) or cfg.num_test
  start = {"train": 0, "val": cfg.num_train, "test": cfg.num_train + cfg.num_val, TRANSFER: 0}
  views = np.asarray(cfg.views, np.float32).reshape(-1, 3)
  source = synthetic.SyntheticScenes(
    seed=cfg.seed,
    height=cfg.height,
    width=2 * cfg.height,
    start=start[split],
    length=n[split],
    translations=views if cfg.with_views else (),
    world=TRANSFER if split == TRANSFER else world,
  )
  views_from = cfg.get("views_from", "render")
  if views_from not in VIEWS_FROM:
    raise ValueError(f"data.views_from: expected one of {VIEWS_FROM}, got {views_from!r}")
  return DibrViews(source) if cfg.with_views and views_from == "dibr" else source


# The field each real dataset cannot do without: the split lists may hold absolute paths (then
# no root is needed); Stanford2D3D's folders give the split.
_NEEDS = {"3d60": "{split}_list", "matterport3d": "{split}_list", "stanford2d3d": "root"}


def _require(cfg, key):
  """Raises for a config.data field the dataset needs but that is not set (an empty string)."""
  if not cfg[key]:
    raise ValueError(
      f"data.{key}: not set, and the {cfg.name} dataset needs it (--config.data.{key}=...)"
    )


def describe_validation(cfg: ml_collections.ConfigDict) -> str:
  """What the "val" split of `cfg` is: the split that evaluations during training, and so the
  "best" checkpoint, are chosen on (never the test split)."""
  if cfg.name == "synthetic":
    return (
      f"synthetic scenes {cfg.num_train}-{cfg.num_train + cfg.num_val - 1}, disjoint "
      "from the train and test scenes"
    )
  if cfg.name == "stanford2d3d" and not cfg.val_list:
    from panojax.data import stanford2d3d

    where = f"the list {cfg.train_list}" if cfg.train_list else "the training areas"
    return (
      f"every {stanford2d3d.VAL_EVERY}th panorama of {where}, held out of "
      "training (the test split is not used)"
    )
  return f"the list {cfg.val_list}"


def make_source(cfg: ml_collections.ConfigDict, split: str) -> Sequence[dict]:
  """The random-access source for `split` of `cfg.name` (synthetic | 3d60 | stanford2d3d |
  matterport3d)."""
  name = cfg.name
  if name == "synthetic":
    return synthetic_split(cfg, split)
  check_split(split)
  if name not in _NEEDS:
    raise ValueError(
      f"data.name: unknown dataset {name!r} (synthetic, 3d60, stanford2d3d, matterport3d)"
    )
  _require(cfg, _NEEDS[name].format(split=split))
  if (
    split == "val"
    and name in ("3d60", "matterport3d")
    and cfg.test_list
    and (
      pathlib.Path(cfg.root, cfg.val_list).resolve()
      == pathlib.Path(cfg.root, cfg.test_list).resolve()
    )
  ):
    raise ValueError(
      f"data.val_list: the same file as data.test_list ({cfg.val_list}): the "
      "best checkpoint would be chosen on the test split. Hold out a validation "
      "list from the training list"
    )
  common = dict(height=cfg.height, on_error=cfg.on_error, cache_dir=cfg.get("cache_dir") or None)
  if name == "3d60":
    from panojax.data import threed60

    return threed60.ThreeD60(cfg.root, cfg[f"{split}_list"], views=tuple(cfg.extra_views), **common)
  if name == "stanford2d3d":
    from panojax.data import stanford2d3d

    lists = {s: cfg.get(f"{s}_list", "") for s in ("train", "val", "test")}
    hold_out = split in ("train", "val") and bool(lists["train"]) and not lists["val"]
    split_list = lists["train"] if hold_out else lists[split]
    if any(lists.values()) and not split_list:
      raise ValueError(
        f"data.{split}_list: not set, and the other Stanford2D3D splits come from lists "
        "(give every split's list, or none to read the area folders)"
      )
    return stanford2d3d.Stanford2D3D(
      cfg.root, split, split_list=split_list or None, hold_out=hold_out, **common
    )
  from panojax.data import matterport3d

  return matterport3d.Matterport3D(cfg.root, cfg[f"{split}_list"], **common)
