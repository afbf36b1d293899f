import hypothesis
import hypothesis.strategies as st
import jax
import numpy as np
import pytest
from jax.test_util import check_grads

from panojax import sampling
from tests import reference as ref

H, W, C = 8, 16, 3
IMAGE = np.random.default_rng(0).uniform(size=(H, W, C)).astype(np.float32)
sample_clamp = jax.jit(lambda im, r, c: sampling.sample_bilinear(im, r, c, poles="clamp"))
sample_zeros = jax.jit(lambda im, r, c: sampling.sample_bilinear(im, r, c, poles="zeros"))


@hypothesis.given(
  r=st.lists(st.floats(-2.0, H + 1.0), min_size=5, max_size=5),
  c=st.lists(st.floats(-3 * W, 3 * W), min_size=5, max_size=5),
)
def test_bilinear_matches_reference_with_seam_and_poles(r, c):
  r, c = np.float32(r), np.float32(c)
  np.testing.assert_allclose(
    sample_clamp(IMAGE, r, c), ref.bilinear(IMAGE, r, c, "clamp"), atol=1e-5
  )
  np.testing.assert_allclose(
    sample_zeros(IMAGE, r, c), ref.bilinear(IMAGE, r, c, "zeros"), atol=1e-5
  )


def test_integer_positions_read_pixels_and_seam_wraps():
  np.testing.assert_allclose(sampling.sample_bilinear(IMAGE, 3.0, 5.0), IMAGE[3, 5])
  np.testing.assert_allclose(sampling.sample_bilinear(IMAGE, 3.0, W + 5.0), IMAGE[3, 5])
  mid = sampling.sample_bilinear(IMAGE, 2.0, W - 0.5)
  np.testing.assert_allclose(mid, 0.5 * (IMAGE[2, -1] + IMAGE[2, 0]), atol=1e-6)


def test_sample_rows_equals_bilinear_at_own_column():
  rows = np.random.default_rng(1).uniform(-1, H, (4, H, W)).astype(np.float32)
  cols = np.broadcast_to(np.arange(W, dtype=np.float32), rows.shape)
  for poles in sampling.POLE_MODES:
    np.testing.assert_allclose(
      sampling.sample_rows(IMAGE, rows, poles=poles),
      sampling.sample_bilinear(IMAGE, rows, cols, poles=poles),
      atol=1e-6,
    )


def test_gradients_wrt_values_and_positions():
  rng = np.random.default_rng(2)
  # Away from integer positions, where bilinear interpolation is smooth.
  r = rng.integers(0, H - 1, 6) + rng.uniform(0.2, 0.8, 6)
  c = rng.integers(-W, 2 * W, 6) + rng.uniform(0.2, 0.8, 6)
  with jax.enable_x64(True):
    image = IMAGE.astype(np.float64)
    check_grads(
      lambda im, r, c: sampling.sample_bilinear(im, r, c),
      (image, r, c),
      order=1,
      modes=["rev"],
      eps=1e-4,
    )
    rows = r.reshape(1, 6, 1) * np.ones((1, 1, 2))
    im2 = rng.uniform(size=(6, 12, 2))
    check_grads(
      lambda im, rr: sampling.sample_rows(im, rr),
      (im2, rows[:, :, :1].repeat(12, 2)),
      order=1,
      modes=["rev"],
      eps=1e-4,
    )


def test_bad_pole_mode():
  with pytest.raises(ValueError, match="poles"):
    sampling.sample_bilinear(IMAGE, 1.0, 1.0, poles="wrap")
