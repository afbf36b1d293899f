"""The stereo network's feature extractor (PSMNet's, paper appendix): residual blocks, SPP, and
an FPN-style upsampling path that gives each cascade level its features, shared over views."""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from panojax import ops
from panojax.models import layers


class BasicBlock(nnx.Module):
  """PSMNet's residual block: convbn-relu, convbn, + (projected) input; no ReLU after the sum."""

  def __init__(self, cin: int, cout: int, *, stride: int = 1, dilation: int = 1, rngs: nnx.Rngs):
    self.a = layers.ConvBN(cin, cout, 3, stride=stride, dilation=dilation, rngs=rngs)
    self.b = layers.ConvBN(cout, cout, 3, dilation=dilation, relu=False, rngs=rngs)
    self.proj = (
      layers.ConvBN(cin, cout, 1, stride=stride, relu=False, rngs=rngs)
      if stride != 1 or cin != cout
      else None
    )

  def __call__(self, x: jax.Array) -> jax.Array:
    skip = x if self.proj is None else self.proj(x)
    return self.b(self.a(x)) + skip


class FeatureExtractor(nnx.Module):
  """PSMNet feature extraction with SPP, and an FPN path to 1/2 and full resolution.

  [B, H, W, 3] -> list of per-level features, level 1 at 1/4 resolution, level 2 at 1/2,
  level 3 at full resolution.
  """

  def __init__(
    self,
    *,
    width: int,
    blocks: Sequence[int],
    spp_scales: Sequence[int],
    feature_channels: Sequence[int],
    num_levels: int,
    rngs: nnx.Rngs,
  ):
    w = width
    self.num_levels = num_levels
    self.first = nnx.List(
      [
        layers.ConvBN(3, w, 3, stride=2, rngs=rngs),
        layers.ConvBN(w, w, 3, rngs=rngs),
        layers.ConvBN(w, w, 3, rngs=rngs),
      ]
    )

    def stage(cin, cout, n, stride=1, dilation=1):
      return nnx.List(
        [
          BasicBlock(
            cin if i == 0 else cout,
            cout,
            stride=stride if i == 0 else 1,
            dilation=dilation,
            rngs=rngs,
          )
          for i in range(n)
        ]
      )

    self.layer1 = stage(w, w, blocks[0])
    self.layer2 = stage(w, 2 * w, blocks[1], stride=2)
    self.layer3 = stage(2 * w, 4 * w, blocks[2])
    self.layer4 = stage(4 * w, 4 * w, blocks[3], dilation=2)
    spp_width = w
    self.spp = layers.SPP(4 * w, spp_width, tuple(spp_scales), rngs=rngs)
    cat = 2 * w + 4 * w + spp_width * len(spp_scales)
    self.last = layers.ConvBN(cat, 4 * w, 3, rngs=rngs)
    self.out1 = layers.Conv2d(4 * w, feature_channels[0], 1, rngs=rngs)
    if num_levels >= 2:
      self.lateral2 = layers.Conv2d(w, feature_channels[0], 1, rngs=rngs)
      self.out2 = layers.ConvBN(feature_channels[0], feature_channels[1], 3, rngs=rngs)
    if num_levels >= 3:
      self.stem3 = layers.ConvBN(3, feature_channels[1], 3, rngs=rngs)
      self.out3 = layers.ConvBN(feature_channels[1], feature_channels[2], 3, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    image = (x - 0.5) / 0.25
    y = image
    for conv in self.first:
      y = conv(y)
    for block in self.layer1:
      y = layers.block_call(block, y)
    half = y
    for block in self.layer2:
      y = layers.block_call(block, y)
    raw = y
    for block in self.layer3:
      y = layers.block_call(block, y)
    for block in self.layer4:
      y = layers.block_call(block, y)
    y = jnp.concatenate([raw, y, *self.spp(y)], axis=-1)
    f1 = self.out1(self.last(y))
    feats = [f1]
    if self.num_levels >= 2:
      b, h, w, _ = half.shape
      up = ops.upsample_bilinear(f1, h, w) + self.lateral2(half)
      feats.append(self.out2(up))
    if self.num_levels >= 3:
      b, h, w, _ = image.shape
      up = ops.upsample_bilinear(feats[1], h, w) + self.stem3(image)
      feats.append(self.out3(up))
    return feats
