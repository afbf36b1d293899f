"""3x3 stride-1 convolutions by Winograd's minimal filtering, F(4x4, 3x3) (Lavin & Gray, "Fast
Algorithms for Convolutional Neural Networks", CVPR 2016).

Each 4x4 block of outputs is computed from a 6x6 tile of the input as
`A^T [(G g G^T) * (B^T d B)] A`: per tile 36 products per (Cin, Cout) pair instead of 144, as 36
batched matmuls [tiles, Cin] x [Cin, Cout]; the transforms are adds and scalings of strided
slices. The same function as the direct convolution in exact arithmetic (to 1e-14 in float64);
in float32 its rounding error is about ten times the direct convolution's: for 128 -> 128
channels, relative to the largest output, 2.5-4.0e-6 against 2.5-3.0e-7 (three random inputs,
tests/test_winograd.py). The interpolation points 0, 1, -1, 2, -1/2 (and infinity) give about
2.4x less error than Lavin's 0, +-1, +-2 (6.0-8.5e-6 on the same inputs).

Under the "cpu" kernel policy `ops.conv2d` uses it where Cin * Cout >= `MIN_CHANNEL_PRODUCT`
and there are at least `MIN_TILES` output tiles (two 64x128 images): in the default models,
PSMNet's 128-channel layers on the M + 1 views. Below that the small matmuls run at a fraction
of a large one's rate and the direct form is faster (docs/benchmarks.md, "Kernel choices").

The gradient is a custom VJP: the input gradient is the same Winograd convolution of the padded
cotangent with the flipped, transposed kernel; the kernel gradient is XLA's (a transform of it
would need a different tiling).
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

MIN_CHANNEL_PRODUCT = 128 * 128
MIN_TILES = 1024
POINTS = (0.0, 1.0, -1.0, 2.0, -0.5)  # the finite interpolation points (and infinity)
OUT, TAPS = 4, 3  # F(OUT, TAPS); tiles of OUT + TAPS - 1 = 6
_DN2 = ("NHWC", "HWIO", "NHWC")


def transforms(
  points: Sequence[float] = POINTS, out: int = OUT, taps: int = TAPS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Toom-Cook matrices (B^T [n, n], G [n, taps], A^T [out, n]), n = out + taps - 1, for the
  correlation y[p] = sum_j d[p + j] g[j] of a length-n tile d with a length-`taps` filter g:
  y = A^T ((G g) * (B^T d)).

  With M_i(x) = prod_{k != i} (x - a_k): row i of B^T holds the coefficients of M_i (the last
  row those of prod_k (x - a_k), the point at infinity), row i of G is a_i^j / M_i(a_i), and
  column i of A^T is a_i^p."""
  a = np.asarray(points, np.float64)
  n = out + taps - 1
  if len(a) != n - 1 or len(set(a.tolist())) != len(a):
    raise ValueError(f"transforms: need {n - 1} distinct points, got {points}")
  bt = np.zeros((n, n))
  g = np.zeros((n, taps))
  at = np.zeros((out, n))
  for i, ai in enumerate(a):
    others = np.delete(a, i)
    bt[i, : n - 1] = np.poly(others)[::-1]  # ascending coefficients of M_i
    g[i] = ai ** np.arange(taps) / np.prod(ai - others)
    at[:, i] = ai ** np.arange(out)
  bt[n - 1] = np.poly(a)[::-1]
  g[n - 1, taps - 1] = 1.0
  at[out - 1, n - 1] = 1.0
  return bt, g, at


_BT, _G, _AT = transforms()


def _combine(coefs, arrays):
  """sum_i coefs[i] * arrays[i] over the non-zero coefficients (no multiply by +-1)."""
  out = None
  for c, a in zip(coefs, arrays, strict=True):
    if c == 0:
      continue
    term = a if c == 1 else -a if c == -1 else float(c) * a
    out = term if out is None else out + term
  return out


def _conv_tiles(x, kernel):
  """VALID 3x3 convolution with (H - 2) and (W - 2) multiples of 4."""
  b, h, w, c = x.shape
  n = OUT + TAPS - 1
  th, tw = (h - TAPS + 1) // OUT, (w - TAPS + 1) // OUT
  rows = [x[:, i : i + OUT * (th - 1) + 1 : OUT] for i in range(n)]  # [B, th, W, C]
  rows = [_combine(_BT[a], rows) for a in range(n)]  # B^T along H
  v = []
  for r in rows:
    cols = [r[:, :, j : j + OUT * (tw - 1) + 1 : OUT] for j in range(n)]  # [B, th, tw, C]
    v += [_combine(_BT[bb], cols) for bb in range(n)]  # ... and along W
  v = jnp.stack(v).reshape(n * n, -1, c)  # [36, tiles, C]
  g = jnp.asarray(_G, kernel.dtype)
  u = jnp.einsum("ai,ijco,bj->abco", g, kernel, g).reshape(n * n, c, -1)  # [36, C, O]
  m = jax.lax.dot_general(v, u, (((2,), (1,)), ((0,), (0,))))  # [36, tiles, O]
  m = m.reshape(n, n, b, th, tw, -1)
  rows = [_combine(_AT[p], list(m)) for p in range(OUT)]  # A^T along H
  y = jnp.stack(
    [jnp.stack([_combine(_AT[q], list(r)) for q in range(OUT)], axis=3) for r in rows], axis=2
  )  # [B, th, 4, tw, 4, O]
  return y.reshape(b, th * OUT, tw * OUT, -1)


def _conv_valid(x, kernel):
  b, h, w, c = x.shape
  oh, ow = h - TAPS + 1, w - TAPS + 1
  ph, pw = -oh % OUT, -ow % OUT
  if ph or pw:  # whole tiles: pad the bottom and the right, crop the extra outputs
    x = jnp.pad(x, ((0, 0), (0, ph), (0, pw), (0, 0)))
  return _conv_tiles(x, kernel)[:, :oh, :ow]


@jax.custom_vjp
def conv2d(x: jax.Array, kernel: jax.Array) -> jax.Array:
  """VALID 3x3 stride-1 convolution of x [B, H, W, Cin] (H, W >= 3) with kernel
  [3, 3, Cin, Cout]: [B, H - 2, W - 2, Cout]."""
  if x.ndim != 4 or kernel.shape[:3] != (TAPS, TAPS, x.shape[-1]) or min(x.shape[1:3]) < TAPS:
    raise ValueError(
      f"winograd.conv2d: expected x [B, H >= 3, W >= 3, Cin] and a [3, 3, Cin, "
      f"Cout] kernel, got x {x.shape}, kernel {kernel.shape}"
    )
  return _conv_valid(x, kernel)


def _conv2d_fwd(x, kernel):
  return conv2d(x, kernel), (x, kernel)


def _conv2d_bwd(residuals, g):
  x, kernel = residuals
  flipped = jnp.transpose(kernel[::-1, ::-1], (0, 1, 3, 2))  # [3, 3, Cout, Cin]
  dx = _conv_valid(jnp.pad(g, ((0, 0), (2, 2), (2, 2), (0, 0))), flipped)
  _, kernel_vjp = jax.vjp(
    lambda k: jax.lax.conv_general_dilated(x, k, (1, 1), "VALID", dimension_numbers=_DN2), kernel
  )
  return dx, kernel_vjp(g)[0]


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)


def conv2d_dilated2(x: jax.Array, kernel: jax.Array) -> jax.Array:
  """VALID 3x3 convolution with dilation 2: the four (row, column) parity phases of x are
  independent dilation-1 convolutions, run as one batch of 4 B half-size images."""
  b, h, w, c = x.shape
  oh, ow = h - 4, w - 4
  x = jnp.pad(x, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)))
  hs, ws = x.shape[1] // 2, x.shape[2] // 2
  phases = x.reshape(b, hs, 2, ws, 2, c).transpose(2, 4, 0, 1, 3, 5).reshape(4 * b, hs, ws, c)
  y = conv2d(phases, kernel)  # [4B, hs-2, ws-2, O]
  y = y.reshape(2, 2, b, hs - 2, ws - 2, -1).transpose(2, 3, 0, 4, 1, 5)
  return y.reshape(b, 2 * (hs - 2), 2 * (ws - 2), -1)[:, :oh, :ow]


def applies(
  x_shape: Sequence[int], kernel_shape: Sequence[int], stride: int, dilation: int
) -> bool:
  """Whether `ops.conv2d` takes the Winograd form for a VALID convolution of x_shape
  [B, H, W, Cin] with kernel_shape [kh, kw, Cin, Cout] (see the module docstring)."""
  b, h, w, _ = x_shape
  kh, kw, cin, cout = kernel_shape
  oh, ow = h - 2 * dilation, w - 2 * dilation
  return (
    stride == 1
    and dilation in (1, 2)
    and (kh, kw) == (TAPS, TAPS)
    and cin * cout >= MIN_CHANNEL_PRODUCT
    and min(oh, ow) >= 2 * OUT
    and b * -(-oh // OUT) * -(-ow // OUT) >= MIN_TILES
  )
