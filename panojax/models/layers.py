"""The networks' building blocks as Flax NNX modules (channels-last, ERP padding: wrap-around
in longitude, zeros in latitude and depth). The maths behind them is in `panojax.ops`, chosen
by the kernel policy the enclosing model traces under.

Parameters are float32; a layer computes in its input's dtype (float32, or bfloat16 under
`model.dtype`), its weights cast to it. BatchNorm's statistics are float32 whatever the input.
"""

import contextlib
import contextvars
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from panojax import ops

REMAT = ("none", "blocks")
_remat = contextvars.ContextVar("panojax_remat", default="none")


def check_remat(mode: str) -> str:
  """`mode` if it is one of `REMAT`, else a ValueError naming the choices."""
  if mode not in REMAT:
    raise ValueError(f"remat: expected one of {REMAT}, got {mode!r}")
  return mode


def rematerialise(mode: str) -> contextlib.AbstractContextManager:
  """Blocks called through `block_call` inside are rematerialised ("blocks") or not ("none")."""
  return ops.policy.scoped(_remat, check_remat(mode))


def remat_compiler_options(mode: str, platform: str) -> dict:
  """The XLA options a step rematerialised with `mode` needs when compiled for `platform`.
  XLA:CPU removes optimization barriers before its CSE (the pass `cse_barrier_expander`), which
  then merges `jax.checkpoint`'s recomputation back into the forward pass: remat would save
  nothing. With the pass off the barriers stay, as GPU and TPU keep them past their CSE."""
  if check_remat(mode) == "none" or platform != "cpu":
    return {}
  return {"xla_disable_hlo_passes": "cse_barrier_expander"}


def block_call(block: nnx.Module, *args: jax.Array) -> Any:
  """`block(*args)`; under `rematerialise("blocks")` its activations are not kept for the
  backward pass but recomputed from its input (`jax.checkpoint`, saving nothing): a residual
  block or hourglass then holds one feature map instead of each of its layers'."""
  if _remat.get() == "none":
    return block(*args)
  graphdef, state = nnx.split(block)

  def run(state, *args):
    inner = nnx.merge(graphdef, state)
    return inner(*args), nnx.state(inner)  # the block's BatchNorm statistics, updated

  out, state = jax.checkpoint(run)(state, *args)
  nnx.update(block, state)
  return out


def he_normal(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
  """He initialisation as flax's `he_normal`: a normal truncated at two standard deviations,
  scaled to variance 2 / fan_in (fan_in = the product of all axes but the last).

  Drawn on the host by numpy from the key's bits (a `pure_callback`), so the numbers are the same
  eagerly, under jit and under vmap, on every platform; and a model builds in seconds, where
  compiling a threefry draw for every new kernel shape took most of a minute on a CPU."""
  if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
    key = jax.random.key_data(key)
  shape = tuple(shape)
  fan_in = math.prod(shape[:-1])
  if len(shape) < 2 or fan_in < 1 or shape[-1] < 1:
    raise ValueError(
      f"he_normal: expected a kernel shape [..., Cin, Cout] with no empty axis, got {shape}"
    )
  std = math.sqrt(2.0 / fan_in) / 0.87962566103423978  # flax's correction

  def draw(bits):
    rng = np.random.default_rng(np.asarray(bits, np.uint32).ravel())
    x = rng.standard_normal(shape)
    while (out := np.abs(x) > 2).any():
      x[out] = rng.standard_normal(int(out.sum()))
    return (x * std).astype(dtype)

  return jax.pure_callback(draw, jax.ShapeDtypeStruct(shape, dtype), key, vmap_method="sequential")


class BatchNorm(nnx.BatchNorm):
  """nnx.BatchNorm over the last axis (same variables, `nnx.view(use_running_average=...)`),
  training mode through the fused `batch_norm`, with an optional ReLU."""

  def __call__(self, x: jax.Array, *, relu: bool = False) -> jax.Array:
    if self.use_running_average:
      y = super().__call__(x).astype(x.dtype)
      return jax.nn.relu(y) if relu else y
    y, mean, var = ops.batch_norm(x, self.scale[...], self.bias[...], self.epsilon, relu)
    m = self.momentum
    # set_value, not `[...] =`: flax's indexed set compares the tracers' shardings, building an
    # error message that walks the whole jaxpr so far (tracing time quadratic in model size).
    self.mean.set_value(jax.lax.stop_gradient(m * self.mean[...] + (1 - m) * mean))
    self.var.set_value(jax.lax.stop_gradient(m * self.var[...] + (1 - m) * var))
    return y


class Conv2d(nnx.Module):
  """2D convolution with ERP padding ("same" output size, divided by the stride)."""

  def __init__(
    self,
    cin: int,
    cout: int,
    kernel: int = 3,
    *,
    stride: int = 1,
    dilation: int = 1,
    use_bias: bool = False,
    kernel_init: Callable = he_normal,
    rngs: nnx.Rngs,
  ):
    self.kernel = nnx.Param(kernel_init(rngs.params(), (kernel, kernel, cin, cout), jnp.float32))
    self.bias = nnx.Param(jnp.zeros((cout,), jnp.float32)) if use_bias else None
    self.stride, self.dilation = stride, dilation
    self.pad = dilation * (kernel - 1) // 2

  def __call__(self, x: jax.Array) -> jax.Array:
    y = ops.conv2d(
      ops.pad_erp(x, self.pad, self.pad),
      self.kernel[...].astype(x.dtype),
      stride=self.stride,
      dilation=self.dilation,
    )
    return y if self.bias is None else y + self.bias[...].astype(y.dtype)


class ConvBN(nnx.Module):
  """Conv2d + BatchNorm (+ ReLU)."""

  def __init__(
    self,
    cin: int,
    cout: int,
    kernel: int = 3,
    *,
    stride: int = 1,
    dilation: int = 1,
    relu: bool = True,
    rngs: nnx.Rngs,
  ):
    self.conv = Conv2d(cin, cout, kernel, stride=stride, dilation=dilation, rngs=rngs)
    self.bn = BatchNorm(cout, momentum=0.9, rngs=rngs)
    self.relu = relu

  def __call__(self, x: jax.Array) -> jax.Array:
    return self.bn(self.conv(x), relu=self.relu)


class Conv3d(nnx.Module):
  """3x3x3 convolution of cost volumes [B, D, H, W, C], stride 1 or 2, ERP padding."""

  def __init__(
    self,
    cin: int,
    cout: int,
    *,
    stride: int = 1,
    use_bias: bool = False,
    kernel_init: Callable = he_normal,
    rngs: nnx.Rngs,
  ):
    self.kernel = nnx.Param(kernel_init(rngs.params(), (3, 3, 3, cin, cout), jnp.float32))
    self.bias = nnx.Param(jnp.zeros((cout,), jnp.float32)) if use_bias else None
    self.stride = stride

  def __call__(self, x: jax.Array) -> jax.Array:
    y = ops.conv3d_erp(x, self.kernel[...].astype(x.dtype), stride=self.stride)
    return y if self.bias is None else y + self.bias[...].astype(y.dtype)


class ConvTranspose3d(nnx.Module):
  """x2 transposed 3x3x3 convolution of cost volumes (PSMNet's hourglass decoder)."""

  def __init__(self, cin: int, cout: int, *, rngs: nnx.Rngs):
    self.kernel = nnx.Param(he_normal(rngs.params(), (3, 3, 3, cin, cout)))

  def __call__(self, x: jax.Array) -> jax.Array:
    return ops.conv_transpose3d_x2(x, self.kernel[...].astype(x.dtype))


class Conv3dBN(nnx.Module):
  def __init__(self, cin: int, cout: int, *, stride: int = 1, relu: bool = True, rngs: nnx.Rngs):
    self.conv = Conv3d(cin, cout, stride=stride, rngs=rngs)
    self.bn = BatchNorm(cout, momentum=0.9, rngs=rngs)
    self.relu = relu

  def __call__(self, x: jax.Array) -> jax.Array:
    return self.bn(self.conv(x), relu=self.relu)


class ASPP(nnx.Module):
  """Atrous spatial pyramid pooling: 1x1, a dilated 3x3 per dilation (the paper: 6, 12, 18;
  configs/models.py holds the defaults), image pooling, fuse."""

  def __init__(self, cin: int, width: int, cout: int, dilations: Sequence[int], *, rngs: nnx.Rngs):
    self.branches = nnx.List(
      [ConvBN(cin, width, 1, relu=False, rngs=rngs)]
      + [ConvBN(cin, width, 3, dilation=d, relu=False, rngs=rngs) for d in dilations]
    )
    self.pool = ConvBN(cin, width, 1, relu=False, rngs=rngs)
    self.fuse = ConvBN(width * (len(dilations) + 2), cout, 1, relu=False, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    feats = [branch(x) for branch in self.branches]
    pooled = self.pool(jnp.mean(x, axis=(1, 2), keepdims=True))
    feats.append(jnp.broadcast_to(pooled, feats[0].shape))
    return self.fuse(jnp.concatenate(feats, axis=-1))


class SPP(nnx.Module):
  """PSMNet's spatial pyramid pooling: average pools at `scales` (pixels; the defaults are in
  configs/models.py), conv, upsample."""

  def __init__(self, cin: int, width: int, scales: Sequence[int], *, rngs: nnx.Rngs):
    self.scales = scales
    self.convs = nnx.List([ConvBN(cin, width, 1, rngs=rngs) for _ in scales])

  def __call__(self, x: jax.Array) -> jax.Array:
    b, h, w, c = x.shape
    out = []
    for s, conv in zip(self.scales, self.convs, strict=True):
      # PSMNet pools 64..8-pixel windows of a 1/4-resolution map: clamp to the map's size.
      kh, kw = max(1, min(s, h)), max(1, min(s, w))
      y = conv(ops.avg_pool(x, kh, kw))
      if h % y.shape[1] == 0 and w % y.shape[2] == 0 and h // y.shape[1] == w // y.shape[2]:
        out.append(ops.upsample_bilinear(y, h, w))  # wraps at the seam
      else:
        out.append(jax.image.resize(y, (b, h, w, y.shape[-1]), "linear"))
    return out
