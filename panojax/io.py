"""Image, depth and point-cloud files, and the few OpenCV drawing calls `viz` uses.

The one module that imports OpenCV: 3D60's depth is EXR, which OpenCV 4.x reads only when
OPENCV_IO_ENABLE_OPENEXR=1 is in the environment before cv2 is first imported, so this module
sets it where it is absent. That is the one environment default panojax sets, and why OpenCV's
drawing helpers live here rather than in `viz`. Images in memory are RGB float32 in [0, 1];
OpenCV's BGR order stays inside this module.
"""

import contextlib
import json
import os
import pathlib
import struct
from collections.abc import Iterator
from typing import Any

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # must precede the first cv2 import

import cv2  # noqa: E402
import numpy as np  # noqa: E402

PathLike = str | os.PathLike  # a file name: str or pathlib.Path
DEPTH_PNG_SCALE = 1000.0  # panojax's own 16-bit depth PNGs store millimetres


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[pathlib.Path]:
  """Yields a temporary path beside `path` (same suffix, so writers pick the same format) and
  renames it onto `path` only when the block succeeds: a killed or failed write leaves no
  half-written file that a rerun would then keep."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.stem}.{os.getpid()}.partial{path.suffix}")
  try:
    yield tmp
    os.replace(tmp, path)
  finally:
    tmp.unlink(missing_ok=True)


def _imwrite(path, array, what):
  with atomic_path(path) as tmp:
    if not cv2.imwrite(str(tmp), array):
      raise OSError(f"could not write {what}: {path}")


def write_npy(path: PathLike, array: np.ndarray) -> None:
  with atomic_path(path) as tmp:
    np.save(tmp, array)


def write_json(path: PathLike, obj: Any) -> None:
  with atomic_path(path) as tmp:
    tmp.write_text(json.dumps(obj, indent=2))


class ImageReadError(IOError):
  """A file that exists but cannot be decoded (corrupt, not an image, or too large)."""


# The most pixels an image file may declare before it is decoded: 16384 x 8192, the largest
# panoramas cameras write (0.4 GB decoded). A few bytes of PNG can declare far more.
MAX_IMAGE_PIXELS = 1 << 27


def declared_size(path: PathLike) -> tuple[int, int] | None:
  """(width, height) that a PNG, JPEG, WebP or BMP file's header declares, read without
  decoding; None for other formats or a header it cannot parse (the decoder then decides)."""
  with open(path, "rb") as f:
    head = f.read(32)
    try:
      if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return struct.unpack(">II", head[16:24])
      if head.startswith(b"BM"):
        w, h = struct.unpack("<ii", head[18:26])
        return abs(w), abs(h)
      if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        kind = head[12:16]
        if kind == b"VP8X":
          return (
            int.from_bytes(head[24:27], "little") + 1,
            int.from_bytes(head[27:30], "little") + 1,
          )
        if kind == b"VP8L":
          bits = int.from_bytes(head[21:25], "little")
          return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
        if kind == b"VP8 ":
          w, h = struct.unpack("<HH", head[26:30])
          return w & 0x3FFF, h & 0x3FFF
      if head.startswith(b"\xff\xd8"):
        return _jpeg_size(f)
    except struct.error:
      return None
  return None


def _jpeg_size(f) -> tuple[int, int] | None:
  """The frame size of a JPEG: its segments walked by their lengths up to a start-of-frame."""
  f.seek(2)
  while True:
    marker = f.read(2)
    if len(marker) < 2 or marker[0] != 0xFF:
      return None
    code = marker[1]
    if code in (0xD8, 0x01) or 0xD0 <= code <= 0xD7:  # markers without a length
      continue
    (length,) = struct.unpack(">H", f.read(2))
    if 0xC0 <= code <= 0xCF and code not in (0xC4, 0xC8, 0xCC):
      h, w = struct.unpack(">xHH", f.read(5))
      return w, h
    f.seek(length - 2, os.SEEK_CUR)


def _decode(path: pathlib.Path, flags: int, max_pixels: int | None) -> np.ndarray:
  """cv2.imread within bounds: a declared size above `max_pixels` is refused before any pixel
  is decoded, and OpenCV's own errors (its pixel cap, a broken file) become ImageReadError."""
  size = declared_size(path)
  if max_pixels is not None and size is not None and size[0] * size[1] > max_pixels:
    raise ImageReadError(
      f"{path}: declares {size[0]}x{size[1]} pixels, above the limit of {max_pixels} "
      "(max_pixels, --max-pixels)"
    )
  try:
    raw = cv2.imread(str(path), flags)
  except cv2.error as e:
    raise ImageReadError(
      f"cannot decode image: {path} ({str(e).strip().splitlines()[-1]})"
    ) from None
  if raw is None:
    raise ImageReadError(f"cannot decode image: {path}")
  return raw


def _check_exists(path):
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"no such file: {path}")
  return path


def read_image(
  path: PathLike, *, max_pixels: int | None = MAX_IMAGE_PIXELS, keep_uint8: bool = False
) -> np.ndarray:
  """RGB float32 [H, W, 3] in [0, 1] from any image OpenCV reads (8 or 16 bit); a file that
  declares more than `max_pixels` (None: no limit) is refused before it is decoded.
  keep_uint8: an 8-bit file's pixels stay uint8 (a quarter of float32's memory: the predictor
  resizes them before it converts them)."""
  raw = _decode(_check_exists(path), cv2.IMREAD_UNCHANGED, max_pixels)
  if raw.ndim == 2:
    raw = np.repeat(raw[..., None], 3, axis=-1)
  elif raw.shape[-1] == 4:
    raw = raw[..., :3]
  if keep_uint8 and raw.dtype == np.uint8:
    return np.ascontiguousarray(raw[..., ::-1])
  scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(raw.dtype, 1.0)
  return np.ascontiguousarray(raw[..., ::-1], np.float32) / np.float32(scale)


def _bgr8(rgb: np.ndarray) -> np.ndarray:
  """RGB [H, W, 3] float in [0, 1] (or uint8) as OpenCV's 8-bit BGR."""
  rgb = np.asarray(rgb)
  if rgb.dtype != np.uint8:
    rgb = np.clip(np.round(np.nan_to_num(rgb) * 255.0), 0, 255).astype(np.uint8)
  return np.ascontiguousarray(rgb[..., ::-1])


def write_image(path: PathLike, rgb: np.ndarray) -> None:
  """Writes RGB [H, W, 3] float in [0, 1] (or uint8) as an 8-bit image."""
  _imwrite(path, _bgr8(rgb), "image")


def encode_png(rgb: np.ndarray) -> bytes:
  """The 8-bit PNG file's bytes of RGB [H, W, 3] float in [0, 1] (or uint8)."""
  ok, png = cv2.imencode(".png", _bgr8(rgb))
  if not ok:
    raise ValueError(f"cannot encode an array {np.shape(rgb)} as PNG")
  return png.tobytes()


def jpeg_round_trip(rgb: np.ndarray, quality: int) -> np.ndarray:
  """RGB [H, W, 3] float in [0, 1] as it comes back from an 8-bit JPEG file of `quality`."""
  ok, data = cv2.imencode(".jpg", _bgr8(rgb), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
  if not ok:
    raise ValueError(f"cannot encode an array {np.shape(rgb)} as JPEG")
  bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
  return np.ascontiguousarray(bgr[..., ::-1], np.float32) / np.float32(255.0)


def gaussian_blur(rgb: np.ndarray, sigma: float) -> np.ndarray:
  """RGB [H, W, 3] float blurred by a Gaussian of `sigma` pixels; columns wrap at the seam."""
  k = 2 * int(np.ceil(3 * sigma)) + 1
  pad = k // 2
  wrapped = np.concatenate([rgb[:, -pad:], rgb, rgb[:, :pad]], axis=1) if pad else rgb
  out = cv2.GaussianBlur(
    np.asarray(wrapped, np.float32), (k, k), sigma, borderType=cv2.BORDER_REFLECT
  )
  return out[:, pad : pad + rgb.shape[1]] if pad else out


VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm")


class VideoReader:
  """The frames of a video file through OpenCV's bundled FFmpeg: `len()` (the container's
  count, which some files do not know: 0), `fps`, `size` (width, height), and iteration over
  RGB uint8 frames [H, W, 3] in order. A frame size above `max_pixels` is refused at open."""

  def __init__(self, path: PathLike, *, max_pixels: int | None = MAX_IMAGE_PIXELS):
    self.path = _check_exists(path)
    self._cap = cv2.VideoCapture(str(self.path))
    if not self._cap.isOpened():
      raise ImageReadError(f"cannot decode video: {self.path}")
    self.fps = float(self._cap.get(cv2.CAP_PROP_FPS)) or 30.0
    self.size = (
      int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
      int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
    )
    if max_pixels is not None and self.size[0] * self.size[1] > max_pixels:
      self._cap.release()
      raise ImageReadError(
        f"{self.path}: frames of {self.size[0]}x{self.size[1]} pixels, above the limit of "
        f"{max_pixels} (max_pixels, --max-pixels)"
      )

  def __len__(self) -> int:
    return max(int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0)

  def __iter__(self) -> Iterator[np.ndarray]:
    while True:
      ok, frame = self._cap.read()
      if not ok:
        return
      yield np.ascontiguousarray(frame[..., ::-1])

  def close(self) -> None:
    self._cap.release()


@contextlib.contextmanager
def video_writer(path: PathLike, fps: float, size: tuple[int, int]) -> Iterator[Any]:
  """Yields `write(rgb)` for RGB frames [H, W, 3] (uint8 or float in [0, 1]) of `size`
  (width, height), encoded as MPEG-4 (`mp4v`, which OpenCV's bundled FFmpeg always has); the
  file appears whole when the block ends, or not at all."""
  with atomic_path(path) as tmp:
    out = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not out.isOpened():
      raise OSError(f"cannot write video: {path}")
    try:
      yield lambda rgb: out.write(_bgr8(rgb))
    finally:
      out.release()


def read_raw(
  path: PathLike, flags: int = cv2.IMREAD_UNCHANGED, *, max_pixels: int | None = MAX_IMAGE_PIXELS
) -> np.ndarray:
  """The decoded array as stored (no scaling), for dataset readers; raises on failure."""
  return _decode(_check_exists(path), flags, max_pixels)


def resize(array: np.ndarray, height: int, width: int, *, nearest: bool = False) -> np.ndarray:
  """Resizes an ERP panorama [H, W] or [H, W, C]: `nearest` for depth and masks (never mixes
  values), else area averaging to shrink and bilinear to enlarge, whose columns wrap around
  the seam (`resize_linear_wrap`)."""
  if not nearest and height > array.shape[0]:
    return resize_linear_wrap(array, height, width)
  # Area averaging reads only the pixels under each output pixel, so it never crosses the seam.
  interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
  out = cv2.resize(np.asarray(array), (width, height), interpolation=interp)
  return out.reshape((height, width) + np.shape(array)[2:])


def resize_linear_wrap(array: np.ndarray, height: int, width: int) -> np.ndarray:
  """Bilinear resize of [H, W] or [H, W, C] with pixel centres at half-integers (as OpenCV's
  INTER_LINEAR), but the columns wrap around the ERP seam where OpenCV repeats the edge
  column; rows clamp at the poles. Integer input is rounded back to its dtype."""
  a = np.asarray(array)
  h, w = a.shape[:2]
  tail = (1,) * (a.ndim - 2)
  y = np.clip((np.arange(height) + 0.5) * (h / height) - 0.5, 0, h - 1)
  y0 = np.floor(y).astype(np.int64)
  wy = (y - y0).astype(np.float32).reshape((height, 1) + tail)
  y1 = np.minimum(y0 + 1, h - 1)
  x = (np.arange(width) + 0.5) * (w / width) - 0.5
  x0 = np.floor(x).astype(np.int64)
  wx = (x - x0).astype(np.float32).reshape((width,) + tail)
  x0, x1 = x0 % w, (x0 + 1) % w
  f = a.astype(np.float64 if a.dtype == np.float64 else np.float32)
  rows = f[y0] * (1 - wy) + f[y1] * wy
  out = rows[:, x0] * (1 - wx) + rows[:, x1] * wx
  if np.issubdtype(a.dtype, np.integer):
    info = np.iinfo(a.dtype)
    return np.clip(np.round(out), info.min, info.max).astype(a.dtype)
  return out.astype(a.dtype, copy=False)


def read_exr_depth(path: PathLike) -> np.ndarray:
  """Single-channel float EXR depth (metres) [H, W] float32; non-finite values become 0."""
  raw = read_raw(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
  if raw.ndim == 3:
    raw = raw[..., 0]
  d = raw.astype(np.float32)
  d[~np.isfinite(d)] = 0.0
  return d


def write_exr_depth(path: PathLike, depth: np.ndarray) -> None:
  _imwrite(path, np.asarray(depth, np.float32), "EXR (is OPENCV_IO_ENABLE_OPENEXR set?)")


def write_depth_png(path: PathLike, depth: np.ndarray, scale: float = DEPTH_PNG_SCALE) -> None:
  """16-bit PNG of depth * scale (default millimetres); 0 = invalid; saturates at 65535."""
  d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
  _imwrite(path, np.clip(np.round(d * scale), 0, 65535).astype(np.uint16), "depth PNG")


def read_depth_png(
  path: PathLike, scale: float = DEPTH_PNG_SCALE, invalid: int | None = None
) -> np.ndarray:
  """16-bit PNG -> metres [H, W] float32 (value / scale); `invalid` raw value becomes 0."""
  raw = read_raw(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
  if raw.ndim == 3:
    raw = raw[..., 0]
  if raw.dtype != np.uint16:
    raise ImageReadError(f"expected a 16-bit depth PNG, got {raw.dtype}: {path}")
  d = raw.astype(np.float32) / np.float32(scale)
  if invalid is not None:
    d[raw == invalid] = 0.0
  return d


def put_text(
  image_u8: np.ndarray,
  text: str,
  origin: tuple[int, int],
  scale: float = 0.45,
  colour: tuple[int, int, int] = (255, 255, 255),
  *,
  outline: bool = True,
) -> None:
  """Draws text on an RGB uint8 image in place (with a dark outline for legibility)."""
  if outline:
    cv2.putText(image_u8, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
  cv2.putText(image_u8, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


COLORMAPS = {
  "turbo": cv2.COLORMAP_TURBO,
  "inferno": cv2.COLORMAP_INFERNO,
  "magma": cv2.COLORMAP_MAGMA,
  "viridis": cv2.COLORMAP_VIRIDIS,
  "plasma": cv2.COLORMAP_PLASMA,
  "jet": cv2.COLORMAP_JET,
  "gray": None,
}


def apply_colormap(gray_u8: np.ndarray, name: str) -> np.ndarray:
  """RGB uint8 [H, W, 3] of gray_u8 [H, W] through the colour map `name` (COLORMAPS)."""
  if name not in COLORMAPS:
    raise ValueError(f"cmap: expected one of {sorted(COLORMAPS)}, got {name!r}")
  if COLORMAPS[name] is None:
    return np.repeat(np.asarray(gray_u8)[..., None], 3, axis=-1)
  return cv2.applyColorMap(gray_u8, COLORMAPS[name])[..., ::-1]


def write_ply(path: PathLike, points: np.ndarray, colours: np.ndarray | None = None) -> None:
  """Binary little-endian PLY of points [N, 3] float (metres) and colours [N, 3] in [0, 1] or
  uint8. Opens in MeshLab / Open3D / CloudCompare."""
  points = np.asarray(points, np.float32).reshape(-1, 3)
  n = len(points)
  fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
  if colours is not None:
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
  data = np.empty(n, dtype=fields)
  data["x"], data["y"], data["z"] = points.T
  header = [
    "ply",
    "format binary_little_endian 1.0",
    f"element vertex {n}",
    "property float x",
    "property float y",
    "property float z",
  ]
  if colours is not None:
    c = np.asarray(colours).reshape(-1, 3)
    if c.dtype != np.uint8:
      c = np.clip(np.round(c * 255), 0, 255).astype(np.uint8)
    data["red"], data["green"], data["blue"] = c.T
    header += ["property uchar red", "property uchar green", "property uchar blue"]
  header.append("end_header")
  with atomic_path(path) as tmp, tmp.open("wb") as f:
    f.write(("\n".join(header) + "\n").encode("ascii"))
    f.write(data.tobytes())


def read_depth(path: PathLike) -> np.ndarray:
  """Depth in metres from .npy (float metres), .exr (metres) or 16-bit .png (millimetres).

  Non-finite values (NaN, inf: how some datasets mark missing depth) become 0, invalid.
  """
  path = _check_exists(path)
  suffix = path.suffix.lower()
  if suffix == ".npy":
    d = np.load(path).astype(np.float32)
  elif suffix == ".exr":
    d = read_exr_depth(path)
  elif suffix == ".png":
    d = read_depth_png(path)
  else:
    raise ValueError(f"depth file: unsupported format {suffix!r} (npy, exr, 16-bit png): {path}")
  if d.ndim != 2:
    raise ValueError(f"depth file: expected [H, W], got shape {d.shape}: {path}")
  d[~np.isfinite(d)] = 0.0
  return d
