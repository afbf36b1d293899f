"""Image and depth files. The one module that imports OpenCV (so the EXR switch is set first).

Images in memory are RGB float32 in [0, 1]; OpenCV's BGR order stays inside this module.
"""

import os
import pathlib

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # must precede the first cv2 import

import cv2  # noqa: E402
import numpy as np  # noqa: E402

DEPTH_PNG_SCALE = 1000.0   # panojax's own 16-bit depth PNGs store millimetres


class ImageReadError(IOError):
  """A file that exists but cannot be decoded (corrupt, or not an image)."""


def _check_exists(path):
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"no such file: {path}")
  return path


def read_image(path):
  """RGB float32 [H, W, 3] in [0, 1] from any image OpenCV reads (8 or 16 bit)."""
  path = _check_exists(path)
  raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
  if raw is None:
    raise ImageReadError(f"cannot decode image: {path}")
  if raw.ndim == 2:
    raw = np.repeat(raw[..., None], 3, axis=-1)
  elif raw.shape[-1] == 4:
    raw = raw[..., :3]
  scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(raw.dtype, 1.0)
  return np.ascontiguousarray(raw[..., ::-1], np.float32) / np.float32(scale)


def write_image(path, rgb):
  """Writes RGB [H, W, 3] float in [0, 1] (or uint8) as an 8-bit image."""
  rgb = np.asarray(rgb)
  if rgb.dtype != np.uint8:
    rgb = np.clip(np.round(np.nan_to_num(rgb) * 255.0), 0, 255).astype(np.uint8)
  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
    raise OSError(f"could not write image: {path}")


def read_raw(path, flags=cv2.IMREAD_UNCHANGED):
  """The decoded array as stored (no scaling), for dataset readers; raises on failure."""
  path = _check_exists(path)
  raw = cv2.imread(str(path), flags)
  if raw is None:
    raise ImageReadError(f"cannot decode: {path}")
  return raw


def resize(array, height, width, *, nearest=False):
  """Resizes [H, W] or [H, W, C]; `nearest` for depth and masks (never mixes values)."""
  interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
  if not nearest and (height > array.shape[0]):
    interp = cv2.INTER_LINEAR
  out = cv2.resize(np.asarray(array), (width, height), interpolation=interp)
  return out.reshape((height, width) + np.shape(array)[2:])


def read_exr_depth(path):
  """Single-channel float EXR depth (metres) [H, W] float32; non-finite values become 0."""
  raw = read_raw(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
  if raw.ndim == 3:
    raw = raw[..., 0]
  d = raw.astype(np.float32)
  d[~np.isfinite(d)] = 0.0
  return d


def write_exr_depth(path, depth):
  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  if not cv2.imwrite(str(path), np.asarray(depth, np.float32)):
    raise OSError(f"could not write EXR (is OPENCV_IO_ENABLE_OPENEXR set?): {path}")


def write_depth_png(path, depth, scale=DEPTH_PNG_SCALE):
  """16-bit PNG of depth * scale (default millimetres); 0 = invalid; saturates at 65535."""
  d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  if not cv2.imwrite(str(path), np.clip(np.round(d * scale), 0, 65535).astype(np.uint16)):
    raise OSError(f"could not write depth PNG: {path}")


def read_depth_png(path, scale=DEPTH_PNG_SCALE, invalid=None):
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


def put_text(image_u8, text, origin, scale=0.45, colour=(255, 255, 255)):
  """Draws text on an RGB uint8 image in place (with a dark outline for legibility)."""
  cv2.putText(image_u8, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
  cv2.putText(image_u8, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def apply_colormap(gray_u8, name):
  maps = {"turbo": cv2.COLORMAP_TURBO, "inferno": cv2.COLORMAP_INFERNO,
          "magma": cv2.COLORMAP_MAGMA, "viridis": cv2.COLORMAP_VIRIDIS}
  if name not in maps:
    raise ValueError(f"cmap: expected one of {sorted(maps)}, got {name!r}")
  return cv2.applyColorMap(gray_u8, maps[name])[..., ::-1]
