"""Depth metrics (Eigen et al.) under the two protocols of docs/design.md, section 6.

Per image, over valid pixels d_min < gt <= d_max: AbsRel, SqRel, RMSE, RMSElog, delta < 1.25^k.
"metric" compares the prediction as it is; "median" first scales it by median(gt) /
median(pred) over the image's valid pixels (the protocol of the paper's code and OmniDepth).
Latitude-weighted variants weight each pixel by cos(lat) (its area on the sphere). Images are
averaged with equal weight; an image without valid pixels gives NaN and is skipped (counted in
`num_skipped`). A non-finite prediction at a valid pixel is infinitely wrong: its image's errors
are inf, and so is their average, so that a diverged model cannot look better by losing images.
"""

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from panojax import geometry

NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
HEADERS = ("Abs Rel", "Sq Rel", "RMSE", "RMSElog", "δ<1.25", "δ<1.25²", "δ<1.25³")
PROTOCOLS = ("metric", "median")


def valid_depth(
  gt: ArrayLike, d_min: float, d_max: float, mask: ArrayLike | None = None
) -> jax.Array:
  """The pixels with ground truth: d_min < gt <= d_max, and the reader's mask if given."""
  valid = (gt > d_min) & (gt <= d_max)
  return valid if mask is None else valid & mask.astype(bool)


def _masked_median(x, valid):
  """Median of x over valid entries (lower median for even counts, as numpy's 50% 'lower')."""
  n = jnp.sum(valid)
  s = jnp.sort(jnp.where(valid, x, jnp.inf).reshape(-1))
  return s[jnp.maximum((n - 1) // 2, 0)]


def _finite_or_inf(x):
  return jnp.where(jnp.isfinite(x), x, jnp.inf)


def image_metrics(
  pred: ArrayLike,
  gt: ArrayLike,
  *,
  d_min: float = 0.1,
  d_max: float = 10.0,
  mask: ArrayLike | None = None,
  protocol: str = "metric",
  lat_weighted: bool = False,
) -> dict[str, jax.Array]:
  """Metrics of one image. pred, gt: [H, W] metres. Returns a dict of scalars."""
  if protocol not in PROTOCOLS:
    raise ValueError(f"protocol: expected one of {PROTOCOLS}, got {protocol!r}")
  valid = valid_depth(gt, d_min, d_max, mask)
  pred = _finite_or_inf(jnp.asarray(pred, jnp.float32))
  if protocol == "median":
    pred = _finite_or_inf(pred * _masked_median(gt, valid) / _masked_median(pred, valid))
  pred = jnp.maximum(pred, 1e-6)
  w = valid.astype(jnp.float32)
  if lat_weighted:
    lat, _ = geometry.erp_grid(*gt.shape)
    w = w * jnp.cos(lat)
  total = jnp.sum(w)
  safe_gt = jnp.where(valid, gt, 1.0)
  mean = lambda v: jnp.where(total > 0, jnp.sum(jnp.where(valid, v, 0.0) * w) / total, jnp.nan)
  ratio = jnp.maximum(pred / safe_gt, safe_gt / pred)
  diff = pred - safe_gt
  return {
    "abs_rel": mean(jnp.abs(diff) / safe_gt),
    "sq_rel": mean(diff * diff / safe_gt),
    "rmse": jnp.sqrt(mean(diff * diff)),
    "rmse_log": jnp.sqrt(mean((jnp.log(pred) - jnp.log(safe_gt)) ** 2)),
    "delta1": mean((ratio < 1.25).astype(jnp.float32)),
    "delta2": mean((ratio < 1.25**2).astype(jnp.float32)),
    "delta3": mean((ratio < 1.25**3).astype(jnp.float32)),
  }


def batch_metrics(
  pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None = None, **kwargs: Any
) -> dict[str, jax.Array]:
  """Per-image metrics of a batch [B, H, W]: dict of [B] arrays."""
  if mask is None:
    return jax.vmap(lambda p, g: image_metrics(p, g, **kwargs))(pred, gt)
  return jax.vmap(lambda p, g, m: image_metrics(p, g, mask=m, **kwargs))(pred, gt, mask)


class Accumulator:
  """Collects per-image metrics over batches (host side) and averages over images."""

  def __init__(self):
    self.values = {}

  def add(self, per_image: dict, prefix: str = "") -> None:
    for k, v in per_image.items():
      self.values.setdefault(prefix + k, []).extend(np.asarray(v, np.float64).ravel().tolist())

  def result(self) -> dict:
    out = {}
    skipped = 0
    for k, v in self.values.items():
      a = np.asarray(v)
      empty = np.isnan(a)  # no valid pixels; inf (a non-finite prediction) is kept
      skipped = max(skipped, int(empty.sum()))
      out[k] = float(a[~empty].mean()) if (~empty).any() else float("nan")
    out["num_images"] = max((len(v) for v in self.values.values()), default=0)
    out["num_skipped"] = skipped
    return out


def table(results: dict, *, protocols: Sequence[str] = PROTOCOLS, prefix: str = "") -> str:
  """A Markdown table, one row per protocol, in the paper's column order."""
  lines = ["| protocol | " + " | ".join(HEADERS) + " |", "|---|" + "---:|" * len(HEADERS)]
  for p in protocols:
    vals = [results.get(f"{prefix}{p}/{n}", float("nan")) for n in NAMES]
    lines.append(f"| {p} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
  return "\n".join(lines)
