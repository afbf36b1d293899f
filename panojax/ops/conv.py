"""Convolutions on panoramas and cost volumes (channels-last), each in its exact formulations.

Padding follows the sphere: horizontally the panorama wraps around the seam (circular
padding), vertically it does not (zeros). 3D convolutions on cost volumes [B, D, H, W, C] wrap
in W too, and zero-pad D and H.

Every function computes the same values under both kernel policies (`ops.policy`); the tests
check values and gradients of each "cpu" form against the plain `lax` one. The "cpu" forms exist
because XLA:CPU runs the plain ones slowly: a native 3D convolution several times slower than the
same sums as 2D convolutions over the depth taps, a strided transposed convolution far slower
than its sub-pixel phases, a strided convolution's gradient (an input-dilated convolution)
slower than a stride-1 one on the space-to-depth input, and a 1x1 convolution's kernel gradient
slower than a matmul of the flattened pixels (it copies the input to a transposed layout
first). docs/benchmarks.md ("Kernel choices") has the measurements.
"""

import jax
import jax.numpy as jnp

from panojax.ops import policy, winograd

_DN2 = ("NHWC", "HWIO", "NHWC")
_DN3 = ("NDHWC", "DHWIO", "NDHWC")


def pad_erp(x: jax.Array, pad_h: int, pad_w: int) -> jax.Array:
  """Pads [..., H, W, C]: zeros above/below, wrap-around left/right (pad_w <= W)."""
  if pad_w:
    x = jnp.concatenate([x[..., -pad_w:, :], x, x[..., :pad_w, :]], axis=-2)
  if pad_h:
    cfg = [(0, 0)] * x.ndim
    cfg[-3] = (pad_h, pad_h)
    x = jnp.pad(x, cfg)
  return x


def pad_depth(x: jax.Array, before: int, after: int) -> jax.Array:
  """Zero-pads the D axis of [B, D, H, W, C]."""
  return jnp.pad(x, ((0, 0), (before, after), (0, 0), (0, 0), (0, 0)))


def matmul_channels(x: jax.Array, w: jax.Array) -> jax.Array:
  """[..., K] @ [K, N] -> [..., N], as one 2D matmul of the flattened rows (its kernel gradient
  is then one x^T g dot; a dot_general over the volume's axes makes XLA:CPU copy both operands
  to a transposed layout first). Same values to the bit."""
  return (x.reshape(-1, x.shape[-1]) @ w).reshape(x.shape[:-1] + w.shape[-1:])


def conv2d(
  x: jax.Array, kernel: jax.Array, *, stride: int = 1, dilation: int = 1, kernels: str | None = None
) -> jax.Array:
  """VALID 2D convolution of x [B, H, W, Cin] with kernel [kh, kw, Cin, Cout].

  Under the "cpu" policy: a 1x1 kernel is `matmul_channels` of the strided pixels, a one-channel
  output at stride 1 is `conv3d_tap_outputs` of a one-slice volume, a 3x3 stride-1 kernel from
  128 x 128 channels (dilation 1 or 2) is Winograd's F(4x4, 3x3) (`winograd`: ten times the
  direct form's float32 rounding error, exact in exact arithmetic), and stride 2 is a stride-1
  convolution of the space-to-depth input (`conv2d_stride2_s2d`).
  """
  if policy.resolve(kernels) == "cpu":
    if kernel.shape[:2] == (1, 1):
      return matmul_channels(x[:, ::stride, ::stride], kernel[0, 0])
    if kernel.shape[-1] == 1 and stride == 1 and dilation == 1:
      return conv3d_tap_outputs(x[:, None], kernel[None])[:, 0]
    if x.dtype == jnp.float32 and winograd.applies(x.shape, kernel.shape, stride, dilation):
      return winograd.conv2d(x, kernel) if dilation == 1 else winograd.conv2d_dilated2(x, kernel)
    if stride == 2 and dilation == 1:
      return conv2d_stride2_s2d(x, kernel)
  return jax.lax.conv_general_dilated(
    x, kernel, (stride, stride), "VALID", rhs_dilation=(dilation, dilation), dimension_numbers=_DN2
  )


def conv2d_stride2_s2d(x: jax.Array, kernel: jax.Array) -> jax.Array:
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


def conv3d_valid(
  x: jax.Array,
  kernel: jax.Array,
  *,
  stride: tuple[int, int, int] = (1, 1, 1),
  kernels: str | None = None,
) -> jax.Array:
  """VALID 3D convolution of x [B, D, H, W, Cin] with kernel [kd, kh, kw, Cin, Cout].

  "xla": `lax.conv_general_dilated`. "cpu": one 2D convolution per depth tap, summed
  (`conv3d_tap_outputs` for one output channel at stride 1).
  """
  if policy.resolve(kernels) == "xla":
    return jax.lax.conv_general_dilated(x, kernel, stride, "VALID", dimension_numbers=_DN3)
  b, d, h, w, c = x.shape
  kd = kernel.shape[0]
  sd = stride[0]
  out_d = (d - kd) // sd + 1
  if kernel.shape[-1] == 1 and tuple(stride) == (1, 1, 1):
    return conv3d_tap_outputs(x, kernel)
  total = None
  for k in range(kd):
    sl = x[:, k : k + sd * (out_d - 1) + 1 : sd].reshape(b * out_d, h, w, c)
    if stride[1] == stride[2]:
      y = conv2d(sl, kernel[k], stride=stride[1], kernels="cpu")
    else:
      y = jax.lax.conv_general_dilated(sl, kernel[k], stride[1:], "VALID", dimension_numbers=_DN2)
    total = y if total is None else total + y
  return total.reshape((b, out_d) + total.shape[1:])


def conv3d_erp(
  x: jax.Array, kernel: jax.Array, *, stride: int = 1, kernels: str | None = None
) -> jax.Array:
  """3x3x3 convolution of a cost volume x [B, D, H, W, Cin] with ERP padding (zeros in D and H,
  wrap-around in W), stride 1 or 2: [B, D/s, H/s, W/s, Cout] (sizes rounded up).

  "cpu", Cout > 1: no depth-padded copy is sliced per tap (XLA copies every slice). At stride 1
  one 2D convolution with 3 Cout outputs (the three depth taps) runs on all depth slices and
  its three parts are summed shifted by one slice. At stride 2 output slice i takes input
  slices 2i - 1, 2i and 2i + 1: the even slices go through tap 1, the odd ones through taps 0
  and 2 at once (one 2D convolution with 2 Cout outputs), the tap-0 output shifted by one slice.
  Otherwise `conv3d_valid` of the padded volume.
  """
  if x.ndim != 5 or kernel.shape[:4] != (3, 3, 3, x.shape[-1]) or stride not in (1, 2):
    raise ValueError(
      f"conv3d_erp: expected x [B, D, H, W, Cin], a [3, 3, 3, Cin, Cout] kernel "
      f"and stride 1 or 2, got x {x.shape}, kernel {kernel.shape}, stride {stride}"
    )
  kernels = policy.resolve(kernels)
  cout = kernel.shape[-1]
  if kernels == "cpu" and cout > 1:
    xp = pad_erp(x, 1, 1)
    b, d, h, w, c = xp.shape

    def conv(v, k):
      y = conv2d(v.reshape(-1, h, w, c), k, stride=stride, kernels="cpu")
      return y.reshape((b, v.shape[1]) + y.shape[1:])

    if stride == 1:
      z = conv(xp, jnp.concatenate([kernel[0], kernel[1], kernel[2]], axis=-1))
      z0, z1, z2 = z[..., :cout], z[..., cout : 2 * cout], z[..., 2 * cout :]
      return z1 + pad_depth(z0[:, :-1], 1, 0) + pad_depth(z2[:, 1:], 0, 1)
    out_d = (d + 1) // 2
    odd = conv(xp[:, 1::2], jnp.concatenate([kernel[0], kernel[2]], axis=-1))
    z0, z2 = odd[..., :cout], odd[..., cout:]  # d // 2 slices each
    return (
      conv(xp[:, 0::2], kernel[1])
      + pad_depth(z0[:, : out_d - 1], 1, 0)
      + pad_depth(z2, 0, out_d - odd.shape[1])
    )
  return conv3d_valid(
    pad_depth(pad_erp(x, 1, 1), 1, 1), kernel, stride=(stride,) * 3, kernels=kernels
  )


def conv3d_tap_outputs(x: jax.Array, kernel: jax.Array) -> jax.Array:
  """VALID stride-1 3D convolution for very few output channels (the Cout = 1 regression
  heads): one matmul gives every voxel's contribution to each of the kd*kh*kw taps, then the
  taps are summed over shifted windows (W, then H, then D). The matmul's output is tap-major,
  [taps, voxels], so each tap's contributions are one contiguous volume and the shifted sums
  are vector adds.

  Args:
    x: [B, D, H, W, Cin]; kernel: [kd, kh, kw, Cin, Cout].
  Returns:
    [B, D - kd + 1, H - kh + 1, W - kw + 1, Cout].
  """
  b, d, h, w, c = x.shape
  kd, kh, kw, _, cout = kernel.shape
  taps = jnp.transpose(kernel, (0, 1, 2, 4, 3)).reshape(-1, c)  # [kd kh kw Cout, Cin]
  z = jax.lax.dot_general(taps, x.reshape(-1, c), (((1,), (1,)), ((), ())))
  z = z.reshape(kd, kh, kw, cout, b, d, h, w)
  ow, oh, od = w - kw + 1, h - kh + 1, d - kd + 1
  z = sum(z[:, :, j, ..., j : j + ow] for j in range(kw))  # [kd, kh, C, B, D, H, OW]
  z = sum(z[:, i, ..., i : i + oh, :] for i in range(kh))  # [kd, C, B, D, OH, OW]
  z = sum(z[t, :, :, t : t + od] for t in range(kd))  # [C, B, OD, OH, OW]
  return jnp.moveaxis(z, 0, -1)


# Transposed x2 convolution (kernel 3, padding 1, output padding 1, as PSMNet's decoder):
# per axis, y[2i] = x[i] w[1] and y[2i + 1] = x[i] w[2] + x[i + 1] w[0] (x[L] = the padding).
# (phase, tap offset) -> kernel index; (0, 1) uses no tap.
_PHASE_TAP = {(0, 0): 1, (1, 0): 2, (1, 1): 0}


def _pad_end(x):
  """One element of padding after the end of D (zeros), H (zeros) and W (wrap-around)."""
  x = jnp.concatenate([x, x[:, :, :, :1]], axis=3)
  return jnp.pad(x, ((0, 0), (0, 1), (0, 1), (0, 0), (0, 0)))


def conv_transpose3d_x2(
  x: jax.Array, kernel: jax.Array, *, kernels: str | None = None
) -> jax.Array:
  """Stride-2 transposed 3D convolution doubling D, H and W of [B, D, H, W, Cin].

  Args:
    x: [B, D, H, W, Cin].
    kernel: [3, 3, 3, Cin, Cout] in the forward-convolution orientation of the transpose.
    kernels: "xla" is the input-dilated convolution; "cpu" the sub-pixel phases (the H/W
      phases are one 2x2 convolution with 4 Cout outputs, the D phases one or two depth taps).
  Returns:
    [B, 2D, 2H, 2W, Cout].
  """
  b, d, h, w, cin = x.shape
  cout = kernel.shape[-1]
  xp = _pad_end(x)
  if policy.resolve(kernels) == "xla":
    flipped = kernel[::-1, ::-1, ::-1]
    y = jax.lax.conv_general_dilated(
      xp, flipped, (1, 1, 1), [(1, 1)] * 3, lhs_dilation=(2, 2, 2), dimension_numbers=_DN3
    )
    return y[:, : 2 * d, : 2 * h, : 2 * w]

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
      sl = xp[:, od : od + d]  # [B, D, H+1, W+1, Cin]
      y = conv2d(sl.reshape(b * d, h + 1, w + 1, cin), subpixel_kernel(kd), kernels="cpu")
      total = y if total is None else total + y
    phases.append(total.reshape(b, d, h, w, 2, 2, cout))
  y = jnp.stack(phases, axis=2)  # [B, D, 2, H, W, 2, 2, C]
  y = jnp.transpose(y, (0, 1, 2, 3, 5, 4, 6, 7))  # [B, D, 2, H, 2, W, 2, C]
  return y.reshape(b, 2 * d, 2 * h, 2 * w, cout)
