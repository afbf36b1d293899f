"""The coarse depth network: CoordNet with ASPP (paper appendix, table "customized CoordNet").

Layer by layer as the table gives it, with the widths as a multiple of `width` (16 in the paper):
  conv1   7x7, width, + coords                          full resolution
  pair    x `pairs[0]` (conv2-3)                         width
  conv4   3x3 s2 -> 2 width, + coords                    1/2
  pair    x `pairs[1]` (conv5-10)                        2 width
  conv11  3x3 s2 -> 4 width, + coords                    1/4
  pair    x `pairs[2]` (conv12-37)                       4 width
  ASPP    1x1, 3x3 d6/12/18, image pooling, all `aspp_width`, fused 1x1 -> 4 width (conv38-45)
  conv46  x2 upsample, 3x3 -> 2 width; conv47 3x3        1/2
  conv48  x2 upsample, 3x3 -> width;   conv49 3x3        full
  conv50  7x7 -> 1, + coords, no BN/ReLU                 full
A "pair" is the residual pair of the table's Output Layer column: conv(BN, ReLU) -> conv(BN,
no ReLU) -> + input. "+ coords" appends the spherical coordinates (lat / (pi/2), lon / pi), in
[-1, 1] and computed at the layer's own size, to the layer's input: the net is not tied to
256x512. Padding wraps around the seam horizontally and is zero vertically.

Output parameterisation: the last layer predicts log depth around `init_depth`,
depth = exp(clip(x) + log(init_depth)) > 0; `clamped_depth` clamps it to [d_min, d_max] for DIBR.

Parameters: the table's setting (width 16, pairs (1, 3, 13), ASPP width 256) has 1.68M; the
paper's text reports 6.1M, which `configs/models.py` reaches with width 32 and ASPP width 384
(6.07M; docs/design.md, section 7, says where they differ).
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from panojax import geometry
from panojax.models import layers


def sphere_coords(batch: int, height: int, width: int) -> jax.Array:
  """[B, H, W, 2]: (lat / (pi/2), lon / pi) of the pixel centres."""
  lat, lon = geometry.erp_grid(height, width)
  coords = jnp.stack([lat / (jnp.pi / 2), lon / jnp.pi], axis=-1)
  return jnp.broadcast_to(coords, (batch, height, width, 2))


def add_coords(x: jax.Array) -> jax.Array:
  b, h, w, _ = x.shape
  return jnp.concatenate([x, sphere_coords(b, h, w).astype(x.dtype)], axis=-1)


def _identity(x):
  return x


class ResidualPair(nnx.Module):
  def __init__(self, channels: int, *, coords: bool = True, rngs: nnx.Rngs):
    extra = 2 if coords else 0
    self.coords = coords
    self.a = layers.ConvBN(channels + extra, channels, 3, rngs=rngs)
    self.b = layers.ConvBN(channels + extra, channels, 3, relu=False, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    f = add_coords if self.coords else _identity
    return x + self.b(f(self.a(f(x))))


class CoordNet(nnx.Module):
  """RGB (optionally + extra channels) [B, H, W, Cin] -> depth [B, H, W] in metres.

  Args:
    width: the first stage's channels (the later stages have 2x and 4x).
    pairs: residual pairs at full, 1/2 and 1/4 resolution.
    aspp_width, aspp_dilations: the ASPP branches' channels and dilations.
    init_depth: metres, the depth of an untrained net (the head starts near zero).
    coords: append the spherical coordinates to each stage's input (False: an exactly
      yaw-equivariant net).
    in_channels: 3 (RGB), or 4 for the refinement net (RGB + coarse depth).
  """

  def __init__(
    self,
    *,
    width: int,
    pairs: Sequence[int],
    aspp_width: int,
    aspp_dilations: Sequence[int],
    init_depth: float,
    coords: bool,
    in_channels: int = 3,
    rngs: nnx.Rngs,
  ):
    w1, w2, w4 = width, 2 * width, 4 * width
    self.in_channels = in_channels
    self.coords = bool(coords)
    e = 2 if self.coords else 0
    self.init_depth = float(init_depth)
    self.conv1 = layers.ConvBN(in_channels + e, w1, 7, rngs=rngs)
    pair = lambda ch: ResidualPair(ch, coords=self.coords, rngs=rngs)
    self.stage1 = nnx.List([pair(w1) for _ in range(pairs[0])])
    self.down1 = layers.ConvBN(w1 + e, w2, 3, stride=2, rngs=rngs)
    self.stage2 = nnx.List([pair(w2) for _ in range(pairs[1])])
    self.down2 = layers.ConvBN(w2 + e, w4, 3, stride=2, rngs=rngs)
    self.stage3 = nnx.List([pair(w4) for _ in range(pairs[2])])
    self.aspp = layers.ASPP(w4, aspp_width, w4, tuple(aspp_dilations), rngs=rngs)
    self.up1 = layers.ConvBN(w4, w2, 3, rngs=rngs)
    self.up1b = layers.ConvBN(w2, w2, 3, rngs=rngs)
    self.up2 = layers.ConvBN(w2, w1, 3, rngs=rngs)
    self.up2b = layers.ConvBN(w1, w1, 3, rngs=rngs)
    self.head = layers.Conv2d(
      w1 + e, 1, 7, use_bias=True, kernel_init=jax.nn.initializers.normal(1e-3), rngs=rngs
    )

  def __call__(self, x: jax.Array) -> jax.Array:
    b, h, w, cin = x.shape
    if cin != self.in_channels:
      raise ValueError(f"image: expected {self.in_channels} channels, got shape {x.shape}")
    if w != 2 * h or h % 4:
      raise ValueError(f"image: CoordNet needs W == 2H with H divisible by 4, got {h}x{w}")
    f = add_coords if self.coords else _identity
    x = (x - 0.5) / 0.25
    y = self.conv1(f(x))
    for block in self.stage1:
      y = layers.block_call(block, y)
    y = self.down1(f(y))
    for block in self.stage2:
      y = layers.block_call(block, y)
    y = self.down2(f(y))
    for block in self.stage3:
      y = layers.block_call(block, y)
    y = self.aspp(y)
    y = self.up1b(self.up1(jax.image.resize(y, (b, h // 2, w // 2, y.shape[-1]), "nearest")))
    y = self.up2b(self.up2(jax.image.resize(y, (b, h, w, y.shape[-1]), "nearest")))
    # The head (one output channel) in float32: bfloat16's 8 bits would step log-depth by 1%.
    log_depth = self.head(f(y).astype(jnp.float32))[..., 0]
    return jnp.exp(jnp.clip(log_depth, -6.0, 4.0) + jnp.log(self.init_depth))


def clamped_depth(depth: jax.Array, d_min: float, d_max: float) -> jax.Array:
  """The coarse depth as DIBR uses it: clamped to [d_min, d_max]."""
  return jnp.clip(depth, d_min, d_max)
