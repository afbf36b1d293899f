"""The common machinery of the real-dataset readers (random-access grain data sources).

A reader resolves its entries (file paths) up front and checks that every file exists and that
the first example decodes at the expected size; problems are reported with the first few
offending paths and the split-list lines that name them. A file that fails later (truncated,
undecodable, a depth map of another size than its image, negative depth, no valid depth) raises
`DataError` naming it. With on_error="skip", entries with missing files are dropped (counted in
`missing`) and a failing example is logged, counted (`skipped`) and the next entry is served
instead: never a silent zero image. Non-finite depth values mark invalid pixels (the datasets'
convention for "no return"), as 0 does.

Every example: rgb [H, W, 3] float32 in [0, 1], depth [H, W] float32 metres (0 = invalid),
mask [H, W] bool; with extra views also views [M, H, W, 3], view_depths [M, H, W],
translations [M, 3].

With `cache_dir`, each example is also kept there at the training size (one .npz) and read
from it next time: Stanford2D3D's 4096x2048 PNGs decode slower than a GPU step consumes them
(docs/benchmarks.md). An entry is keyed by the reader's settings and its files' paths,
sizes and modification times, so a changed file is read again; a cached example is the same
arrays as a decoded one, so a resumed run sees the same data either way.
"""

import hashlib
import json
import logging
import os
import pathlib
import zipfile
from collections.abc import Iterable, Iterator

import numpy as np

from panojax import io


class DataError(ValueError):
  """A dataset whose layout, split list or files are not what the reader expects."""


def _first(items, n=5):
  items = list(items)
  more = f" (and {len(items) - n} more)" if len(items) > n else ""
  return ", ".join(str(p) for p in items[:n]) + more


_log = logging.getLogger("panojax.data")


def read_split_list(
  path: str | pathlib.Path, root: str | pathlib.Path
) -> list[tuple[str, list[str]]]:
  """[(where, paths)]: each row's whitespace-separated paths (relative to root, or absolute) and
  where it is ("list.txt:N"); '#' comments."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise DataError(f"split list not found: {path}")
  rows = []
  for n, line in enumerate(path.read_text().splitlines(), 1):
    line = line.split("#")[0].strip()
    if not line:
      continue
    cols = line.split()
    if rows and len(cols) != len(rows[0][1]):
      raise DataError(f"{path}:{n}: {len(cols)} columns, the first row has {len(rows[0][1])}")
    rows.append(
      (
        f"{path}:{n}",
        [
          c
          if pathlib.Path(c).is_absolute()
          else str(pathlib.Path(root) / (c[2:] if c.startswith("./") else c))
          for c in cols
        ],
      )
    )
  if not rows:
    raise DataError(f"split list is empty: {path}")
  return rows


def resize_example(
  rgb: np.ndarray, depth: np.ndarray, height: int
) -> tuple[np.ndarray, np.ndarray]:
  """Resizes to (height, 2 height): area/linear for RGB, nearest for depth (never mixes the
  invalid value into valid pixels)."""
  if rgb.shape[0] == height:
    return rgb, depth
  w = 2 * height
  return io.resize(rgb, height, w), io.resize(depth, height, w, nearest=True)


class FileDataset:
  """Base class: subclasses set `self.entries` and implement `load(entry) -> example`."""

  name = "dataset"

  def __init__(
    self, *, height: int, on_error: str = "raise", cache_dir: str | pathlib.Path | None = None
  ):
    if on_error not in ("raise", "skip"):
      raise ValueError(f"on_error: expected 'raise' or 'skip', got {on_error!r}")
    self.height = height
    self.on_error = on_error
    self.cache_dir = pathlib.Path(cache_dir) if cache_dir else None
    if self.cache_dir is not None:
      try:
        self.cache_dir.mkdir(parents=True, exist_ok=True)
      except OSError as e:
        raise DataError(f"data.cache_dir: cannot create the folder {self.cache_dir}: {e}") from e
    self.skipped = 0
    self.missing = 0
    self.missing_files = []  # "file (list:line)" of the entries dropped for a missing file
    self.entries = []
    self.entry_files = []

  def add_entries(self, rows: list[tuple], what: str) -> None:
    """Sets `entries` from rows (entry, where, files): with on_error="raise" every file must
    exist (DataError naming the first few and their split-list lines); with "skip" the entries
    that lack one are dropped, logged and counted in `missing`."""
    lacking = [[f for f in files if not pathlib.Path(f).is_file()] for _, _, files in rows]
    named = [
      f"{f} ({where})" if where else f
      for (_, where, _), gone in zip(rows, lacking, strict=True)
      for f in gone
    ]
    if named and self.on_error == "raise":
      n = sum(len(files) for *_, files in rows)
      raise DataError(f"{what}: {len(named)} of {n} files are missing, e.g. {_first(named)}")
    self.missing_files = named
    kept = [row for row, gone in zip(rows, lacking, strict=True) if not gone]
    self.entries = [e for e, _, _ in kept]
    self.entry_files = [list(files) for _, _, files in kept]
    self.missing = len(rows) - len(self.entries)
    if self.missing:
      _log.warning(
        "%s: %d of %d entries dropped (data.on_error='skip'), their files are missing, e.g. %s",
        what,
        self.missing,
        len(rows),
        _first(named),
      )

  def validate(self) -> None:
    """Checks the first example decodes to an ERP image (with on_error="skip", the first that
    does); called by subclasses' __init__."""
    if not self.entries:
      raise DataError(f"{self.name}: no examples found")
    ex = self._load_checked(0) if self.on_error == "raise" else self[0]
    h, w = ex["rgb"].shape[:2]
    if (h, w) != (self.height, 2 * self.height):
      raise DataError(
        f"{self.name}: first example is {h}x{w}, expected {self.height}x{2 * self.height}"
      )

  def __len__(self):
    return len(self.entries)

  def problems(self, indices: Iterable[int] | None = None) -> Iterator[DataError]:
    """Yields the DataError of each example (of `indices`, default all) that fails to load:
    each is read in turn, as training would, but none is skipped."""
    for index in range(len(self)) if indices is None else indices:
      try:
        self._load_checked(index)
      except DataError as e:
        yield e

  def _cache_path(self, index):
    """The cache file of entry `index`: a hash of the reader's settings and the entry's files
    (path, size, modification time)."""
    settings = {k: getattr(self, k) for k in ("height", "max_depth", "views") if hasattr(self, k)}
    files = [
      (f, st.st_size, st.st_mtime_ns) for f in self.entry_files[index] for st in [os.stat(f)]
    ]
    key = json.dumps([self.name, settings, repr(self.entries[index]), files], default=str)
    return self.cache_dir / f"{self.name}-{hashlib.sha256(key.encode()).hexdigest()[:32]}.npz"

  def _load_cached(self, path):
    """The example cached at `path`, or None (absent, or unreadable: then logged and re-read)."""
    if not path.is_file():
      return None
    try:
      with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
      _log.warning(
        "%s: cache file %s is unreadable (%s); reading the example again", self.name, path, e
      )
      return None

  def _store(self, path, ex):
    """Writes `ex` to `path` whole (a temporary file, then a rename), or logs why not: a full
    cache disk slows the run down, it does not stop it."""
    try:
      with io.atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **ex)
    except OSError as e:
      _log.warning("%s: cannot write the cache file %s: %s", self.name, path, e)

  def _load_checked(self, index):
    entry = self.entries[index]
    try:
      cached = self._cache_path(index) if self.cache_dir is not None else None
      ex = self._load_cached(cached) if cached is not None else None
      if ex is not None:
        return ex
      ex = self.load(entry)
    except (OSError, ValueError) as e:
      raise DataError(f"{self.name}: cannot read example {index} ({entry}): {e}") from e
    rh, rw = ex["rgb"].shape[:2]
    if rw != 2 * rh:
      raise DataError(f"{self.name}: example {index} ({entry}) is {rh}x{rw}, not 2:1")
    if ex["depth"].shape != (rh, rw):
      raise DataError(
        f"{self.name}: example {index} ({entry}): depth {ex['depth'].shape} "
        f"does not match rgb {(rh, rw)}"
      )
    if cached is not None:
      self._store(cached, ex)
    return ex

  def __getitem__(self, index):
    index = int(index)
    if not 0 <= index < len(self):
      raise IndexError(f"index {index} out of range for {len(self)} examples")
    for attempt in range(len(self)):
      try:
        return self._load_checked((index + attempt) % len(self))
      except DataError as e:
        if self.on_error == "raise":
          raise
        self.skipped += 1
        _log.warning("skipped (data.on_error='skip'): %s", e)
    raise DataError(f"{self.name}: every example failed to load")


def finish(rgb: np.ndarray, depth: np.ndarray, height: int, max_depth: float | None = None) -> dict:
  """Checks, resizes, cleans (non-finite -> 0, beyond max_depth -> 0) and masks one example.
  ValueError for a depth map of another size than the image, negative depth (a corrupt file:
  no dataset stores it) or no valid depth at all."""
  if depth.shape != rgb.shape[:2]:
    raise ValueError(
      f"depth map is {depth.shape[0]}x{depth.shape[1]}, the image {rgb.shape[0]}x{rgb.shape[1]}"
    )
  depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
  if (depth < 0).any():
    raise ValueError(f"{int((depth < 0).sum())} pixels of negative depth")
  if not (depth > 0).any():
    raise ValueError("no valid depth (every pixel is 0 or not finite)")
  if max_depth is not None:
    depth[depth > max_depth] = 0.0
  rgb, depth = resize_example(rgb, depth, height)
  return {"rgb": rgb.astype(np.float32), "depth": depth, "mask": depth > 0}
