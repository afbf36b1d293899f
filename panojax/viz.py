"""Pictures: colour-mapped depth, error maps and labelled panels (RGB uint8 arrays)."""

import numpy as np

from panojax import io


def colorize_depth(depth, *, vmin=None, vmax=None, cmap="turbo", mask=None):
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


def colorize_error(error, *, vmax=None, mask=None):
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


def to_u8(rgb):
  rgb = np.asarray(rgb)
  if rgb.dtype == np.uint8:
    return rgb.copy()
  return np.clip(np.round(np.nan_to_num(rgb) * 255), 0, 255).astype(np.uint8)


def colour_bar(height, width, vmin, vmax, cmap="turbo"):
  """A vertical colour bar [height, width, 3] labelled with its range in metres."""
  ramp = np.linspace(255, 0, height, dtype=np.float32)[:, None].repeat(width // 2, 1)
  bar = np.zeros((height, width, 3), np.uint8)
  bar[:, : width // 2] = io.apply_colormap(np.round(255 - ramp).astype(np.uint8), cmap)
  io.put_text(bar, f"{vmin:.2f}m", (width // 2 + 2, 14), 0.4)
  io.put_text(bar, f"{vmax:.2f}m", (width // 2 + 2, height - 6), 0.4)
  return bar


def panel(tiles, *, columns=None, label=True):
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


def training_panel(inputs, outputs, *, d_max=8.0, index=0):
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


_PALETTE = (
  (31, 119, 180),
  (255, 127, 14),
  (44, 160, 44),
  (214, 39, 40),
  (148, 103, 189),
  (140, 86, 75),
  (227, 119, 194),
  (127, 127, 127),
)


def line_plot(series, *, title="", xlabel="", ylabel="", log_y=False, size=(360, 560)):
  """A line chart of {label: (x [N], y [N])} as RGB uint8 [H, W, 3] (white background)."""
  if not series:
    raise ValueError("series: need at least one (x, y)")
  h, w = size
  left, right, top, bottom = 62, 150, 28, 34
  image = np.full((h, w, 3), 255, np.uint8)
  xs = np.concatenate([np.asarray(x, np.float64) for x, _ in series.values()])
  ys = np.concatenate([np.asarray(y, np.float64) for _, y in series.values()])
  tf = (lambda v: np.log10(np.maximum(v, 1e-12))) if log_y else (lambda v: v)
  finite = np.isfinite(tf(ys))
  y_lo, y_hi = (tf(ys)[finite].min(), tf(ys)[finite].max()) if finite.any() else (0.0, 1.0)
  x_lo, x_hi = xs.min(), xs.max()
  y_hi, x_hi = max(y_hi, y_lo + 1e-9), max(x_hi, x_lo + 1e-9)
  to_px = lambda x, y: np.stack(
    [
      left + (x - x_lo) / (x_hi - x_lo) * (w - left - right),
      h - bottom - (tf(y) - y_lo) / (y_hi - y_lo) * (h - top - bottom),
    ],
    -1,
  )
  axis = [(left, top), (left, h - bottom), (w - right, h - bottom)]
  io.draw_polyline(image, axis, (0, 0, 0))
  dark = (0, 0, 0)
  for frac in (0.0, 0.5, 1.0):
    yv = y_lo + frac * (y_hi - y_lo)
    label = f"{10**yv:.3g}" if log_y else f"{yv:.3g}"
    io.put_text(
      image, label, (4, int(h - bottom - frac * (h - top - bottom)) + 4), 0.35, dark, outline=False
    )
    xv = x_lo + frac * (x_hi - x_lo)
    io.put_text(
      image,
      f"{xv:.4g}",
      (int(left + frac * (w - left - right)) - 12, h - bottom + 14),
      0.35,
      dark,
      outline=False,
    )
  io.put_text(image, title, (left, 18), 0.45, dark, outline=False)
  io.put_text(image, xlabel, ((w - right + left) // 2 - 12, h - 6), 0.4, dark, outline=False)
  io.put_text(image, ylabel, (4, 18), 0.4, dark, outline=False)
  for i, (label, (x, y)) in enumerate(series.items()):
    colour = _PALETTE[i % len(_PALETTE)]
    io.draw_polyline(image, to_px(np.asarray(x, np.float64), np.asarray(y, np.float64)), colour, 2)
    yl = top + 16 * i + 8
    io.draw_polyline(image, [(w - right + 8, yl), (w - right + 24, yl)], colour, 2)
    io.put_text(image, str(label)[:18], (w - right + 28, yl + 4), 0.35, dark, outline=False)
  return image
