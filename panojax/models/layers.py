"""Building blocks shared by the networks (Flax NNX, channels-last).

Padding follows the sphere: horizontally the panorama wraps around the seam (circular
padding), vertically it does not (zeros). 3D convolutions on cost volumes [B, D, H, W, C] wrap
in W too, and zero-pad D and H.

3D convolutions dispatch to the fastest exact formulation for the backend (DESIGN.md section
6). On CPU, XLA's native 3D convolutions are several times slower than summing one 2D
convolution per depth tap ("taps"), which is the default there with panojax's XLA:CPU defaults
(YNNPACK for the dots, Eigen for the 2D convolutions, `panojax.xla_defaults`); without them, an
im2col over the (kh, kw) taps feeding one matmul whose outputs are the kd depth taps, summed
over shifted depth slices ("matmul"), is faster from 32 channels (see `default_impl`).
`conv3d_erp` (the padded "same" convolution the networks use) runs one 2D convolution whose 3
Cout outputs are the three depth taps and sums them shifted, instead of slicing a padded copy
per tap; one-channel outputs (the regression heads, 3D and the CoordNet's 2D one) take
`conv3d_tap_outputs`. The x2 transposed convolution is its sub-pixel (phase) decomposition.
All equal the plain `lax.conv_general_dilated` form (tests check values and gradients); on
GPU/TPU the plain form is used. PSMNet's SPP pools by reshape and mean (`avg_pool`). On CPU a
1x1 convolution and the matmuls of the im2col forms run as 2D matmuls of the flattened pixels
(`matmul_channels`; the tap outputs' matmul is one too, tap-major): XLA:CPU's kernel gradient
of a convolution, or of a dot_general over the volume's axes, copies its operands to a
transposed layout first. On CPU
the 3x3 stride-1 convolutions from 128 x 128 channels (PSMNet's wide layers) are Winograd's
F(4x4, 3x3) (`winograd`): fewer multiplies, ten times the float32 rounding error of the direct
form, exact in exact arithmetic.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from panojax import xla_defaults
from panojax.models import winograd


def he_normal(key, shape, dtype=jnp.float32):
  """He initialisation as flax's `he_normal`: a normal truncated at two standard deviations,
  scaled to variance 2 / fan_in (fan_in = the product of all axes but the last), drawn by numpy
  from the key's bits in a `pure_callback`, so the numbers are the same eagerly, under jit and
  under vmap (one draw per key). XLA:CPU takes 0.5-1.2 s to compile a threefry draw for every
  new kernel shape: 19 of the paper model's 24 s construction and 29 of the tiny model's 34 s,
  in a fresh process; a callback compiles in about 15 ms."""
  if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
    key = jax.random.key_data(key)
  shape = tuple(shape)
  fan_in = math.prod(shape[:-1])
  if len(shape) < 2 or fan_in < 1 or shape[-1] < 1:
    raise ValueError(f"he_normal: expected a kernel shape [..., Cin, Cout] with no empty axis, "
                     f"got {shape}")
  std = math.sqrt(2.0 / fan_in) / 0.87962566103423978  # flax's correction

  def draw(bits):
    rng = np.random.default_rng(np.asarray(bits, np.uint32).ravel())
    x = rng.standard_normal(shape)
    while (out := np.abs(x) > 2).any():
      x[out] = rng.standard_normal(int(out.sum()))
    return (x * std).astype(dtype)

  return jax.pure_callback(draw, jax.ShapeDtypeStruct(shape, dtype), key,
                           vmap_method="sequential")


_DN2 = ("NHWC", "HWIO", "NHWC")
_DN3 = ("NDHWC", "DHWIO", "NDHWC")


IMPLS = ("matmul", "taps", "xla")


def default_impl(channels=None):
  """The 3D-conv form for `channels` input channels: "xla" (native ops) off CPU. On CPU with
  YNNPACK's dot fusion (panojax's default, `panojax.xla_defaults`: the 2D convolutions run on
  Eigen) "taps" (2D convolutions) for every width: the paper's 32-channel level-1 aggregation
  ran forward 3.5 s with "taps" against 4.8 s with "matmul", forward + backward 16.0 s against
  24.9 s. Without it, "matmul" (im2col + matmul) from 32 channels and "taps" below: there the
  32-channel aggregation ran 2.9x faster forward and 1.5x with its gradient with "matmul", but
  whole-model gradients at 256x512 ran 1.5-2.2x slower with "matmul" for every layer (the 9x
  im2col copies of the wide, shallow 16- and 8-channel volumes of levels 2-3), so those stay on
  "taps"."""
  if jax.default_backend() != "cpu":
    return "xla"
  if xla_defaults.ynn_requested():
    return "taps"
  return "matmul" if channels is None or channels >= 32 else "taps"


def pad_erp(x, pad_h, pad_w):
  """Pads [..., H, W, C]: zeros above/below, wrap-around left/right (pad_w <= W)."""
  if pad_w:
    x = jnp.concatenate([x[..., -pad_w:, :], x, x[..., :pad_w, :]], axis=-2)
  if pad_h:
    cfg = [(0, 0)] * x.ndim
    cfg[-3] = (pad_h, pad_h)
    x = jnp.pad(x, cfg)
  return x


def pad_depth(x, before, after):
  """Zero-pads the D axis of [B, D, H, W, C]."""
  return jnp.pad(x, ((0, 0), (before, after), (0, 0), (0, 0), (0, 0)))


def conv2d(x, kernel, *, stride=1, dilation=1):
  """VALID 2D convolution of [B, H, W, Cin] with [kh, kw, Cin, Cout].

  On CPU with panojax's XLA defaults a stride-2 convolution is computed as a stride-1 one on
  the space-to-depth input (`conv2d_stride2_s2d`): XLA:CPU's gradient of a strided convolution
  is an input-dilated convolution, which it runs far slower, about a quarter of the 3D
  aggregation's backward in a profile. On CPU a 1x1 convolution is `matmul_channels` (of the
  strided pixels): XLA:CPU's kernel gradient of the convolution copies the input to a
  transposed layout first. Backward (input and kernel gradients), interleaved: the CoordNet's
  ASPP fuse (64x128, 1280 -> 64 channels) 34 against 79 ms; 2x64x128, 128 -> 32, 5.9 against
  9.6 ms; PSMNet's stride-2 projection (2x128x256, 32 -> 64) 4.0 against 23.6 ms (forward 1.0
  against 6.4 ms by space-to-depth). Without those defaults: 62 against 109, 2.9 against 12.6
  and 3.2 against 14.1 ms. On CPU a one-channel output at stride 1 (the CoordNet's 7x7 head,
  18 -> 1 at 256x512) is `conv3d_tap_outputs` of a one-slice volume: forward 8.9 against
  20.8 ms (159 ms without the defaults), its VJP 11.1 against 29.6 ms. On CPU with those
  defaults a 3x3 stride-1 convolution from 128 x 128 channels (dilation 1 or 2) is Winograd's
  F(4x4, 3x3) (`winograd`; `PANOJAX_WINOGRAD=0` turns it off): PSMNet's feature extractor on
  2 views at 256x512, interleaved in one process, forward 1541 against 1417 ms, forward +
  backward 3.83 against 3.49 s (medians)."""
  on_cpu = jax.default_backend() == "cpu"
  if on_cpu and kernel.shape[:2] == (1, 1):
    return matmul_channels(x[:, ::stride, ::stride], kernel[0, 0])
  if on_cpu and kernel.shape[-1] == 1 and stride == 1 and dilation == 1:
    return conv3d_tap_outputs(x[:, None], kernel[None])[:, 0]
  eigen_convs = on_cpu and xla_defaults.ynn_requested()     # panojax's XLA:CPU defaults
  if eigen_convs and winograd.applies(x.shape, kernel.shape, stride, dilation):
    return winograd.conv2d(x, kernel) if dilation == 1 else winograd.conv2d_dilated2(x, kernel)
  if eigen_convs and stride == 2 and dilation == 1:
    return conv2d_stride2_s2d(x, kernel)
  return jax.lax.conv_general_dilated(x, kernel, (stride, stride), "VALID",
                                      rhs_dilation=(dilation, dilation),
                                      dimension_numbers=_DN2)


def conv2d_stride2_s2d(x, kernel):
  """The VALID stride-2 convolution of [B, H, W, Cin] with [k, k, Cin, Cout] as a stride-1
  convolution: the input's four (row, column) parity phases become 4 Cin channels of a
  [B, ceil(H/2), ceil(W/2)] image, the kernel a [ceil(k/2), ceil(k/2), 4 Cin, Cout] one
  (tap (a, b) of the original goes to (a // 2, b // 2) of phase (a % 2, b % 2), zeros
  elsewhere). Exact (same sums, in another order)."""
  b, h, w, c = x.shape
  k = kernel.shape[0]
  oh, ow = (h - k) // 2 + 1, (w - k) // 2 + 1
  x = jnp.pad(x, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)))
  hs, ws = x.shape[1] // 2, x.shape[2] // 2
  x = x.reshape(b, hs, 2, ws, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, hs, ws, 4 * c)
  ks = (k + 1) // 2
  padded = jnp.pad(kernel, ((0, 2 * ks - k), (0, 2 * ks - k), (0, 0), (0, 0)))
  k2 = padded.reshape(ks, 2, ks, 2, c, -1).transpose(0, 2, 1, 3, 4, 5).reshape(ks, ks, 4 * c, -1)
  y = jax.lax.conv_general_dilated(x, k2, (1, 1), "VALID", dimension_numbers=_DN2)
  return y[:, :oh, :ow]


def matmul_channels(x, w):
  """[..., K] @ [K, N] -> [..., N], as one 2D matmul of the flattened rows.

  Not an einsum over the volume's axes: the gradient of w of such a dot_general contracts
  B, D, H and W, and XLA:CPU first copies both operands to a transposed layout for it; on the
  flattened rows it is one x^T g dot with no copies. Same values to the bit. The tap outputs of
  a one-channel head (then voxel-major, through this function; `conv3d_tap_outputs` now
  contracts the same flattened rows tap-major) with a softmax over depth, forward + backward,
  interleaved: 12x128x256,
  16 channels, 88 -> 69 ms; 24x128x256, 16 channels, 220 -> 132 ms; 48x64x128, 32 channels,
  93 -> 76 ms."""
  return (x.reshape(-1, x.shape[-1]) @ w).reshape(x.shape[:-1] + w.shape[-1:])


def im2col_hw(x, kh, kw, sh=1, sw=1):
  """[B, D, H, W, C] -> [B, D, OH, OW, kh*kw*C]: the VALID (kh, kw) patches, (i, j, c) order.

  Built in two stacks (W taps, then H taps): XLA's CPU concatenate of nine strided slices is
  about twice as slow."""
  b, d, h, w, c = x.shape
  oh, ow = (h - kh) // sh + 1, (w - kw) // sw + 1
  cols = jnp.stack([x[:, :, :, j: j + sw * (ow - 1) + 1: sw] for j in range(kw)], axis=-2)
  cols = cols.reshape(b, d, h, ow, kw * c)
  cols = jnp.stack([cols[:, :, i: i + sh * (oh - 1) + 1: sh] for i in range(kh)], axis=-2)
  return cols.reshape(b, d, oh, ow, kh * kw * c)


def conv3d_valid(x, kernel, *, stride=(1, 1, 1), impl=None):
  """VALID 3D convolution of [B, D, H, W, Cin] with [kd, kh, kw, Cin, Cout].

  impl="xla" is `lax.conv_general_dilated`; "matmul" is an im2col over (kh, kw) and one matmul
  (depth stride 1: the kd taps are output channels, summed over shifted depth slices; stride
  > 1: one matmul per tap on the depth-strided slices); "taps" sums one 2D convolution per
  depth tap. With one output channel at stride 1 both use `conv3d_tap_outputs`. All are
  exact.
  """
  impl = impl or default_impl(x.shape[-1])
  if impl not in IMPLS:
    raise ValueError(f"impl: expected one of {IMPLS}, got {impl!r}")
  if impl == "xla":
    return jax.lax.conv_general_dilated(x, kernel, stride, "VALID", dimension_numbers=_DN3)
  b, d, h, w, c = x.shape
  kd, kh, kw, _, cout = kernel.shape
  sd = stride[0]
  out_d = (d - kd) // sd + 1
  if cout == 1 and tuple(stride) == (1, 1, 1):
    return conv3d_tap_outputs(x, kernel)
  if impl == "matmul":
    cols = im2col_hw(x, kh, kw, *stride[1:])                       # [B, D, OH, OW, K]
    k2 = kernel.reshape(kd, kh * kw * c, cout)
    if sd == 1:
      z = matmul_channels(cols, jnp.transpose(k2, (1, 0, 2)).reshape(-1, kd * cout))
      z = z.reshape(z.shape[:4] + (kd, cout))
      return sum(z[:, t: t + out_d, :, :, t] for t in range(kd))
    return sum(matmul_channels(cols[:, t: t + sd * (out_d - 1) + 1: sd], k2[t])
               for t in range(kd))
  total = None
  for k in range(kd):
    sl = x[:, k: k + sd * (out_d - 1) + 1: sd]                     # [B, out_d, H, W, C]
    if stride[1] == stride[2]:
      y = conv2d(sl.reshape(b * out_d, h, w, c), kernel[k], stride=stride[1])
    else:
      y = jax.lax.conv_general_dilated(sl.reshape(b * out_d, h, w, c), kernel[k], stride[1:],
                                       "VALID", dimension_numbers=_DN2)
    total = y if total is None else total + y
  return total.reshape((b, out_d) + total.shape[1:])


def conv3d_erp(x, kernel, *, stride=1, impl=None):
  """3x3x3 convolution of a cost volume [B, D, H, W, Cin] with ERP padding (zeros in D and H,
  wrap-around in W), stride 1 or 2: [B, D/s, H/s, W/s, Cout] (sizes rounded up).

  With "taps" the depth taps are not sliced out of a depth-padded copy (XLA copies every
  slice). At stride 1 one 2D convolution with 3 Cout outputs (the three depth taps) runs on
  all depth slices, and its three parts are summed shifted by one slice, zeros at the ends.
  (Three convolutions with Cout outputs, one per tap, came first; the one convolution shares
  the input's transposes in the kernel gradient and runs wider matmuls.) Conv3dBN at
  12x128x256, 16 channels, interleaved in one process, forward 53 against 65 ms, forward +
  backward 213 against 238 ms; the level-2 aggregation of the reference-equivalent model
  (12x128x256, 16 channels, 3 hourglasses) 811 against 1030 ms and 3.30 against 3.59 s; the
  paper's level 1 (48x64x128, 32 channels) 1.85 against 2.08 s, with the backward 7.40
  against 7.17 s (medians 7.61 and 7.69 s).
  At stride 2 output slice i takes input slices 2i - 1, 2i and 2i + 1: the even slices go
  through tap 1 and the odd ones through taps 0 and 2 at once (one 2D convolution with
  2 Cout outputs), the tap-0 output shifted by one slice. At 48x64x128, 32 -> 64 channels:
  forward 91 against 108 ms, forward + backward 250 against 279 ms; at 24x32x64, 64 -> 64:
  29 / 62 against 35 / 84 ms.
  Otherwise (and for one output channel) `conv3d_valid` of the padded volume.
  """
  if x.ndim != 5 or kernel.shape[:4] != (3, 3, 3, x.shape[-1]) or stride not in (1, 2):
    raise ValueError(f"conv3d_erp: expected x [B, D, H, W, Cin], a [3, 3, 3, Cin, Cout] kernel "
                     f"and stride 1 or 2, got x {x.shape}, kernel {kernel.shape}, stride {stride}")
  impl = impl or default_impl(x.shape[-1])
  cout = kernel.shape[-1]
  if impl == "taps" and cout > 1:
    xp = pad_erp(x, 1, 1)
    b, d, h, w, c = xp.shape

    def conv(v, k):
      y = conv2d(v.reshape(-1, h, w, c), k, stride=stride)
      return y.reshape((b, v.shape[1]) + y.shape[1:])

    if stride == 1:
      z = conv(xp, jnp.concatenate([kernel[0], kernel[1], kernel[2]], axis=-1))
      z0, z1, z2 = z[..., :cout], z[..., cout: 2 * cout], z[..., 2 * cout:]
      return z1 + pad_depth(z0[:, :-1], 1, 0) + pad_depth(z2[:, 1:], 0, 1)
    out_d = (d + 1) // 2
    odd = conv(xp[:, 1::2], jnp.concatenate([kernel[0], kernel[2]], axis=-1))
    z0, z2 = odd[..., :cout], odd[..., cout:]                      # d // 2 slices each
    return (conv(xp[:, 0::2], kernel[1]) + pad_depth(z0[:, : out_d - 1], 1, 0)
            + pad_depth(z2, 0, out_d - odd.shape[1]))
  return conv3d_valid(pad_depth(pad_erp(x, 1, 1), 1, 1), kernel, stride=(stride,) * 3,
                      impl=impl)


def conv3d_tap_outputs(x, kernel):
  """VALID stride-1 3D convolution for very few output channels (the Cout = 1 regression
  heads): one matmul gives every voxel's contribution to each of the kd*kh*kw taps, then the
  taps are summed over shifted windows (W, then H, then D). At 48x64x128 with 32 channels to
  1, forward 12 ms against 82-88 ms for "taps" (whose 2D convolutions have one output
  channel), its gradient 72 ms against 200-206 ms; 12x128x256 with 16 channels: 9 against
  44-68 ms and 56 against 91-97 ms.

  The matmul's output is tap-major, [taps, voxels] (the voxels' rows contracted with the
  kernel's as the second operand): each tap's contributions are then one contiguous volume,
  and the shifted sums are vector adds. Voxel-major ([voxels, taps]), each sum read one
  value in 27 of a row: one head at 12x130x258, 16 channels, forward 20.5 against 9.5 ms;
  three heads and their softmax regression, forward + backward, 182 against 168 ms
  (12x64x128, 32 channels: 73 against 60 ms; medians, interleaved).

  Args:
    x: [B, D, H, W, Cin]; kernel: [kd, kh, kw, Cin, Cout].
  Returns:
    [B, D - kd + 1, H - kh + 1, W - kw + 1, Cout].
  """
  b, d, h, w, c = x.shape
  kd, kh, kw, _, cout = kernel.shape
  taps = jnp.transpose(kernel, (0, 1, 2, 4, 3)).reshape(-1, c)     # [kd kh kw Cout, Cin]
  z = jax.lax.dot_general(taps, x.reshape(-1, c), (((1,), (1,)), ((), ())))
  z = z.reshape(kd, kh, kw, cout, b, d, h, w)
  ow, oh, od = w - kw + 1, h - kh + 1, d - kd + 1
  z = sum(z[:, :, j, ..., j: j + ow] for j in range(kw))           # [kd, kh, C, B, D, H, OW]
  z = sum(z[:, i, ..., i: i + oh, :] for i in range(kh))           # [kd, C, B, D, OH, OW]
  z = sum(z[t, :, :, t: t + od] for t in range(kd))                # [C, B, OD, OH, OW]
  return jnp.moveaxis(z, 0, -1)


# Transposed x2 convolution (kernel 3, padding 1, output padding 1, as PSMNet's decoder):
# per axis, y[2i] = x[i] w[1] and y[2i + 1] = x[i] w[2] + x[i + 1] w[0] (x[L] = the padding).
# (phase, tap offset) -> kernel index; (0, 1) uses no tap.
_PHASE_TAP = {(0, 0): 1, (1, 0): 2, (1, 1): 0}


def _pad_end(x):
  """One element of padding after the end of D (zeros), H (zeros) and W (wrap-around)."""
  x = jnp.concatenate([x, x[:, :, :, :1]], axis=3)
  return jnp.pad(x, ((0, 0), (0, 1), (0, 1), (0, 0), (0, 0)))


def conv_transpose3d_x2(x, kernel, *, impl=None):
  """Stride-2 transposed 3D convolution doubling D, H and W of [B, D, H, W, Cin].

  Args:
    x: [B, D, H, W, Cin].
    kernel: [3, 3, 3, Cin, Cout] in the forward-convolution orientation of the transpose.
    impl: "xla" (input-dilated convolution), or "taps" / "matmul" (sub-pixel phases: the H/W
      phases are one 2x2 convolution with 4 Cout outputs — a 2D convolution, or an im2col and
      a matmul — the D phases one or two depth taps of it).
  Returns:
    [B, 2D, 2H, 2W, Cout].
  """
  impl = impl or default_impl(x.shape[-1])
  b, d, h, w, cin = x.shape
  cout = kernel.shape[-1]
  xp = _pad_end(x)
  if impl == "xla":
    flipped = kernel[::-1, ::-1, ::-1]
    y = jax.lax.conv_general_dilated(xp, flipped, (1, 1, 1), [(1, 1)] * 3,
                                     lhs_dilation=(2, 2, 2), dimension_numbers=_DN3)
    return y[:, : 2 * d, : 2 * h, : 2 * w]
  if impl not in IMPLS:
    raise ValueError(f"impl: expected one of {IMPLS}, got {impl!r}")

  def subpixel_kernel(kd):
    """[2, 2, Cin, 4 Cout]: the four (ph, pw) phases of depth tap kd as 2x2 kernels."""
    k = jnp.zeros((2, 2, cin, 2, 2, cout), kernel.dtype)
    for (ph, oh), ih in _PHASE_TAP.items():
      for (pw, ow), iw in _PHASE_TAP.items():
        k = k.at[oh, ow, :, ph, pw, :].set(kernel[kd, ih, iw])
    return k.reshape(2, 2, cin, 4 * cout)

  phases = []
  for pd in (0, 1):
    total = None
    for (p, od), kd in _PHASE_TAP.items():
      if p != pd:
        continue
      sl = xp[:, od: od + d]                                       # [B, D, H+1, W+1, Cin]
      if impl == "matmul":
        y = matmul_channels(im2col_hw(sl, 2, 2), subpixel_kernel(kd).reshape(4 * cin, 4 * cout))
      else:
        y = conv2d(sl.reshape(b * d, h + 1, w + 1, cin), subpixel_kernel(kd))
      total = y if total is None else total + y
    phases.append(total.reshape(b, d, h, w, 2, 2, cout))
  y = jnp.stack(phases, axis=2)                                    # [B, D, 2, H, W, 2, 2, C]
  y = jnp.transpose(y, (0, 1, 2, 3, 5, 4, 6, 7))                   # [B, D, 2, H, 2, W, 2, C]
  return y.reshape(b, 2 * d, 2 * h, 2 * w, cout)


_HALVING_MIN_SIZE = 1 << 18


def _channel_sum(a):
  """Sum of [..., W, C] over all axes but the last: rows of W*C values added pairwise (the
  two halves of the rows while their number is even), then the rest, then over W.

  XLA:CPU rewrites a long reduction into a 32-wide reduce-window and a reduce, which it does
  not vectorise; the halving adds are vector adds that fuse with the producer. A
  training-mode BatchNorm with ReLU (statistics and normalisation) of [1, 64, 128, 256] took
  5.5 ms with one sum over the rows against 1.8 ms, [1, 64, 128, 64] 1.5 against 0.6 ms. The
  reference-equivalent model, interleaved in one process: forward 2217 against 2060 ms and
  2142 against 1997 ms (medians of 7 and 9), training step 7.79 against 7.37 s (medians of
  4). Arrays of fewer than 2^18 values keep the one sum: there the reduce-window costs little,
  and the halving adds' fused loops compile longer (the tiny model's train step, all halved,
  35 against 31 s, means of five; the default tests from an empty cache 16 min 46 s, and
  16 min 26 s with the threshold). (Before the row sums, nnx.BatchNorm's reduction of a
  [12, 128, 256, 16] volume took 52 ms forward + backward, against 16 ms.)"""
  c = a.shape[-1]
  rows = a.reshape(-1, a.shape[-2] * c)
  if a.size >= _HALVING_MIN_SIZE:
    while rows.shape[0] > 1 and rows.shape[0] % 2 == 0:
      half = rows.shape[0] // 2
      rows = rows[:half] + rows[half:]
  return rows.sum(axis=0).reshape(-1, c).sum(axis=0)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def batch_norm(x, scale, bias, epsilon=1e-5, relu=False):
  """Training-mode BatchNorm over all axes but the last, optionally followed by ReLU.

  Args:
    x: [..., W, C]; scale, bias: [C].
  Returns:
    (y [..., W, C], mean [C], var [C]): the batch's mean and (biased) variance, two-pass
    (E[(x - mean)^2]): at mean 10 and std 0.5 its relative error was 1e-7, against 1e-4 for
    E[x^2] - E[x]^2 over the same row sums and 1e-3 for nnx.BatchNorm's fast variance; no
    slower here (fused with the normalisation). The VJP is the closed form (two passes over
    x), with the gradients of mean and var included.
  """
  return _batch_norm_fwd(x, scale, bias, epsilon, relu)[0]


def _batch_norm_fwd(x, scale, bias, epsilon, relu):
  if x.ndim < 2 or scale.shape != x.shape[-1:] or bias.shape != x.shape[-1:]:
    raise ValueError(f"batch_norm: expected x [..., W, C] with scale and bias [C], got x "
                     f"{x.shape}, scale {scale.shape}, bias {bias.shape}")
  n = x.size // x.shape[-1]
  mean = _channel_sum(x) / n
  centred = x - mean
  var = _channel_sum(jnp.square(centred)) / n
  rstd = jax.lax.rsqrt(var + epsilon)
  y = centred * (rstd * scale) + bias
  if relu:
    y = jax.nn.relu(y)
  return (y, mean, var), (x, mean, rstd, scale, bias)


def _batch_norm_bwd(epsilon, relu, residuals, cotangents):
  x, mean, rstd, scale, bias = residuals
  g, g_mean, g_var = cotangents
  n = x.size // x.shape[-1]
  centred = x - mean
  if relu:      # the forward's pre-activation, recomputed (same expression, same mask)
    g = jnp.where(centred * (rstd * scale) + bias > 0, g, 0.0)
  xhat = centred * rstd
  d_bias = _channel_sum(g)
  d_scale = _channel_sum(g * xhat)
  dx = (scale * rstd) * (g - d_bias / n - xhat * (d_scale / n))
  dx = dx + g_mean / n + centred * (2.0 * g_var / n)
  return dx, d_scale, d_bias


batch_norm.defvjp(_batch_norm_fwd, _batch_norm_bwd)


class BatchNorm(nnx.BatchNorm):
  """nnx.BatchNorm over the last axis (same variables, `nnx.view(use_running_average=...)`),
  training mode through the fused `batch_norm`, with an optional ReLU."""

  def __call__(self, x, *, relu=False):
    if self.use_running_average:
      y = super().__call__(x)
      return jax.nn.relu(y) if relu else y
    y, mean, var = batch_norm(x, self.scale[...], self.bias[...], self.epsilon, relu)
    m = self.momentum
    # set_value, not `[...] =`: flax's indexed set compares the tracers' shardings, and each
    # such getattr on a tracer builds an error message that walks the whole jaxpr so far
    # (quadratic in the model's size): the tiny model's train step traced in 5.5 s, now 3.8 s.
    self.mean.set_value(jax.lax.stop_gradient(m * self.mean[...] + (1 - m) * mean))
    self.var.set_value(jax.lax.stop_gradient(m * self.var[...] + (1 - m) * var))
    return y


class Conv2d(nnx.Module):
  """2D convolution with ERP padding ("same" output size, divided by the stride)."""

  def __init__(self, cin, cout, kernel=3, *, stride=1, dilation=1, use_bias=False,
               kernel_init=he_normal, rngs: nnx.Rngs):
    self.kernel = nnx.Param(kernel_init(rngs.params(), (kernel, kernel, cin, cout), jnp.float32))
    self.bias = nnx.Param(jnp.zeros((cout,), jnp.float32)) if use_bias else None
    self.stride, self.dilation = stride, dilation
    self.pad = dilation * (kernel - 1) // 2

  def __call__(self, x):
    y = conv2d(pad_erp(x, self.pad, self.pad), self.kernel[...], stride=self.stride,
               dilation=self.dilation)
    return y if self.bias is None else y + self.bias[...]


class ConvBN(nnx.Module):
  """Conv2d + BatchNorm (+ ReLU)."""

  def __init__(self, cin, cout, kernel=3, *, stride=1, dilation=1, relu=True, rngs: nnx.Rngs):
    self.conv = Conv2d(cin, cout, kernel, stride=stride, dilation=dilation, rngs=rngs)
    self.bn = BatchNorm(cout, momentum=0.9, rngs=rngs)
    self.relu = relu

  def __call__(self, x):
    return self.bn(self.conv(x), relu=self.relu)


class Conv3d(nnx.Module):
  """3x3x3 convolution of cost volumes [B, D, H, W, C], stride 1 or 2, ERP padding."""

  def __init__(self, cin, cout, *, stride=1, use_bias=False, impl=None, rngs: nnx.Rngs):
    self.kernel = nnx.Param(he_normal(rngs.params(), (3, 3, 3, cin, cout)))
    self.bias = nnx.Param(jnp.zeros((cout,), jnp.float32)) if use_bias else None
    self.stride, self.impl = stride, impl

  def __call__(self, x):
    y = conv3d_erp(x, self.kernel[...], stride=self.stride, impl=self.impl)
    return y if self.bias is None else y + self.bias[...]


class ConvTranspose3d(nnx.Module):
  """x2 transposed 3x3x3 convolution of cost volumes (PSMNet's hourglass decoder)."""

  def __init__(self, cin, cout, *, impl=None, rngs: nnx.Rngs):
    self.kernel = nnx.Param(he_normal(rngs.params(), (3, 3, 3, cin, cout)))
    self.impl = impl

  def __call__(self, x):
    return conv_transpose3d_x2(x, self.kernel[...], impl=self.impl)


class Conv3dBN(nnx.Module):
  def __init__(self, cin, cout, *, stride=1, relu=True, impl=None, rngs: nnx.Rngs):
    self.conv = Conv3d(cin, cout, stride=stride, impl=impl, rngs=rngs)
    self.bn = BatchNorm(cout, momentum=0.9, rngs=rngs)
    self.relu = relu

  def __call__(self, x):
    return self.bn(self.conv(x), relu=self.relu)


def upsample_bilinear(x, height, width):
  """Upsamples [B, H, W, C] by an integer factor with half-pixel centres, wrapping in longitude
  (so the seam columns interpolate with their true neighbours)."""
  b, h, w, c = x.shape
  if (h, w) == (height, width):
    return x
  if width % w or height % h or width // w != height // h:
    raise ValueError(f"upsample_bilinear: {h}x{w} -> {height}x{width} is not an integer x-factor")
  xp = pad_erp(x, 0, 1)
  scale_w = width / w
  pad_out = int(round(scale_w))
  y = jax.image.resize(xp, (b, height, width + 2 * pad_out, c), "linear")
  return y[:, :, pad_out: pad_out + width]


def avg_pool(x, kh, kw):
  """Average pooling of [B, H, W, C] over non-overlapping kh x kw windows (VALID, stride = the
  window): [B, H // kh, W // kw, C], as a reshape and a mean. The gradient of the same pool as
  `lax.reduce_window` is a window sum over a padded, dilated cotangent: PSMNet's four SPP pools
  (64 to 8 pixels on a [2, 64, 128, 128] map) took 655 ms forward + backward that way against
  18 ms, a tenth of the reference-equivalent model's training step."""
  if x.ndim != 4 or not (1 <= kh <= x.shape[1] and 1 <= kw <= x.shape[2]):
    raise ValueError(f"avg_pool: expected x [B, H, W, C] and a window of 1..H x 1..W, got x "
                     f"{x.shape}, window {kh}x{kw}")
  b, h, w, c = x.shape
  oh, ow = h // kh, w // kw
  return x[:, : oh * kh, : ow * kw].reshape(b, oh, kh, ow, kw, c).mean(axis=(2, 4))


class ASPP(nnx.Module):
  """Atrous spatial pyramid pooling: 1x1, three dilated 3x3 (6/12/18), image pooling, fuse."""

  def __init__(self, cin, width, cout, dilations=(6, 12, 18), *, rngs: nnx.Rngs):
    self.branches = nnx.List([ConvBN(cin, width, 1, relu=False, rngs=rngs)] + [
        ConvBN(cin, width, 3, dilation=d, relu=False, rngs=rngs) for d in dilations])
    self.pool = ConvBN(cin, width, 1, relu=False, rngs=rngs)
    self.fuse = ConvBN(width * (len(dilations) + 2), cout, 1, relu=False, rngs=rngs)

  def __call__(self, x):
    feats = [branch(x) for branch in self.branches]
    pooled = self.pool(jnp.mean(x, axis=(1, 2), keepdims=True))
    feats.append(jnp.broadcast_to(pooled, feats[0].shape))
    return self.fuse(jnp.concatenate(feats, axis=-1))


class SPP(nnx.Module):
  """PSMNet's spatial pyramid pooling: average pools at several scales, conv, upsample."""

  def __init__(self, cin, width, scales=(64, 32, 16, 8), *, rngs: nnx.Rngs):
    self.scales = scales
    self.convs = nnx.List([ConvBN(cin, width, 1, rngs=rngs) for _ in scales])

  def __call__(self, x):
    b, h, w, c = x.shape
    out = []
    for s, conv in zip(self.scales, self.convs, strict=True):
      # PSMNet pools 64..8-pixel windows of a 1/4-resolution map: clamp to the map's size.
      kh, kw = max(1, min(s, h)), max(1, min(s, w))
      y = conv(avg_pool(x, kh, kw))
      if h % y.shape[1] == 0 and w % y.shape[2] == 0 and h // y.shape[1] == w // y.shape[2]:
        out.append(upsample_bilinear(y, h, w))      # wraps at the seam
      else:
        out.append(jax.image.resize(y, (b, h, w, y.shape[-1]), "linear"))
    return out
