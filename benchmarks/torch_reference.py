#!/usr/bin/env python
"""The reference-equivalent PanoDepth in eager PyTorch: the baseline of `--suite torch`.

panojax's speed targets are ratios to the public PyTorch code's times (docs/benchmarks.md).
Machines differ, so this script computes the same thing in PyTorch on the machine at hand: the
layers, widths and shapes of panojax's reference-equivalent configuration
(`benchmarks.model_suites.model_config`; the parameter counts are checked against it), written as
conventional PyTorch code does it, as the public code is: NCHW, nn.Conv2d / Conv3d /
ConvTranspose3d with their own zero padding (no seam wrap-around, which only makes it cheaper),
F.grid_sample for the warps, a scatter for DIBR, BatchNorm in training mode. It is panojax's
model, not the public code: that one builds its level-1 volume from concatenated features (64
channels where this variance volume has 32) and widens its hourglasses to 4C, but its eval mode
runs only the last of the classifier heads. Not part of the package, and torch is not a
dependency:

  pip install torch                      # a CPU build
  python benchmarks/torch_reference.py   # its own timings
  python bin/bench.py --suite torch --torch python   # paired with panojax's, call by call

Alone it prints the median and fastest of `--fwd-calls` forward calls (no_grad, BatchNorm on
the batch's statistics, every head's depth: the forward of a training step), as many inference
calls (no_grad, eval mode: BatchNorm's running averages and only the last head's depth per
level, as the public code's eval mode) and `--step-calls` training steps (forward, loss,
backward), after one warm-up call of each; `--serve` is the mode bin/bench.py drives.
"""

import argparse
import json
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

D_MIN, D_MAX = 0.2, 8.0


def convbn(cin, cout, k, stride=1, dilation=1, relu=True):
  pad = dilation * (k - 1) // 2
  layers = [nn.Conv2d(cin, cout, k, stride, pad, dilation, bias=False), nn.BatchNorm2d(cout)]
  if relu:
    layers.append(nn.ReLU(inplace=True))
  return nn.Sequential(*layers)


def convbn3d(cin, cout, stride=1, relu=True):
  layers = [nn.Conv3d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm3d(cout)]
  if relu:
    layers.append(nn.ReLU(inplace=True))
  return nn.Sequential(*layers)


def add_coords(x):
  b, _, h, w = x.shape
  lat = (0.5 - (torch.arange(h, dtype=x.dtype) + 0.5) / h) * 2  # lat / (pi / 2)
  lon = ((torch.arange(w, dtype=x.dtype) + 0.5) / w - 0.5) * 2  # lon / pi
  grid = torch.stack(torch.broadcast_tensors(lat[:, None], lon[None, :]))
  return torch.cat([x, grid.expand(b, 2, h, w)], 1)


class Pair(nn.Module):
  def __init__(self, c):
    super().__init__()
    self.a, self.b = convbn(c + 2, c, 3), convbn(c + 2, c, 3, relu=False)

  def forward(self, x):
    return x + self.b(add_coords(self.a(add_coords(x))))


class ASPP(nn.Module):
  def __init__(self, cin, width, cout, dilations=(6, 12, 18)):
    super().__init__()
    self.branches = nn.ModuleList(
      [convbn(cin, width, 1, relu=False)]
      + [convbn(cin, width, 3, dilation=d, relu=False) for d in dilations]
    )
    self.pool = nn.Conv2d(cin, width, 1, bias=False)
    self.pool_bn = nn.BatchNorm2d(width)
    self.fuse = convbn(width * (len(dilations) + 2), cout, 1, relu=False)

  def forward(self, x):
    feats = [b(x) for b in self.branches]
    # BatchNorm of one value per channel (batch 1), by hand: nn.BatchNorm2d refuses it.
    p = self.pool(x.mean((2, 3), keepdim=True))
    p = (p - p.mean((0, 2, 3), keepdim=True)) * self.pool_bn.weight[
      :, None, None
    ] + self.pool_bn.bias[:, None, None]
    feats.append(p.expand_as(feats[0]))
    return self.fuse(torch.cat(feats, 1))


class CoordNet(nn.Module):
  def __init__(self, width=16, pairs=(1, 3, 13), aspp_width=256):
    super().__init__()
    w1, w2, w4 = width, 2 * width, 4 * width
    self.conv1 = convbn(5, w1, 7)
    self.stage1 = nn.Sequential(*[Pair(w1) for _ in range(pairs[0])])
    self.down1 = convbn(w1 + 2, w2, 3, stride=2)
    self.stage2 = nn.Sequential(*[Pair(w2) for _ in range(pairs[1])])
    self.down2 = convbn(w2 + 2, w4, 3, stride=2)
    self.stage3 = nn.Sequential(*[Pair(w4) for _ in range(pairs[2])])
    self.aspp = ASPP(w4, aspp_width, w4)
    self.up1 = nn.Sequential(convbn(w4, w2, 3), convbn(w2, w2, 3))
    self.up2 = nn.Sequential(convbn(w2, w1, 3), convbn(w1, w1, 3))
    self.head = nn.Conv2d(w1 + 2, 1, 7, padding=3, bias=True)

  def forward(self, x):
    x = (x - 0.5) / 0.25
    y = self.stage1(self.conv1(add_coords(x)))
    y = self.stage2(self.down1(add_coords(y)))
    y = self.stage3(self.down2(add_coords(y)))
    y = self.aspp(y)
    y = self.up1(F.interpolate(y, scale_factor=2, mode="nearest"))
    y = self.up2(F.interpolate(y, scale_factor=2, mode="nearest"))
    log_depth = self.head(add_coords(y))[:, 0]
    return torch.exp(log_depth.clamp(-6.0, 4.0) + math.log(2.5))


class BasicBlock(nn.Module):
  def __init__(self, cin, cout, stride=1, dilation=1):
    super().__init__()
    self.a = convbn(cin, cout, 3, stride, dilation)
    self.b = convbn(cout, cout, 3, 1, dilation, relu=False)
    self.proj = convbn(cin, cout, 1, stride, relu=False) if stride != 1 or cin != cout else None

  def forward(self, x):
    return self.b(self.a(x)) + (x if self.proj is None else self.proj(x))


def stage(cin, cout, n, stride=1, dilation=1):
  return nn.Sequential(
    *[
      BasicBlock(cin if i == 0 else cout, cout, stride if i == 0 else 1, dilation) for i in range(n)
    ]
  )


class FeatureExtractor(nn.Module):
  def __init__(
    self, w=32, blocks=(3, 16, 3, 3), feature_channels=(32, 16), spp_scales=(64, 32, 16, 8)
  ):
    super().__init__()
    self.first = nn.Sequential(convbn(3, w, 3, 2), convbn(w, w, 3), convbn(w, w, 3))
    self.layer1 = stage(w, w, blocks[0])
    self.layer2 = stage(w, 2 * w, blocks[1], 2)
    self.layer3 = stage(2 * w, 4 * w, blocks[2])
    self.layer4 = stage(4 * w, 4 * w, blocks[3], dilation=2)
    self.spp_scales = spp_scales
    self.spp = nn.ModuleList([convbn(4 * w, w, 1) for _ in spp_scales])
    self.last = convbn(2 * w + 4 * w + w * len(spp_scales), 4 * w, 3)
    self.out1 = nn.Conv2d(4 * w, feature_channels[0], 1, bias=False)
    self.lateral2 = nn.Conv2d(w, feature_channels[0], 1, bias=False)
    self.out2 = convbn(feature_channels[0], feature_channels[1], 3)

  def forward(self, x):
    y = self.layer1(self.first((x - 0.5) / 0.25))
    half = y
    raw = self.layer2(y)
    y = self.layer4(self.layer3(raw))
    h, w = y.shape[2:]
    pools = [
      F.interpolate(
        conv(F.avg_pool2d(y, (min(s, h), min(s, w)))), (h, w), mode="bilinear", align_corners=False
      )
      for s, conv in zip(self.spp_scales, self.spp, strict=True)
    ]
    f1 = self.out1(self.last(torch.cat([raw, y, *pools], 1)))
    up = F.interpolate(f1, half.shape[2:], mode="bilinear", align_corners=False)
    return f1, self.out2(up + self.lateral2(half))


class Hourglass(nn.Module):
  def __init__(self, c):
    super().__init__()
    self.conv1 = convbn3d(c, 2 * c, 2)
    self.conv2 = convbn3d(2 * c, 2 * c, relu=False)
    self.conv3 = convbn3d(2 * c, 2 * c, 2)
    self.conv4 = convbn3d(2 * c, 2 * c)
    self.conv5 = nn.Sequential(
      nn.ConvTranspose3d(2 * c, 2 * c, 3, 2, 1, 1, bias=False), nn.BatchNorm3d(2 * c)
    )
    self.conv6 = nn.Sequential(
      nn.ConvTranspose3d(2 * c, c, 3, 2, 1, 1, bias=False), nn.BatchNorm3d(c)
    )

  def forward(self, x, presqu=None, postsqu=None):
    out = self.conv2(self.conv1(x))
    pre = F.relu(out + postsqu) if postsqu is not None else F.relu(out)
    out = self.conv4(self.conv3(pre))
    post = F.relu(self.conv5(out) + (presqu if presqu is not None else pre))
    return self.conv6(post), pre, post


class Aggregation(nn.Module):
  def __init__(self, cin, c, n=3):
    super().__init__()
    self.dres0 = nn.Sequential(convbn3d(cin, c), convbn3d(c, c))
    self.dres1 = nn.Sequential(convbn3d(c, c), convbn3d(c, c, relu=False))
    self.hourglasses = nn.ModuleList([Hourglass(c) for _ in range(n)])
    self.heads = nn.ModuleList(
      [nn.Sequential(convbn3d(c, c), nn.Conv3d(c, 1, 3, 1, 1, bias=True)) for _ in range(n)]
    )

  def forward(self, volume):  # [B, C, D, H, W] -> list of [B, D, H, W]
    cost0 = self.dres0(volume)
    cost0 = self.dres1(cost0) + cost0
    logits, out, pre, post, total = [], cost0, None, None, None
    for i, (hg, head) in enumerate(zip(self.hourglasses, self.heads, strict=True)):
      out, pre_i, post_i = hg(out, post if i else None, pre if i else None)
      out = out + cost0
      if i == 0:
        pre, post = pre_i, post_i
      else:
        post = post_i
      cost = head(out)[:, 0]
      total = cost if total is None else cost + total
      logits.append(total)
    return logits


def lat_of_rows(h):
  return (0.5 - (torch.arange(h, dtype=torch.float32) + 0.5) / h) * math.pi


def warp_vertical(source, planes, baseline):
  """source [B, C, h, w], planes [B, D, h, w] (metres) -> [B, C, D, h, w] (the paper's linear
  SWL, as grid_sample)."""
  b, c, h, w = source.shape
  d = planes.shape[1]
  lat = lat_of_rows(h)[None, None, :, None]
  rows = torch.arange(h, dtype=torch.float32)[None, None, :, None]
  src_rows = rows + torch.cos(lat) * baseline / planes * h / math.pi
  cols = torch.arange(w, dtype=torch.float32).expand(b, d, h, w)
  grid = torch.stack([(cols + 0.5) / w * 2 - 1, (src_rows + 0.5) / h * 2 - 1], -1)
  out = F.grid_sample(
    source,
    grid.reshape(b, d * h, w, 2),
    mode="bilinear",
    padding_mode="border",
    align_corners=False,
  )
  return out.reshape(b, c, d, h, w)


def variance_volume(ref, sources, baselines, planes):
  total = ref.unsqueeze(2)
  total_sq = total * total
  total = total.expand(-1, -1, planes.shape[1], -1, -1)
  for src, base in zip(sources, baselines, strict=True):
    warped = warp_vertical(src, planes, base)
    total = total + warped
    total_sq = total_sq + warped * warped
  n = len(sources) + 1
  mean = total / n
  return total_sq / n - mean * mean


def cascade_planes(prev, num, interval):
  """[B, h, w] depth -> [B, num, h, w] planes over the window of `num * interval` in inverse
  depth around it, clipped to [1 / D_MAX, 1 / D_MIN]."""
  centre = (1 / prev.clamp_min(1e-6)).clamp(1 / D_MAX, 1 / D_MIN)[:, None]
  lo = (centre - num * interval / 2).clamp_min(1 / D_MAX)
  hi = (centre + num * interval / 2).clamp_max(1 / D_MIN)
  t = (torch.arange(num, dtype=torch.float32) / (num - 1))[None, :, None, None]
  return 1 / (lo + (hi - lo) * t)


def regress(logits, planes):
  return 1.0 / (F.softmax(logits, 1) / planes).sum(1)


def upsample(x, h, w):
  return F.interpolate(x[:, None], (h, w), mode="bilinear", align_corners=False)[:, 0]


class Stereo(nn.Module):
  def __init__(self, planes=(12, 12), volume_channels=(32, 16), feature_channels=(32, 16)):
    super().__init__()
    self.planes = planes
    self.features = FeatureExtractor(feature_channels=feature_channels)
    self.aggregations = nn.ModuleList(
      [Aggregation(feature_channels[l], volume_channels[l]) for l in range(2)]
    )

  def forward(self, image, source, baseline):
    b, _, h, w = image.shape
    f1, f2 = self.features(torch.cat([image, source], 0))
    spacing = (1 / D_MIN - 1 / D_MAX) / (self.planes[0] - 1)
    inv = 1 / D_MAX + spacing * torch.arange(self.planes[0], dtype=torch.float32)
    fh, fw = f1.shape[2:]
    planes = (1 / inv).flip(0)[None, :, None, None].expand(b, -1, fh, fw)
    logits = self.aggregations[0](variance_volume(f1[:b], [f1[b:]], [baseline], planes))
    # In eval mode only the last head's depth, as the public code's eval mode returns.
    heads = slice(None) if self.training else slice(-1, None)
    levels = [[upsample(regress(lg, planes), h, w) for lg in logits[heads]]]
    fh, fw = f2.shape[2:]
    prev = upsample(regress(logits[-1], planes).detach(), fh, fw)
    planes2 = cascade_planes(prev, self.planes[1], 0.5 * spacing)
    logits = self.aggregations[1](variance_volume(f2[:b], [f2[b:]], [baseline], planes2))
    levels.append([upsample(regress(lg, planes2), h, w) for lg in logits[heads]])
    return levels


def erp_rays(h, w):
  lat = lat_of_rows(h)[:, None].expand(h, w)
  lon = (((torch.arange(w, dtype=torch.float32) + 0.5) / w) * 2 - 1)[None].expand(h, w) * math.pi
  return torch.stack(
    [torch.cos(lat) * torch.sin(lon), torch.sin(lat), torch.cos(lat) * torch.cos(lon)], -1
  )


def render_view(image, depth, t, tau=0.1, min_weight=0.25):
  """Forward splatting with a soft z-buffer: image [C, H, W], depth [H, W], t [3]."""
  c, h, w = image.shape
  p = erp_rays(h, w) * depth[..., None] - t
  r = p.norm(dim=-1)
  lat = torch.asin((p[..., 1] / r).clamp(-1, 1))
  lon = torch.atan2(p[..., 0], p[..., 2])
  rows = (0.5 - lat / math.pi) * h - 0.5
  cols = (lon / (2 * math.pi) + 0.5) * w - 0.5
  r0, c0 = rows.floor(), cols.floor()
  fr, fc = rows - r0, cols - c0
  r0, c0 = r0.long(), c0.long()
  tr = torch.stack([r0, r0, r0 + 1, r0 + 1])
  tc = torch.stack([c0, c0 + 1, c0, c0 + 1]) % w
  tw = torch.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc])
  tw = torch.where((tr >= 0) & (tr < h), tw, torch.zeros_like(tw))
  target = (tr.clamp(0, h - 1) * w + tc).reshape(-1)
  tw = tw.reshape(-1)
  tr_r = r.expand(4, h, w).reshape(-1)
  nearest = torch.full((h * w,), float("inf")).scatter_reduce(
    0, target, torch.where(tw > 0, tr_r, torch.full_like(tr_r, float("inf"))), "amin"
  )
  nearest = torch.where(torch.isfinite(nearest), nearest, torch.zeros_like(nearest)).detach()
  zw = tw * torch.exp(-(tr_r - nearest[target]) / tau)
  colours = image.reshape(c, 1, h * w).expand(c, 4, h * w).reshape(c, -1)
  payload = torch.cat([colours * zw, zw[None], tw[None]], 0)
  acc = torch.zeros(c + 2, h * w).index_add(1, target, payload).reshape(c + 2, h, w)
  mask = (acc[c + 1] >= min_weight).float()
  return acc[:c] / torch.where(acc[c] > 0, acc[c], torch.ones_like(acc[c])) * mask, mask


class PanoDepth(nn.Module):
  def __init__(self):
    super().__init__()
    self.coarse = CoordNet()
    self.stereo = Stereo()
    self.baseline = 0.24

  def forward(self, image):
    coarse = self.coarse(image)
    d = coarse.clamp(D_MIN, D_MAX)
    t = torch.tensor([0.0, self.baseline, 0.0])
    view = torch.stack([render_view(im, dd, t)[0] for im, dd in zip(image, d, strict=True)])
    levels = self.stereo(image, view, self.baseline)
    return coarse, levels


def berhu(pred, gt, valid):
  err = (pred - gt).abs()[valid]
  c = (0.2 * err.max()).detach().clamp_min(1e-6)
  return torch.where(err <= c, err, (err * err + c * c) / (2 * c)).mean()


def total_loss(out, gt):
  coarse, levels = out
  valid = gt > 0
  loss = berhu(coarse, gt, valid)
  for level in levels:  # panojax.losses.total_loss's default weights
    for mu, depth in zip((0.5, 0.7, 1.0), level, strict=True):
      loss = loss + 0.02 * mu * berhu(depth, gt, valid)
  return loss


def main():
  ap = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  ap.add_argument("--threads", type=int, default=2)
  ap.add_argument("--fwd-calls", type=int, default=5)
  ap.add_argument("--step-calls", type=int, default=3)
  ap.add_argument(
    "--serve",
    action="store_true",
    help="after the warm-up, print one JSON line, then run one call per line "
    "read ('forward', 'inference' or 'step') and print its times as a JSON "
    "line",
  )
  args = ap.parse_args()
  torch.set_num_threads(args.threads)
  torch.manual_seed(0)
  model = PanoDepth().train()
  params = {
    "coarse": sum(p.numel() for p in model.coarse.parameters()),
    "stereo": sum(p.numel() for p in model.stereo.parameters()),
  }
  image = torch.rand(1, 3, 256, 512)
  gt = torch.rand(1, 256, 512) * 7.5 + 0.5

  def forward():
    with torch.no_grad():
      model(image)

  def inference():
    model.eval()
    try:
      with torch.no_grad():
        model(image)
    finally:
      model.train()

  def step():
    model.zero_grad(set_to_none=True)
    total_loss(model(image), gt).backward()

  calls = {"forward": forward, "inference": inference, "step": step}

  def timed(name):
    c0, t0 = time.process_time(), time.perf_counter()
    calls[name]()
    return {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}

  for fn in calls.values():
    fn()  # warm-up
  info = {"torch": torch.__version__, "threads": torch.get_num_threads(), "params": params}
  if args.serve:
    print(json.dumps(info), flush=True)
    for line in sys.stdin:
      print(json.dumps(timed(line.strip())), flush=True)
    return
  print(json.dumps(info))
  for name, n in (
    ("forward", args.fwd_calls),
    ("inference", args.fwd_calls),
    ("step", args.step_calls),
  ):
    walls = sorted(timed(name)["wall_s"] for _ in range(n))
    print(f"{name}: median {walls[len(walls) // 2]:.3f} s, fastest {walls[0]:.3f} s")


if __name__ == "__main__":
  main()
