"""grain input pipelines: seeded shuffle, repeat, consistent augmentation, batching.

Examples are dicts of numpy arrays: rgb [H, W, 3] float32 in [0, 1], depth [H, W] float32
metres, mask [H, W] bool, and optionally views [M, H, W, 3], view_depths [M, H, W],
translations [M, 3] (the extra cameras, metres). Training batches carry rgb and views as uint8
(`to_wire`): a quarter of float32's bytes through grain's worker processes and the copy to the
device, which casts them (`PanoDepth` takes either).

Augmentations apply to the reference and every extra view alike:
  yaw roll by any whole number of columns (exact for ERP: a rotation of the whole rig),
  left-right flip (a mirror x -> -x: extra views flip too and their translations mirror),
  colour jitter (brightness, contrast, saturation, gamma; the same for all views, so stereo
  photometry stays consistent),
  and, where enabled, a camera's imperfections: white balance (a gain per channel), blur,
  sensor noise and JPEG compression. They change the input image only, before the model
  synthesises its views from it (DIBR), so those views stay consistent; an example's exact
  extra views get the same white balance, blur and JPEG quality, and noise of their own.
A roll or flip rotates or mirrors a horizontal baseline. The model's baselines are fixed by its
config, so for rigs with non-vertical views both are turned off (vertical baselines are
unchanged by either).
"""

import contextlib
import dataclasses
import os
import signal
import threading
import time
from collections.abc import Sequence

import grain
import ml_collections
import numpy as np


@dataclasses.dataclass(frozen=True)
class Augment:
  roll: bool = True
  flip: bool = True
  brightness: float = 0.1  # multiplicative, +-
  contrast: float = 0.1
  saturation: float = 0.1
  gamma: float = 0.1  # exponent 1 +- gamma
  white_balance: float = 0.0  # a gain per channel, 1 +- this
  blur: float = 0.0  # probability of a Gaussian blur of sigma 0.3-1.2 pixels
  noise: float = 0.0  # the largest sensor noise std (uniform in [0, noise])
  jpeg: float = 0.0  # probability of a JPEG round trip at quality 40-95

  def __call__(self, ex: dict, rng: np.random.Generator) -> dict:
    ex = dict(ex)
    rigid = "translations" in ex and np.any(np.abs(ex["translations"][:, [0, 2]]) > 0)
    w = ex["rgb"].shape[1]
    spatial = [k for k in ("rgb", "depth", "mask") if k in ex]
    multi = [k for k in ("views", "view_depths") if k in ex]
    if self.roll and not rigid:
      k = int(rng.integers(w))
      for key in spatial:
        ex[key] = np.roll(ex[key], k, axis=1)
      for key in multi:
        ex[key] = np.roll(ex[key], k, axis=2)
    if self.flip and not rigid and rng.uniform() < 0.5:
      for key in spatial:
        ex[key] = np.ascontiguousarray(ex[key][:, ::-1])
      for key in multi:
        ex[key] = np.ascontiguousarray(ex[key][:, :, ::-1])
    if self.brightness or self.contrast or self.saturation or self.gamma:
      b = 1 + rng.uniform(-self.brightness, self.brightness)
      c = 1 + rng.uniform(-self.contrast, self.contrast)
      s = 1 + rng.uniform(-self.saturation, self.saturation)
      g = 1 + rng.uniform(-self.gamma, self.gamma)
      mean = float(ex["rgb"].mean())

      def jitter(im):
        grey = im.mean(-1, keepdims=True)
        im = grey + (im - grey) * s
        im = (im - mean) * c + mean
        return np.clip(np.clip(im * b, 0, 1) ** g, 0, 1).astype(np.float32)

      ex["rgb"] = jitter(ex["rgb"])
      if "views" in ex:
        ex["views"] = jitter(ex["views"])
    if self.white_balance or self.blur or self.noise or self.jpeg:
      camera = self._camera(rng)
      ex["rgb"] = camera(ex["rgb"], rng)
      if "views" in ex:
        ex["views"] = np.stack([camera(v, rng) for v in ex["views"]])
    return ex

  def _camera(self, rng):
    """A camera's imperfections drawn once per example: im [H, W, 3] -> im."""
    from panojax import io

    gain = 1 + rng.uniform(-self.white_balance, self.white_balance, 3)
    sigma = rng.uniform(0.3, 1.2) if rng.uniform() < self.blur else 0.0
    noise = rng.uniform(0.0, self.noise)
    quality = int(rng.integers(40, 96)) if rng.uniform() < self.jpeg else None

    def camera(im, rng):
      im = np.clip(im * gain, 0, 1)
      if sigma:
        im = io.gaussian_blur(im, sigma)
      if noise:
        im = im + rng.normal(0.0, noise, im.shape)
      im = np.clip(im, 0, 1).astype(np.float32)
      return io.jpeg_round_trip(im, quality) if quality else im

    return camera


def to_wire(ex: dict) -> dict:
  """`ex` with rgb and views as uint8, `round(255 * x)`: exact for images decoded from 8-bit
  files, and within 1/510 after colour jitter. ValueError for a non-finite image (uint8 has no
  NaN: it would have become a black pixel)."""
  ex = dict(ex)
  for key in ("rgb", "views"):
    if key in ex and ex[key].dtype != np.uint8:
      x = np.asarray(ex[key])
      if not np.isfinite(x).all():
        raise ValueError(
          f"a training example's {key} has {int((~np.isfinite(x)).sum())} "
          "non-finite values (NaN or inf): images must be finite, in [0, 1]"
        )
      ex[key] = (np.clip(x, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
  return ex


def augment_from_config(cfg: ml_collections.ConfigDict) -> "Augment | None":
  """The `Augment` of config.data.augment (configs/base.py), or None where it is disabled."""
  if not cfg.enabled:
    return None
  return Augment(
    roll=cfg.roll,
    flip=cfg.flip,
    brightness=cfg.brightness,
    contrast=cfg.contrast,
    saturation=cfg.saturation,
    gamma=cfg.gamma,
    white_balance=cfg.get("white_balance", 0.0),
    blur=cfg.get("blur", 0.0),
    noise=cfg.get("noise", 0.0),
    jpeg=cfg.get("jpeg", 0.0),
  )


def train_dataset(
  source: Sequence[dict],
  *,
  batch_size: int,
  seed: int,
  augment: "Augment | None" = None,
  shard_index: int = 0,
  shard_count: int = 1,
) -> grain.MapDataset:
  """Infinite, shuffled, augmented, batched MapDataset of this host's shard of `source`, its
  images uint8 (`to_wire`)."""
  if batch_size < 1:
    raise ValueError(f"batch_size: need >= 1, got {batch_size}")
  ds = grain.MapDataset.source(source)
  if shard_count > 1:
    ds = ds[shard_index::shard_count]
  if len(ds) < batch_size:
    raise ValueError(f"source: {len(ds)} examples on this host, fewer than batch_size {batch_size}")
  ds = ds.seed(seed).shuffle().repeat()
  if augment is not None:
    ds = ds.random_map(augment)
  return ds.map(to_wire).batch(batch_size, drop_remainder=True)


def eval_dataset(
  source: Sequence[dict],
  *,
  batch_size: int,
  max_images: int | None = None,
  shard_index: int = 0,
  shard_count: int = 1,
) -> grain.MapDataset:
  """One ordered pass over the first `max_images` (default all); the last batch may be
  smaller."""
  if batch_size < 1:
    raise ValueError(f"batch_size: need >= 1, got {batch_size}")
  if max_images is not None and max_images < 1:
    raise ValueError(f"max_images: need >= 1 (or None for all), got {max_images}")
  ds = grain.MapDataset.source(source)
  if max_images is not None:
    ds = ds[:max_images]
  if shard_count > 1:
    ds = ds[shard_index::shard_count]
  return ds.batch(batch_size, drop_remainder=False)


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _worker_init(*_):
  """A worker leaves SIGTERM and SIGINT (sent to the whole process group by Ctrl-C and
  scancel) to the main process, which stops the run cleanly (`training.preemption`). They
  are blocked from before the worker's spawn (`_Iterator`), so one that comes during its
  imports waits, and is ignored once unblocked here. The worker also exits once the main
  process is gone (its parent changes), whatever way that ended, os._exit included."""
  for s in _STOP_SIGNALS:
    signal.signal(s, signal.SIG_IGN)
  signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
  parent = os.getppid()

  def watch():
    while os.getppid() == parent:
      time.sleep(0.5)
    os._exit(0)

  threading.Thread(target=watch, daemon=True, name="panojax-parent-watch").start()


@contextlib.contextmanager
def _stop_signals_blocked():
  """SIGINT and SIGTERM held back in this thread for the block: what it spawns (grain's
  workers, and the threads that start them) inherits the mask."""
  old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
  try:
    yield
  finally:
    signal.pthread_sigmask(signal.SIG_SETMASK, old)


class DataWorkerError(RuntimeError):
  """A data worker process died (killed, or out of memory); the run cannot go on."""


class _Iterator:
  """grain's iterator, with a dead worker process reported as a DataWorkerError."""

  def __init__(self, it, num_workers):
    self._it, self._num_workers, self._spawned = it, num_workers, num_workers == 0

  def __iter__(self):
    return self

  def _spawning(self):
    """The workers start at the first batch or state change: with the stop signals blocked."""
    if self._spawned:
      return contextlib.nullcontext()
    self._spawned = True
    return _stop_signals_blocked()

  def __next__(self):
    try:
      with self._spawning():
        return next(self._it)
    except RuntimeError as e:
      if "terminated unexpectedly" not in str(e):
        raise
      raise DataWorkerError(
        f"a data worker process died: {str(e).split('. ')[0]} (-9: killed, often by the "
        f"out-of-memory killer). The run stops; the last checkpoint stands and a rerun "
        f"resumes from it. Fewer workers (data.num_workers, now {self._num_workers}) or a "
        "smaller batch need less memory"
      ) from None

  def get_state(self) -> dict:
    return self._it.get_state()

  def set_state(self, state: dict) -> None:
    with self._spawning():
      self._it.set_state(state)

  def close(self) -> None:
    """Stops the worker processes and frees their shared memory (also done when the iterator
    is collected, and by the workers themselves once this process is gone)."""
    close = getattr(self._it, "close", None)
    if close is not None:
      close()


def to_iterator(ds: grain.MapDataset, *, num_workers: int = 0, prefetch: int = 2) -> "_Iterator":
  """An iterator with get_state()/set_state(); worker processes when num_workers > 0.

  Each process decodes `prefetch` batches ahead, in as many threads, so the next batch loads
  while a step runs. grain's default (16 threads, 500 elements, here batches) kept decoding
  while the step was slower, until paper-scale batches filled gigabytes per process."""
  if prefetch < 1:
    raise ValueError(f"prefetch: need >= 1, got {prefetch}")
  it = ds.to_iter_dataset(grain.ReadOptions(num_threads=prefetch, prefetch_buffer_size=prefetch))
  if num_workers > 0:
    it = it.mp_prefetch(
      grain.MultiprocessingOptions(num_workers=num_workers), worker_init_fn=_worker_init
    )
  return _Iterator(iter(it), num_workers)
