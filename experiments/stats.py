"""Intervals for the ablations' claims: paired over seeds, corrected for the number of claims.

A claim "row A beats row B" is judged on the per-seed paired difference of test Abs Rel,
d_s = mean_i A[s, i] - mean_i B[s, i] (seed s sets the initialisation and the data order of
both rows; i runs over the same test images). The verdict uses the t-interval of mean(d_s):
with 3 to 5 seeds a bootstrap over seeds has too few distinct resamples to estimate its own
spread, while the t-interval accounts for the small number of seeds. The two-level bootstrap
(seeds, then test images) is reported beside it as a check that also lets the test set vary.
Across a report's claims the p-values are Holm-adjusted; a claim's verdict is "holds" when the
adjusted p is below alpha and the mean difference is in the paper's direction, "fails" when
it is below alpha the other way, and "inconclusive" otherwise.
"""

import math

import numpy as np
from scipy import stats as scipy_stats


def paired_t(diffs, *, level=0.95):
  """(mean, low, high, two-sided p) of the t-interval of the mean of `diffs` [n]."""
  d = np.asarray(diffs, np.float64)
  n = d.size
  mean = float(d.mean()) if n else math.nan
  if n < 2:
    return mean, math.nan, math.nan, math.nan
  se = float(d.std(ddof=1) / math.sqrt(n))
  if se == 0.0:
    return mean, mean, mean, 0.0 if mean != 0.0 else 1.0
  q = float(scipy_stats.t.ppf(0.5 + level / 2, n - 1))
  p = float(2 * scipy_stats.t.sf(abs(mean) / se, n - 1))
  return mean, mean - q * se, mean + q * se, p


def two_level_bootstrap(diff, *, num=10000, level=0.95, seed=0):
  """Percentile interval (low, high) of the mean of `diff` [seeds, images] (A - B per seed and
  test image), resampling seeds and then images with replacement; each replicate draws one set
  of images for all its seeds (the rows were evaluated on the same images)."""
  d = np.asarray(diff, np.float64)
  n_seeds, n_images = d.shape
  rng = np.random.default_rng(seed)
  seeds = rng.integers(0, n_seeds, (num, n_seeds))
  images = rng.integers(0, n_images, (num, n_images))
  w_seed = np.stack([np.bincount(s, minlength=n_seeds) for s in seeds]) / n_seeds
  w_image = np.stack([np.bincount(i, minlength=n_images) for i in images]) / n_images
  means = np.einsum("bs,si,bi->b", w_seed, d, w_image)
  tail = (1 - level) / 2
  return float(np.quantile(means, tail)), float(np.quantile(means, 1 - tail))


def holm(p_values, num_tests=None):
  """Holm-adjusted p-values (same order as given; NaN stays NaN and is not counted).
  `num_tests` (at least the number of p-values) counts tests planned but not yet run, so that
  a verdict does not change when their results arrive."""
  p = np.asarray(p_values, np.float64)
  out = np.full(p.shape, np.nan)
  idx = [i for i in np.argsort(p, kind="stable") if not math.isnan(p[i])]
  m = len(idx) if num_tests is None else max(num_tests, len(idx))
  running = 0.0
  for rank, i in enumerate(idx):
    running = max(running, min(1.0, (m - rank) * p[i]))
    out[i] = running
  return out


def detectable_difference(sd, n, num_tests, *, alpha=0.05):
  """The smallest |mean Δ| over `n` seeds, with seed spread `sd` (of the per-seed differences),
  that the paired t-test passes at Holm's first step over `num_tests` claims (two-sided p <
  alpha / num_tests): the least a claim needs to hold alone. `sd` is the one measured, so this
  is an estimate of the test's reach, not a bound."""
  if n < 2 or math.isnan(sd):
    return math.nan
  q = float(scipy_stats.t.ppf(1 - alpha / (2 * num_tests), n - 1))
  return q * sd / math.sqrt(n)


def seeds_needed(sd, target, num_tests, *, alpha=0.05, most=1000):
  """The fewest seeds at which `detectable_difference` falls below `target` (None above `most`)."""
  for n in range(2, most + 1):
    if detectable_difference(sd, n, num_tests, alpha=alpha) < target:
      return n
  return None


def verdict(mean, p_adjusted, *, alpha=0.05):
  """ "holds" / "fails" / "inconclusive" for a claim "A beats B" (A - B < 0 on Abs Rel)."""
  if math.isnan(p_adjusted) or p_adjusted >= alpha:
    return "inconclusive"
  return "holds" if mean < 0 else "fails"
