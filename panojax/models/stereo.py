"""The multi-view spherical stereo network (paper section 4.2 and appendix): PSMNet features
with SPP, shared over the M + 1 views; per cascade level an SWL cost volume (variance over the
views), PSMNet's stacked 3D hourglass and softmax regression in inverse depth.

Levels run coarse to fine at 1/4, 1/2 and full resolution (an FPN-style upsampling path gives
the finer features). Level 1 sweeps `planes[0]` hypothesis planes over [d_min, d_max]; level
l > 1 re-centres `planes[l-1]` per-pixel planes on the previous level's (upsampled,
stop-gradient) depth with `swl.cascade_planes`, at an inverse-depth interval of
`interval_ratio[l-2]` times level 1's plane spacing.

`level1="prior"` (a panojax option, not the paper's) treats a given depth map -- in PanoDepth
the coarse network's -- as level 0 of the cascade: level 1's planes are re-centred on it
(stop-gradient) at `prior_interval_ratio` times the sweep's spacing, later levels on the
estimate before them, and each level's output is that estimate plus the upsampled
inverse-depth correction the level found. The prior's full resolution survives; the final
cost convolutions start at zero, so the untrained net (flat logits) returns the prior exactly.
"""

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from panojax import ops, swl
from panojax.models import layers

LEVEL1_MODES = ("sweep", "prior")


class BasicBlock(nnx.Module):
  """PSMNet's residual block: convbn-relu, convbn, + (projected) input; no ReLU after the sum."""

  def __init__(self, cin, cout, *, stride=1, dilation=1, rngs: nnx.Rngs):
    self.a = layers.ConvBN(cin, cout, 3, stride=stride, dilation=dilation, rngs=rngs)
    self.b = layers.ConvBN(cout, cout, 3, dilation=dilation, relu=False, rngs=rngs)
    self.proj = (
      layers.ConvBN(cin, cout, 1, stride=stride, relu=False, rngs=rngs)
      if stride != 1 or cin != cout
      else None
    )

  def __call__(self, x):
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

  def __call__(self, x):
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


class Hourglass(nnx.Module):
  """PSMNet's 3D hourglass (with its pre/post connections between stacked hourglasses)."""

  def __init__(self, c, *, rngs: nnx.Rngs):
    self.conv1 = layers.Conv3dBN(c, 2 * c, stride=2, rngs=rngs)
    self.conv2 = layers.Conv3dBN(2 * c, 2 * c, relu=False, rngs=rngs)
    self.conv3 = layers.Conv3dBN(2 * c, 2 * c, stride=2, rngs=rngs)
    self.conv4 = layers.Conv3dBN(2 * c, 2 * c, rngs=rngs)
    self.conv5 = layers.ConvTranspose3d(2 * c, 2 * c, rngs=rngs)
    self.bn5 = layers.BatchNorm(2 * c, momentum=0.9, rngs=rngs)
    self.conv6 = layers.ConvTranspose3d(2 * c, c, rngs=rngs)
    self.bn6 = layers.BatchNorm(c, momentum=0.9, rngs=rngs)

  def __call__(self, x, presqu=None, postsqu=None):
    out = self.conv2(self.conv1(x))
    pre = jax.nn.relu(out + postsqu) if postsqu is not None else jax.nn.relu(out)
    out = self.conv4(self.conv3(pre))
    up = self.bn5(self.conv5(out))
    post = jax.nn.relu(up + (presqu if presqu is not None else pre))
    return self.bn6(self.conv6(post)), pre, post


class Aggregation(nnx.Module):
  """PSMNet stacked hourglass: cost volume [B, D, h, w, C] -> list of logits [B, D, h, w]."""

  def __init__(self, cin, c, num_hourglasses, *, rngs: nnx.Rngs):
    self.dres0 = nnx.List([layers.Conv3dBN(cin, c, rngs=rngs), layers.Conv3dBN(c, c, rngs=rngs)])
    self.dres1 = nnx.List(
      [layers.Conv3dBN(c, c, rngs=rngs), layers.Conv3dBN(c, c, relu=False, rngs=rngs)]
    )
    self.hourglasses = nnx.List([Hourglass(c, rngs=rngs) for _ in range(num_hourglasses)])
    self.heads = nnx.List(
      [
        nnx.List([layers.Conv3dBN(c, c, rngs=rngs), layers.Conv3d(c, 1, use_bias=True, rngs=rngs)])
        for _ in range(num_hourglasses)
      ]
    )

  def __call__(self, volume):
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


class SphericalStereo(nnx.Module):
  """Reference + M source views -> per-level depths at full resolution.

  Call with images [B, H, W, 3], sources [B, M, H, W, 3] and the sources' baselines: [M]
  vertical (metres, + = up) or [M, 3] translations (needs warp="exact"); with
  `level1="prior"` also `prior` [B, H, W], metres. The networks compute in the images' dtype
  (float32 or bfloat16), the cost volumes and the regression in float32; depths are float32.

  Args (the paper's values are in configs/models.py):
    width, blocks: PSMNet's first width (its layers use 1x, 2x, 4x) and BasicBlocks per layer.
    feature_channels, volume_channels, hourglasses: per level, the cost volume's features, the
      3D aggregation's width and its stacked hourglasses.
    spp_scales: SPP pooling windows (pixels of the 1/4-resolution map).
    planes: D_l per level (1 to 3 levels, each divisible by 4).
    interval_ratio: level l > 1's inverse-depth interval over level 1's plane spacing.
    d_min, d_max: metres, the sweep's range.
    plane_mode, plane_seed: level 1's planes ("inverse", "uniform" or "random").
    level1, prior_interval_ratio: "sweep" (paper) or "prior" (see the module docstring).
    warp: "linear" (paper), "exact" or "disparity" (`swl.spherical_warp`).
  """

  def __init__(
    self,
    *,
    width: int,
    blocks: Sequence[int],
    feature_channels: Sequence[int],
    spp_scales: Sequence[int],
    volume_channels: Sequence[int],
    hourglasses: Sequence[int],
    planes: Sequence[int],
    interval_ratio: Sequence[float],
    d_min: float,
    d_max: float,
    plane_mode: str = "inverse",
    plane_seed: int = 0,
    level1: str = "sweep",
    prior_interval_ratio: float = 0.25,
    warp: str = "linear",
    rngs: nnx.Rngs,
  ):
    self.planes = tuple(int(d) for d in planes)
    self.num_levels = len(self.planes)
    if not 1 <= self.num_levels <= 3:
      raise ValueError(f"planes: 1 to 3 cascade levels, got {self.planes}")
    if warp not in swl.WARP_MODES:
      raise ValueError(f"warp: expected one of {swl.WARP_MODES}, got {warp!r}")
    if level1 not in LEVEL1_MODES:
      raise ValueError(f"level1: expected one of {LEVEL1_MODES}, got {level1!r}")
    for d in self.planes:
      if d % 4:
        raise ValueError(f"planes: each D_l must be divisible by 4 (hourglass), got {d}")
    self.use_prior = level1 == "prior"
    self.interval_ratio = tuple(float(r) for r in interval_ratio)
    self.prior_interval_ratio = float(prior_interval_ratio)
    self.warp = warp
    self.d_min, self.d_max = float(d_min), float(d_max)
    self.features = FeatureExtractor(
      width=width,
      blocks=blocks,
      spp_scales=spp_scales,
      feature_channels=feature_channels,
      num_levels=self.num_levels,
      rngs=rngs,
    )
    self.aggregations = nnx.List(
      [
        Aggregation(feature_channels[l], volume_channels[l], hourglasses[l], rngs=rngs)
        for l in range(self.num_levels)
      ]
    )
    if self.use_prior:
      # Zero final cost convolutions: flat logits, so the untrained net returns the prior and
      # the corrections grow from there (their gradients are not zero).
      for agg in self.aggregations:
        for head in agg.heads:
          head[1].kernel[...] = jnp.zeros_like(head[1].kernel[...])
    key = jax.random.key(plane_seed)
    self.level1_planes = nnx.Variable(
      swl.hypothesis_planes(self.d_min, self.d_max, self.planes[0], plane_mode, key=key)
    )

  def __call__(self, images, sources, baselines, prior=None):
    b, h, w, _ = images.shape
    m = sources.shape[1]
    if h % 16 or w != 2 * h:
      raise ValueError(f"images: stereo needs W == 2H with H divisible by 16, got {h}x{w}")
    if sources.shape != (b, m, h, w, 3):
      raise ValueError(f"sources: expected [{b}, M, {h}, {w}, 3], got {sources.shape}")
    baselines = jnp.asarray(baselines, jnp.float32)
    if baselines.shape not in ((m,), (m, 3)):
      raise ValueError(f"baselines: expected [{m}] or [{m}, 3], got {baselines.shape}")
    if baselines.ndim == 2 and self.warp != "exact":
      raise ValueError(f"baselines: 3-vector translations need warp='exact', got {self.warp!r}")
    use_prior = self.use_prior
    if use_prior and (prior is None or prior.shape != (b, h, w)):
      raise ValueError(
        f"prior: level1='prior' needs a depth map [{b}, {h}, {w}], got "
        f"{None if prior is None else prior.shape}"
      )
    feats = self.features(jnp.concatenate([images[:, None], sources], 1).reshape(-1, h, w, 3))
    spacing = (1 / self.d_min - 1 / self.d_max) / (self.planes[0] - 1)
    if use_prior:
      spacing *= self.prior_interval_ratio
      estimate = 1.0 / jax.lax.stop_gradient(jnp.clip(prior, self.d_min, self.d_max))  # inverse
    volume = functools.partial(swl.variance_cost_volume, mode=self.warp)
    regress = jax.vmap(swl.regress_depth, in_axes=(0, None))
    levels, intermediates, prev, last = [], [], None, None
    for l in range(self.num_levels):
      f = feats[l].reshape((b, m + 1) + feats[l].shape[1:])
      f32 = f.astype(jnp.float32)  # the cost volume's variance cancels in bfloat16
      fh, fw = f.shape[2:4]
      if l == 0 and not use_prior:
        planes = self.level1_planes[...]
        cost = jax.vmap(volume, in_axes=(0, 0, None, None))(
          f32[:, 0], f32[:, 1:], baselines, planes
        )
        logits = self.aggregations[l](cost.astype(f.dtype))  # float32 logits
        depths = [regress(lg, planes) for lg in logits]
      else:
        if use_prior:  # centred on the estimate so far (its block mean, inverse depth)
          centre = 1.0 / estimate.reshape(b, fh, h // fh, fw, w // fw).mean(axis=(2, 4))
        else:
          centre = ops.upsample_bilinear(jax.lax.stop_gradient(prev)[..., None], fh, fw)[..., 0]
        interval = spacing * (self.interval_ratio[l - 1] if l else 1.0)
        planes = jax.vmap(
          lambda p, n=self.planes[l], iv=interval: swl.cascade_planes(
            p, n, iv, self.d_min, self.d_max
          )
        )(centre)  # [B, D, fh, fw]
        cost = jax.vmap(volume, in_axes=(0, 0, None, 0))(f32[:, 0], f32[:, 1:], baselines, planes)
        logits = self.aggregations[l](cost.astype(f.dtype))  # float32 logits
        depths = [jax.vmap(swl.regress_depth)(lg, planes) for lg in logits]
      prev, last = depths[-1], logits[-1]
      if use_prior:
        # The level's correction: its expected inverse depth minus that of flat logits (so
        # an untrained level changes nothing, even where the window is clipped at a bound).
        flat = jnp.mean(1.0 / planes, axis=1)
        full = [
          1.0
          / jnp.clip(
            estimate + ops.upsample_bilinear((1.0 / d - flat)[..., None], h, w)[..., 0],
            1 / self.d_max,
            1 / self.d_min,
          )
          for d in depths
        ]
        estimate = jax.lax.stop_gradient(1.0 / full[-1])
      else:
        full = [ops.upsample_bilinear(d[..., None], h, w)[..., 0] for d in depths]
      levels.append(full[-1])
      intermediates.append(full)
    peak = jax.vmap(swl.peak_probability)(last)
    confidence = ops.upsample_bilinear(peak[..., None], h, w)[..., 0]
    return {"levels": levels, "intermediates": intermediates, "confidence": confidence}
