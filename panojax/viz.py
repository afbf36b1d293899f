"""Pictures: colour-mapped depth, error maps and labelled panels (RGB uint8 arrays)."""

import numpy as np

from panojax import io


def colorize_depth(
  depth: np.ndarray,
  *,
  vmin: float | None = None,
  vmax: float | None = None,
  cmap: str = "turbo",
  mask: np.ndarray | None = None,
) -> np.ndarray:
  """Depth [H, W] metres -> RGB uint8 [H, W, 3]; near is warm for turbo. Invalid = black."""
  d = np.asarray(depth, np.float32)
  valid = np.isfinite(d) & (d > 0) if mask is None else np.asarray(mask, bool)
  if vmin is None or vmax is None:
    vals = d[valid]
    lo, hi = np.percentile(vals, [1, 99]) if vals.size else (0.0, 1.0)
    vmin = lo if vmin is None else vmin
    vmax = hi if vmax is None else vmax
  t = np.clip((d - vmin) / max(vmax - vmin, 1e-6), 0, 1)
  rgb = io.apply_colormap(np.round((1 - t) * 255).astype(np.uint8), cmap)
  rgb[~valid] = 0
  return rgb


def colorize_error(
  error: np.ndarray, *, vmax: float | None = None, mask: np.ndarray | None = None
) -> np.ndarray:
  """Absolute error [H, W] -> RGB uint8 (inferno, bright = large); masked-out pixels black."""
  e = np.abs(np.asarray(error, np.float32))
  valid = np.isfinite(e) if mask is None else np.asarray(mask, bool)
  if vmax is None:
    vmax = float(np.percentile(e[valid], 99)) if valid.any() else 1.0
  rgb = io.apply_colormap(
    np.round(np.clip(e / max(vmax, 1e-6), 0, 1) * 255).astype(np.uint8), "inferno"
  )
  rgb[~valid] = 0
  return rgb


def to_u8(rgb: np.ndarray) -> np.ndarray:
  rgb = np.asarray(rgb)
  if rgb.dtype == np.uint8:
    return rgb.copy()
  return np.clip(np.round(np.nan_to_num(rgb) * 255), 0, 255).astype(np.uint8)


def colour_bar(
  height: int, width: int, vmin: float, vmax: float, cmap: str = "turbo"
) -> np.ndarray:
  """A vertical colour bar [height, width, 3] labelled with its range in metres."""
  ramp = np.linspace(255, 0, height, dtype=np.float32)[:, None].repeat(width // 2, 1)
  bar = np.zeros((height, width, 3), np.uint8)
  bar[:, : width // 2] = io.apply_colormap(np.round(255 - ramp).astype(np.uint8), cmap)
  io.put_text(bar, f"{vmin:.2f}m", (width // 2 + 2, 14), 0.4)
  io.put_text(bar, f"{vmax:.2f}m", (width // 2 + 2, height - 6), 0.4)
  return bar


def depth_with_colour_bar(depth: np.ndarray, *, cmap: str = "turbo") -> np.ndarray:
  """Depth [H, W] metres -> RGB uint8 [H, W + 64, 3]: colour-mapped over its 1st to 99th
  percentile, with a colour bar labelled in metres on the right."""
  lo, hi = float(np.percentile(depth, 1)), float(np.percentile(depth, 99))
  coloured = colorize_depth(depth, vmin=lo, vmax=hi, cmap=cmap)
  return np.concatenate([coloured, colour_bar(depth.shape[0], 64, lo, hi, cmap=cmap)], axis=1)


def panel(
  tiles: list[tuple[str, np.ndarray]], *, columns: int | None = None, label: bool = True
) -> np.ndarray:
  """Labelled grid of (title, RGB image) tiles, all resized to the first tile's size."""
  if not tiles:
    raise ValueError("tiles: need at least one (title, image)")
  h, w = np.shape(tiles[0][1])[:2]
  cells = []
  for title, image in tiles:
    im = to_u8(image)
    if im.ndim == 2:
      im = np.repeat(im[..., None], 3, -1)
    if im.shape[:2] != (h, w):
      im = io.resize(im, h, w, nearest=True)
    if label and title:
      io.put_text(im, title, (6, 18))
    cells.append(im)
  columns = columns or len(cells)
  while len(cells) % columns:
    cells.append(np.zeros_like(cells[0]))
  rows = [np.concatenate(cells[i : i + columns], axis=1) for i in range(0, len(cells), columns)]
  return np.concatenate(rows, axis=0)


def training_panel(
  inputs: dict, outputs: dict, *, d_max: float = 8.0, index: int = 0
) -> np.ndarray:
  """Input, GT, coarse, final, |error| and synthesised views of one example (RGB uint8)."""
  gt = np.asarray(inputs["depth"][index])
  mask = gt > 0
  vmax = float(np.percentile(gt[mask], 99)) if mask.any() else d_max
  tiles = [
    ("input", inputs["rgb"][index]),
    ("GT depth", colorize_depth(gt, vmin=0.0, vmax=vmax, mask=mask)),
  ]
  if "coarse" in outputs:
    tiles.append(("coarse", colorize_depth(outputs["coarse"][index], vmin=0.0, vmax=vmax)))
  final = np.asarray(outputs["depth"][index])
  tiles.append(("final", colorize_depth(final, vmin=0.0, vmax=vmax)))
  tiles.append(("|error| final", colorize_error(final - gt, mask=mask)))
  for m, view in enumerate(
    np.asarray(outputs.get("synth", np.zeros((1, 0)))[index]) if "synth" in outputs else []
  ):
    tiles.append((f"synth view {m}", view))
  return panel(tiles, columns=2)
