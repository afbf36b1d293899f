import os
import signal
import time

import numpy as np
import pytest

from panojax.data import pipeline, synthetic
from tests import reference as ref


@pytest.fixture(scope="module")
def source():
  return synthetic.SyntheticScenes(
    seed=1, height=16, width=32, length=6, translations=[(0, 0.24, 0), (0, -0.24, 0)]
  )


def batches(source, seed, n=3, augment=None):
  it = pipeline.to_iterator(
    pipeline.train_dataset(source, batch_size=2, seed=seed, augment=augment)
  )
  return [next(it) for _ in range(n)]


def test_same_seed_same_batches_different_seed_different(source):
  a, b, c = batches(source, 0), batches(source, 0), batches(source, 1)
  for x, y in zip(a, b, strict=True):
    np.testing.assert_array_equal(x["rgb"], y["rgb"])
  assert any(not np.array_equal(x["rgb"], y["rgb"]) for x, y in zip(a, c, strict=True))
  assert a[0]["rgb"].shape == (2, 16, 32, 3) and a[0]["views"].shape == (2, 2, 16, 32, 3)


def test_training_images_cross_as_uint8_rounded(source):
  """No augmentation: each batch image is round(255 x) of an example's; the rest unchanged."""
  batch = batches(source, 0, n=1)[0]
  assert batch["rgb"].dtype == np.uint8 and batch["views"].dtype == np.uint8
  assert batch["depth"].dtype == np.float32
  for i in range(len(batch["rgb"])):
    j = next(j for j in range(len(source)) if np.array_equal(source[j]["depth"], batch["depth"][i]))
    np.testing.assert_array_equal(batch["rgb"][i], np.round(255 * source[j]["rgb"]))
    np.testing.assert_array_equal(batch["views"][i], np.round(255 * source[j]["views"]))
  decoded = np.arange(256, dtype=np.uint8).reshape(1, 16, 16, 1)[..., [0, 0, 0]]
  as_read = decoded.astype(np.float32) / 255  # as the readers give an 8-bit file
  np.testing.assert_array_equal(pipeline.to_wire({"rgb": as_read})["rgb"], decoded)
  as_read[0, 3, 4, 1] = np.nan  # not a black pixel: an error
  with pytest.raises(ValueError, match="rgb has 1 non-finite values"):
    pipeline.to_wire({"rgb": as_read})


def test_the_iterator_reads_a_bounded_number_of_batches_ahead():
  """A step slower than decoding does not let the pipeline buffer the dataset in memory."""
  import time

  class Counting:
    def __init__(self):
      self.reads = 0

    def __len__(self):
      return 64

    def __getitem__(self, i):
      self.reads += 1
      return {"depth": np.zeros((4, 8), np.float32)}

  for prefetch in (1, 2):
    src = Counting()
    it = pipeline.to_iterator(pipeline.train_dataset(src, batch_size=2, seed=0), prefetch=prefetch)
    next(it)
    time.sleep(0.5)  # a slow step: the threads could read on
    assert src.reads <= 2 * (1 + prefetch + 1), (prefetch, src.reads)
    assert next(it)["depth"].shape == (2, 4, 8)
  with pytest.raises(ValueError, match="prefetch: need >= 1"):
    pipeline.to_iterator(pipeline.train_dataset(Counting(), batch_size=2, seed=0), prefetch=0)


def test_iterator_state_resumes_exactly(source):
  ds = pipeline.train_dataset(source, batch_size=2, seed=0, augment=pipeline.Augment())
  it = pipeline.to_iterator(ds)
  next(it)
  state = it.get_state()
  expect = [next(it) for _ in range(2)]
  it2 = pipeline.to_iterator(ds)
  it2.set_state(state)
  for x, y in zip(expect, [next(it2) for _ in range(2)], strict=True):
    np.testing.assert_array_equal(x["rgb"], y["rgb"])
    np.testing.assert_array_equal(x["depth"], y["depth"])


def test_augmentation_is_consistent_with_the_renderer(source):
  """A rolled / flipped RGB and its depth still agree with the scene: the rolled example equals
  the render of the scene seen by a camera rotated by that yaw (and a flip by a mirror)."""
  ex = source[0]
  aug = pipeline.Augment(brightness=0, contrast=0, saturation=0, gamma=0)
  rng = np.random.default_rng(3)
  out = aug(ex, rng)
  # Recover the applied roll k (and flip) by matching depth, then check every array agrees.
  d = ex["depth"]
  for flip in (False, True):
    base = {
      k: (
        v[:, ::-1]
        if flip and k in ("rgb", "depth", "mask")
        else v[:, :, ::-1]
        if flip and k in ("views", "view_depths")
        else v
      )
      for k, v in ex.items()
    }
    for k in range(32):
      if np.array_equal(np.roll(base["depth"], k, axis=1), out["depth"]):
        np.testing.assert_array_equal(np.roll(base["rgb"], k, axis=1), out["rgb"])
        np.testing.assert_array_equal(np.roll(base["views"], k, axis=2), out["views"])
        np.testing.assert_array_equal(np.roll(base["view_depths"], k, axis=2), out["view_depths"])
        np.testing.assert_array_equal(out["translations"], ex["translations"])
        return
  del d
  pytest.fail("augmented depth is not a roll/flip of the original")


def test_flip_is_a_mirror_of_the_scene():
  """Flipping columns maps lon -> -lon: the mirror x -> -x of the scene (ERP identity)."""
  lat, lon = ref.grid(8, 16)
  rays = ref.rays(lat, lon)
  flipped = rays[:, ::-1]
  np.testing.assert_allclose(flipped[..., 0], -rays[..., 0], atol=1e-12)
  np.testing.assert_allclose(flipped[..., 1:], rays[..., 1:], atol=1e-12)


def test_colour_jitter_is_shared_by_views_and_bounded(source):
  ex = source[1]
  ex["views"] = np.repeat(ex["rgb"][None], 2, axis=0)
  out = pipeline.Augment(
    roll=False, flip=False, brightness=0.3, contrast=0.3, saturation=0.3, gamma=0.3
  )(ex, np.random.default_rng(0))
  np.testing.assert_array_equal(out["views"][0], out["rgb"])
  assert out["rgb"].min() >= 0 and out["rgb"].max() <= 1 and out["rgb"].dtype == np.float32
  assert not np.array_equal(out["rgb"], ex["rgb"])


def test_horizontal_rigs_are_not_rolled():
  ds = synthetic.SyntheticScenes(seed=1, height=16, width=32, length=2, translations=[(0.24, 0, 0)])
  ex = ds[0]
  out = pipeline.Augment(brightness=0, contrast=0, saturation=0, gamma=0)(
    ex, np.random.default_rng(0)
  )
  np.testing.assert_array_equal(out["depth"], ex["depth"])


def test_bad_batch_size(source):
  with pytest.raises(ValueError, match="batch_size"):
    pipeline.train_dataset(source, batch_size=0, seed=0)
  with pytest.raises(ValueError, match="fewer than batch_size"):
    pipeline.train_dataset(source, batch_size=7, seed=0)


def test_eval_dataset_takes_the_first_max_images_in_order(source):
  sizes = [len(b["rgb"]) for b in pipeline.eval_dataset(source, batch_size=4, max_images=5)]
  assert sizes == [4, 1]
  last = list(pipeline.eval_dataset(source, batch_size=4, max_images=5))[-1]
  np.testing.assert_array_equal(last["rgb"][0], source[4]["rgb"])
  assert [len(b["rgb"]) for b in pipeline.eval_dataset(source, batch_size=4)] == [4, 2]
  for bad in (0, -1):
    with pytest.raises(ValueError, match="max_images"):
      pipeline.eval_dataset(source, batch_size=4, max_images=bad)
  with pytest.raises(ValueError, match="batch_size"):
    pipeline.eval_dataset(source, batch_size=0)


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds the workers in /proc")
def test_a_killed_worker_is_a_clear_error_not_a_hang(source):
  it = pipeline.to_iterator(pipeline.train_dataset(source, batch_size=2, seed=0), num_workers=2)
  next(it)
  workers = [
    pid
    for pid in map(int, filter(str.isdigit, os.listdir("/proc")))
    if _parent(pid) == os.getpid() and b"spawn_main" in _cmdline(pid)
  ]
  assert len(workers) == 2
  os.kill(workers[0], signal.SIGKILL)
  t0 = time.monotonic()
  with pytest.raises(pipeline.DataWorkerError, match=r"a data worker process died: .*exit code -9"):
    for _ in range(200):
      next(it)
  assert time.monotonic() - t0 < 60


def _cmdline(pid):
  try:
    with open(f"/proc/{pid}/cmdline", "rb") as f:
      return f.read()
  except OSError:
    return b""


def _parent(pid):
  try:
    with open(f"/proc/{pid}/stat") as f:
      return int(f.read().rsplit(")", 1)[1].split()[1])
  except (OSError, ValueError, IndexError):
    return None


def test_views_from_dibr_are_dibr_renders_of_the_ground_truth_depth():
  from panojax import dibr
  from panojax.configs.base import base_config
  from panojax.data import sources

  c = base_config().data
  c.height, c.num_train, c.with_views = 16, 2, True
  c.views = ((0.0, 0.24, 0.0),)
  exact = sources.make_source(c, "train")[1]
  c.views_from = "dibr"
  ex = sources.make_source(c, "train")[1]
  want, _ = dibr.render_views(exact["rgb"], exact["depth"], np.float32([[0.0, 0.24, 0.0]]))
  np.testing.assert_allclose(ex["views"], want, atol=1e-4)  # jitted there, eager here
  np.testing.assert_array_equal(ex["rgb"], exact["rgb"])
  assert not np.allclose(ex["views"], exact["views"])  # holes and splats, not a render
  c.views_from = "exact"
  with pytest.raises(ValueError, match="data.views_from"):
    sources.make_source(c, "train")
