"""Readers on tiny fake trees written in each dataset's real layout."""

import os
import pathlib

import cv2
import numpy as np
import pytest

from panojax import io
from panojax.data import matterport3d, readers, sources, stanford2d3d, threed60
from tests import fake_datasets

RNG = np.random.default_rng(0)


@pytest.fixture(autouse=True)
def _fresh_rng():
  """Each test draws from a generator of its own: the same numbers whatever ran before it."""
  global RNG
  RNG = np.random.default_rng(0)


def _rgb(h, w):
  return fake_datasets.random_rgb(RNG, h, w)


def make_3d60(root, n=2, views=("Left_Down", "Up", "Right"), size=(16, 32)):
  return fake_datasets.write_3d60(root, RNG, n, views=views, size=size)[0]


def test_exr_round_trip(tmp_path):
  d = RNG.uniform(0.1, 9, (8, 16)).astype(np.float32)
  io.write_exr_depth(tmp_path / "d.exr", d)
  np.testing.assert_array_equal(io.read_exr_depth(tmp_path / "d.exr"), d)


@pytest.mark.parametrize(
  "shape,size", [((8, 16), (16, 32)), ((10, 20, 3), (27, 54)), ((12, 24, 2), (13, 26))]
)
def test_enlarging_wraps_around_the_seam(shape, size):
  x = RNG.uniform(size=shape).astype(np.float32)
  h, w = size
  out = io.resize(x, h, w)
  # Reference: OpenCV's bilinear resize of three copies side by side, the middle third; the
  # edge handling of OpenCV is then never reached for it.
  tiled = cv2.resize(np.concatenate([x, x, x], axis=1), (3 * w, h), interpolation=cv2.INTER_LINEAR)
  np.testing.assert_allclose(out, tiled.reshape((h, 3 * w) + shape[2:])[:, w : 2 * w], atol=1e-5)
  plain = cv2.resize(x, (w, h), interpolation=cv2.INTER_LINEAR).reshape(out.shape)
  np.testing.assert_allclose(out[:, 2:-2], plain[:, 2:-2], atol=1e-5)  # same away from it
  assert np.abs(out[:, 0] - plain[:, 0]).max() > 1e-3  # OpenCV repeats the edge
  # A yaw of one source column is a yaw of w / W output columns.
  if w % shape[1] == 0:
    k = w // shape[1]
    np.testing.assert_allclose(
      io.resize(np.roll(x, 1, axis=1), h, w), np.roll(out, k, axis=1), atol=1e-6
    )
  src = (x * 255).astype(np.uint8)
  u8 = io.resize(src, h, w)
  assert u8.dtype == np.uint8
  assert np.abs(u8 - io.resize(src.astype(np.float32), h, w)).max() <= 0.5 + 1e-4


def test_3d60_reads_views_rotations_and_masks(tmp_path):
  truth = make_3d60(tmp_path)
  split = tmp_path / "train.txt"
  # Two columns (rgb depth), a './' prefix, and a rotated entry.
  split.write_text(
    "./Matterport3D/scene0_color_0_Left_Down_0.0.png ./Matterport3D/scene0_depth_0_Left_Down_0.0.exr\n"
    "Matterport3D/scene1_color_0_Left_Down_90.0.png Matterport3D/scene1_depth_0_Left_Down_90.0.exr\n"
  )
  ds = threed60.ThreeD60(tmp_path, split, height=16, views=("Up",))
  assert len(ds) == 2
  ex = ds[0]
  rgb, depth = truth[(0, "Left_Down")]
  np.testing.assert_allclose(ex["rgb"], rgb, atol=1e-6)
  expect = np.where(np.isfinite(depth), depth, 0)
  np.testing.assert_array_equal(ex["depth"], expect)
  assert not ex["mask"][0, :3].any() and ex["mask"][1:].all()
  np.testing.assert_allclose(ex["views"][0], truth[(0, "Up")][0], atol=1e-6)
  np.testing.assert_allclose(ex["translations"], [[0, 0.26, 0]], rtol=1e-6)
  rolled = ds[1]
  np.testing.assert_allclose(
    rolled["rgb"], np.roll(truth[(1, "Left_Down")][0], 8, axis=1), atol=1e-6
  )


def test_3d60_errors_name_the_problem(tmp_path):
  make_3d60(tmp_path, n=1, views=("Left_Down",))
  split = tmp_path / "s.txt"
  split.write_text(
    "Matterport3D/scene0_color_0_Left_Down_0.0.png\n"
    "Matterport3D/missing_color_0_Left_Down_0.0.png\n"
  )
  with pytest.raises(readers.DataError, match="missing.*missing_color_0_Left_Down"):
    threed60.ThreeD60(tmp_path, split, height=16)
  split.write_text("Matterport3D/scene0_rgb.png\n")
  with pytest.raises(readers.DataError, match="not a 3D60 file name"):
    threed60.ThreeD60(tmp_path, split, height=16)
  split.write_text("Matterport3D/scene0_color_0_Left_Down_0.0.png\n")
  with pytest.raises(readers.DataError, match="Up"):
    threed60.ThreeD60(tmp_path, split, height=16, views=("Up",))
  with pytest.raises(readers.DataError, match="split list not found"):
    threed60.ThreeD60(tmp_path, tmp_path / "nope.txt", height=16)


def _truncate(path):
  path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _depth(fill):
  def write(path):
    d = io.read_exr_depth(path)
    io.write_exr_depth(path, fill(d))

  return write


FAULTS = {  # fault -> (how it is made on scene1's files, what the error says)
  "not an image": ("color", lambda p: p.write_bytes(b"not a png"), "cannot decode image"),
  "truncated PNG": ("color", _truncate, "cannot decode image"),
  "truncated EXR": ("depth", _truncate, "cannot decode"),
  "depth of another size": (
    "depth",
    _depth(lambda d: np.ones((8, 16), np.float32)),
    "depth map is 8x16, the image 16x32",
  ),
  "negative depth": ("depth", _depth(lambda d: np.where(d > 4, -d, d)), "negative depth"),
  "all-NaN depth": ("depth", _depth(lambda d: np.full_like(d, np.nan)), "no valid depth"),
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_a_bad_file_raises_with_its_path_or_is_skipped_and_counted(tmp_path, fault):
  kind, make, says = FAULTS[fault]
  make_3d60(tmp_path, n=3, views=("Left_Down",))
  split = tmp_path / "s.txt"
  split.write_text("".join(f"Matterport3D/scene{i}_color_0_Left_Down_0.0.png\n" for i in range(3)))
  bad = tmp_path / "Matterport3D" / threed60.file_of("scene1", kind, "Left_Down")
  make(bad)
  ds = threed60.ThreeD60(tmp_path, split, height=16)
  with pytest.raises(readers.DataError, match=f"example 1 .*scene1.*{says}"):
    ds[1]
  ds = threed60.ThreeD60(tmp_path, split, height=16, on_error="skip")
  ex = ds[1]
  assert ds.skipped == 1
  np.testing.assert_array_equal(ex["rgb"], ds[2]["rgb"])  # the next entry instead


def test_a_missing_file_is_named_with_its_split_list_line_or_dropped_and_counted(tmp_path):
  make_3d60(tmp_path, n=3, views=("Left_Down",))
  split = tmp_path / "s.txt"
  split.write_text(
    "# scenes\n" + "".join(f"Matterport3D/scene{i}_color_0_Left_Down_0.0.png\n" for i in range(3))
  )
  (tmp_path / "Matterport3D" / "scene1_depth_0_Left_Down_0.0.exr").unlink()
  with pytest.raises(readers.DataError, match=r"1 of 6 files are missing.*scene1_depth.*s\.txt:3"):
    threed60.ThreeD60(tmp_path, split, height=16)
  ds = threed60.ThreeD60(tmp_path, split, height=16, on_error="skip")
  assert len(ds) == 2 and ds.missing == 1
  rows = tmp_path / "mp.txt"
  rows.write_text("a.png a_depth.png\n")
  with pytest.raises(readers.DataError, match=r"a\.png \(.*mp\.txt:1\)"):
    matterport3d.Matterport3D(tmp_path, rows, height=16)


def make_stanford(root, areas=("area_1", "area_5a"), size=(16, 32), per_area=1):
  return fake_datasets.write_stanford2d3d(root, RNG, areas, size=size, per_area=per_area)


def test_stanford_units_invalid_and_nearest_resize(tmp_path):
  truth = make_stanford(
    tmp_path, areas=("area_1", "area_2", "area_3", "area_4", "area_6", "area_5a", "area_5b")
  )
  ds = stanford2d3d.Stanford2D3D(tmp_path, "test", height=16)
  assert len(ds) == 2
  ex = ds[0]
  rgb, raw = truth["area_5a"]
  np.testing.assert_allclose(ex["depth"][2:], raw[2:] / 512.0, rtol=1e-6)
  assert not ex["mask"][:2].any() and ex["mask"][2:].all()
  small = stanford2d3d.Stanford2D3D(tmp_path, "train", height=8)
  assert len(small) == 5
  d = small[0]["depth"]
  # Nearest neighbour: every output value is one of the input values (no 65535 mixing).
  src = truth["area_1"][1]
  valid_vals = set((src[src != 65535] / 512.0).astype(np.float32).tolist()) | {0.0}
  assert set(d.ravel().tolist()) <= valid_vals


def test_stanford_validation_is_held_out_of_the_training_areas(tmp_path):
  # It was the test areas (5a + 5b), so the "best" checkpoint was chosen on the test split.
  make_stanford(
    tmp_path, areas=(*stanford2d3d.TRAIN_AREAS, "area_5a", "area_5b"), size=(8, 16), per_area=12
  )
  split = {
    s: stanford2d3d.Stanford2D3D(tmp_path, s, height=8).entries for s in ("train", "val", "test")
  }
  names = {s: {pathlib.Path(rgb).name for rgb, _ in e} for s, e in split.items()}
  assert len(names["val"]) == 5 and len(names["train"]) == 5 * 11 and len(names["test"]) == 24
  assert all("office_09" in n for n in names["val"])  # the 10th of each area
  assert not names["val"] & names["train"] and not names["val"] & names["test"]
  assert all("area_5" not in n for n in names["val"] | names["train"])


def test_a_validation_list_that_is_the_test_list_is_refused(tmp_path):
  import ml_collections

  (tmp_path / "list.txt").write_text("x\n")
  cfg = ml_collections.ConfigDict(
    dict(
      name="3d60",
      root=str(tmp_path),
      train_list="list.txt",
      val_list="list.txt",
      test_list=str(tmp_path / "list.txt"),
      height=16,
      extra_views=(),
      on_error="raise",
    )
  )
  with pytest.raises(ValueError, match="data.val_list: the same file as data.test_list"):
    sources.make_source(cfg, "val")
  assert "the list list.txt" in sources.describe_validation(cfg)


def test_stanford_reads_unifuse_split_lists_and_holds_out_validation(tmp_path):
  # UniFuse's lists name "area_5a/rgb_/X_rgb.png area_5a/depth/X_depth.png", their own layout.
  truth = make_stanford(tmp_path, areas=("area_1", "area_5a"), size=(8, 16), per_area=12)
  lines = {}
  for a in ("area_1", "area_5a"):
    for rgb in sorted((tmp_path / a / "pano" / "rgb").glob("*_rgb.png")):
      depth = rgb.parent.parent / "depth" / rgb.name.replace("_rgb.png", "_depth.png")
      lines.setdefault(a, []).append(f"{rgb.relative_to(tmp_path)} {depth.relative_to(tmp_path)}")
  (tmp_path / "train.txt").write_text("\n".join(lines["area_1"]) + "\n")
  (tmp_path / "test.txt").write_text("\n".join(lines["area_5a"]) + "\n")
  import ml_collections

  cfg = ml_collections.ConfigDict(
    dict(
      name="stanford2d3d",
      root=str(tmp_path),
      train_list=str(tmp_path / "train.txt"),
      val_list="",
      test_list=str(tmp_path / "test.txt"),
      height=8,
      extra_views=(),
      on_error="raise",
    )
  )
  split = {s: sources.make_source(cfg, s) for s in ("train", "val", "test")}
  assert [len(split[s]) for s in ("train", "val", "test")] == [11, 1, 12]
  assert "office_09" in split["val"].entries[0][0]  # the 10th row is held out of training
  assert not {e[0] for e in split["val"].entries} & {e[0] for e in split["train"].entries}
  rgb, raw = truth["area_5a"]
  np.testing.assert_allclose(split["test"][0]["depth"][2:], raw[2:] / 512.0, rtol=1e-6)
  assert "every 10th panorama of the list" in sources.describe_validation(cfg)
  cfg.test_list = ""
  with pytest.raises(ValueError, match="data.test_list: not set, and the other Stanford2D3D"):
    sources.make_source(cfg, "test")


def test_stanford_missing_areas(tmp_path):
  make_stanford(tmp_path, areas=("area_1",))
  with pytest.raises(readers.DataError, match="area_2/pano/rgb"):
    stanford2d3d.Stanford2D3D(tmp_path, "train", height=16)


def test_matterport_unifuse_layout(tmp_path):
  (tmp_path / "scanA").mkdir()
  rgb = _rgb(16, 32)
  raw = RNG.integers(0, 40000, (16, 32)).astype(np.uint16)
  io.write_image(tmp_path / "scanA" / "0_rgb.png", rgb)
  io.write_depth_png(tmp_path / "scanA" / "0_depth.png", raw, scale=1.0)
  split = tmp_path / "mp3d_train.txt"
  split.write_text("scanA/0_rgb.png scanA/0_depth.png\n")
  ex = matterport3d.Matterport3D(tmp_path, split, height=16)[0]
  np.testing.assert_allclose(ex["depth"], raw / 4000.0, rtol=1e-6)
  np.testing.assert_array_equal(ex["mask"], raw > 0)
  split.write_text("scanA/0_rgb.png\n")
  with pytest.raises(readers.DataError, match="two columns"):
    matterport3d.Matterport3D(tmp_path, split, height=16)


def test_synthetic_splits_never_overlap():
  import ml_collections

  cfg = ml_collections.ConfigDict(
    dict(
      name="synthetic",
      seed=0,
      height=16,
      num_train=5,
      num_val=3,
      num_test=2,
      views=(),
      with_views=False,
    )
  )
  spans = {s: sources.make_source(cfg, s) for s in ("train", "val", "test")}
  ranges = [set(range(d.start, d.start + len(d))) for d in spans.values()]
  assert not (ranges[0] & ranges[1]) and not (ranges[0] & ranges[2]) and not (ranges[1] & ranges[2])
  cfg.name = "nope"
  with pytest.raises(ValueError, match="unknown dataset"):
    sources.make_source(cfg, "train")


def test_a_real_dataset_without_its_paths_names_the_missing_field(tmp_path):
  # It was "split list not found: ." (the empty default read as the current folder).
  import ml_collections

  cfg = ml_collections.ConfigDict(
    dict(
      name="3d60",
      root="",
      train_list="",
      val_list="",
      test_list="",
      height=16,
      extra_views=(),
      on_error="raise",
    )
  )
  with pytest.raises(ValueError, match=r"data.val_list: not set, .*--config.data.val_list="):
    sources.make_source(cfg, "val")
  cfg.name = "stanford2d3d"  # its folders give the split: it needs a root
  with pytest.raises(ValueError, match="data.root: not set"):
    sources.make_source(cfg, "train")
  cfg.root = str(tmp_path)
  with pytest.raises(readers.DataError, match="missing folders"):
    sources.make_source(cfg, "train")


def test_the_cache_serves_the_decoded_arrays_and_rereads_a_changed_file(
  tmp_path, monkeypatch, caplog
):
  make_stanford(tmp_path / "data", areas=("area_5a", "area_5b"), size=(32, 64), per_area=2)
  plain = stanford2d3d.Stanford2D3D(tmp_path / "data", "test", height=16)
  cache = tmp_path / "cache"
  first = stanford2d3d.Stanford2D3D(tmp_path / "data", "test", height=16, cache_dir=cache)
  decoded = [first[i] for i in range(4)]
  files = sorted(cache.glob("*.npz"))
  assert len(files) == 4 and not list(cache.glob(".*"))  # whole files, no temporary ones
  expect = [plain[i] for i in range(4)]
  with monkeypatch.context() as m:  # a new reader reads the cache alone
    m.setattr(io, "read_image", lambda *a, **k: pytest.fail("decoded instead of cached"))
    again = stanford2d3d.Stanford2D3D(tmp_path / "data", "test", height=16, cache_dir=cache)
    for i in range(4):
      ex = again[i]
      assert ex.keys() == expect[i].keys()
      for k in ex:
        assert ex[k].dtype == expect[i][k].dtype
        np.testing.assert_array_equal(ex[k], expect[i][k])
        np.testing.assert_array_equal(ex[k], decoded[i][k])
  other = stanford2d3d.Stanford2D3D(tmp_path / "data", "test", height=8, cache_dir=cache)
  assert other[0]["rgb"].shape == (8, 16, 3) and len(list(cache.glob("*.npz"))) == 5
  # A changed file is read again; a corrupt cache file is logged and replaced.
  rgb_path = pathlib.Path(first.entries[1][0])
  io.write_image(rgb_path, np.zeros((32, 64, 3), np.uint8))
  os.utime(rgb_path, ns=(1, 1))
  assert first[1]["rgb"].max() == 0
  for f in cache.glob("*.npz"):
    f.write_bytes(f.read_bytes()[:100])
  with caplog.at_level("WARNING", logger="panojax.data"):
    fresh = stanford2d3d.Stanford2D3D(tmp_path / "data", "test", height=16, cache_dir=cache)
    exs = [fresh[i] for i in range(4)]
  assert "is unreadable" in caplog.text
  for i in (0, 2, 3):
    np.testing.assert_array_equal(exs[i]["rgb"], decoded[i]["rgb"])
  assert exs[1]["rgb"].max() == 0


def test_an_unwritable_cache_is_logged_and_the_example_served(tmp_path, monkeypatch, caplog):
  make_stanford(tmp_path / "data", areas=("area_5a", "area_5b"))

  def full(*a, **k):
    raise OSError(28, "No space left on device")

  monkeypatch.setattr(np, "savez", full)
  with caplog.at_level("WARNING", logger="panojax.data"):
    ds = stanford2d3d.Stanford2D3D(tmp_path / "data", "test", height=16, cache_dir=tmp_path / "c")
    assert ds[0]["rgb"].shape == (16, 32, 3)
  assert "cannot write the cache file" in caplog.text and "No space left" in caplog.text
  assert not list((tmp_path / "c").iterdir())


def test_the_config_names_the_cache(tmp_path):
  make_stanford(tmp_path, areas=("area_5a", "area_5b"))
  import ml_collections

  cfg = ml_collections.ConfigDict(
    dict(
      name="stanford2d3d",
      root=str(tmp_path),
      height=16,
      on_error="raise",
      cache_dir=str(tmp_path / "c"),
    )
  )
  sources.make_source(cfg, "test")[0]
  assert len(list((tmp_path / "c").glob("Stanford2D3D-*.npz"))) == 1
  (tmp_path / "a_file").write_text("")
  cfg.cache_dir = str(tmp_path / "a_file" / "cache")
  with pytest.raises(readers.DataError, match="data.cache_dir: cannot create the folder"):
    sources.make_source(cfg, "test")


def test_check_data_lists_every_problem_by_file(tmp_path, capsys):
  from panojax.cli import check_data

  areas = (*stanford2d3d.TRAIN_AREAS, "area_5a", "area_5b")
  make_stanford(tmp_path, areas=areas, size=(8, 16), per_area=2)
  gone = next((tmp_path / "area_5a" / "pano" / "depth").glob("*_depth.png"))
  gone.unlink()  # a missing file
  bad = next((tmp_path / "area_5b" / "pano" / "rgb").glob("*_rgb.png"))
  bad.write_bytes(b"\x89PNG cut")  # an undecodable one: the second test entry left
  args = ["--config", "panodepth_stanford2d3d", f"--config.data.root={tmp_path}"]
  assert check_data.main([*args, "--config.data.height", "8", "--splits", "train", "test"]) == 1
  out = capsys.readouterr().out
  assert "train: 10 examples\n" in out
  assert "first: rgb (8, 16, 3) float32, depth (8, 16) float32, mask (8, 16) bool" in out
  assert "test: 3 examples, 1 missing files" in out and f"missing: {gone}" in out
  assert f"problem: Stanford2D3D: cannot read example 1 (('{bad}'" in out
  assert "read 3 of 3 examples: 1 problems" in out and out.rstrip().endswith("2 problems")
  clean = ["--config", "panodepth_stanford2d3d", f"--config.data.root={tmp_path}"]
  assert check_data.main([*clean, "--config.data.height=8", "--splits", "train"]) == 0
