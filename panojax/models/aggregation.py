"""The stereo network's cost aggregation: PSMNet's stacked 3D hourglasses over a cost volume,
each with a head that gives one set of plane logits."""

import jax
import jax.numpy as jnp
from flax import nnx

from panojax.models import layers


class Hourglass(nnx.Module):
  """PSMNet's 3D hourglass (with its pre/post connections between stacked hourglasses)."""

  def __init__(self, c: int, *, rngs: nnx.Rngs):
    self.conv1 = layers.Conv3dBN(c, 2 * c, stride=2, rngs=rngs)
    self.conv2 = layers.Conv3dBN(2 * c, 2 * c, relu=False, rngs=rngs)
    self.conv3 = layers.Conv3dBN(2 * c, 2 * c, stride=2, rngs=rngs)
    self.conv4 = layers.Conv3dBN(2 * c, 2 * c, rngs=rngs)
    self.conv5 = layers.ConvTranspose3d(2 * c, 2 * c, rngs=rngs)
    self.bn5 = layers.BatchNorm(2 * c, momentum=0.9, rngs=rngs)
    self.conv6 = layers.ConvTranspose3d(2 * c, c, rngs=rngs)
    self.bn6 = layers.BatchNorm(c, momentum=0.9, rngs=rngs)

  def __call__(
    self, x: jax.Array, presqu: jax.Array | None = None, postsqu: jax.Array | None = None
  ) -> tuple[jax.Array, jax.Array, jax.Array]:
    out = self.conv2(self.conv1(x))
    pre = jax.nn.relu(out + postsqu) if postsqu is not None else jax.nn.relu(out)
    out = self.conv4(self.conv3(pre))
    up = self.bn5(self.conv5(out))
    post = jax.nn.relu(up + (presqu if presqu is not None else pre))
    return self.bn6(self.conv6(post)), pre, post


class Aggregation(nnx.Module):
  """PSMNet stacked hourglass: cost volume [B, D, h, w, C] -> list of logits [B, D, h, w]."""

  def __init__(
    self, cin: int, c: int, num_hourglasses: int, *, zero_heads: bool = False, rngs: nnx.Rngs
  ):
    """zero_heads: the final cost convolutions start at zero (flat logits)."""
    head_init = nnx.initializers.zeros_init() if zero_heads else layers.he_normal
    self.dres0 = nnx.List([layers.Conv3dBN(cin, c, rngs=rngs), layers.Conv3dBN(c, c, rngs=rngs)])
    self.dres1 = nnx.List(
      [layers.Conv3dBN(c, c, rngs=rngs), layers.Conv3dBN(c, c, relu=False, rngs=rngs)]
    )
    self.hourglasses = nnx.List([Hourglass(c, rngs=rngs) for _ in range(num_hourglasses)])
    self.heads = nnx.List(
      [
        nnx.List(
          [
            layers.Conv3dBN(c, c, rngs=rngs),
            layers.Conv3d(c, 1, use_bias=True, kernel_init=head_init, rngs=rngs),
          ]
        )
        for _ in range(num_hourglasses)
      ]
    )

  def __call__(self, volume: jax.Array) -> list[jax.Array]:
    cost0 = self.dres0[1](self.dres0[0](volume))
    cost0 = self.dres1[1](self.dres1[0](cost0)) + cost0
    logits, out, pre, post, total = [], cost0, None, None, None
    for i, (hg, head) in enumerate(zip(self.hourglasses, self.heads, strict=True)):
      out, pre_i, post_i = layers.block_call(hg, out, post if i else None, pre if i else None)
      out = out + cost0
      if i == 0:
        pre, post = pre_i, post_i
      else:
        post = post_i
      cost = head[1](head[0](out).astype(jnp.float32))[..., 0]  # one channel: in float32
      total = cost if total is None else cost + total
      logits.append(total)
    return logits
