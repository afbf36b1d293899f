"""Numerical kernels behind the networks: convolutions, BatchNorm, resampling, Winograd and the
halving reductions, each chosen by one kernel policy (`policy`: "auto", "xla" or "cpu")."""

from panojax.ops.batch_norm import batch_norm
from panojax.ops.conv import (
  conv2d,
  conv3d_erp,
  conv3d_tap_outputs,
  conv3d_valid,
  conv_transpose3d_x2,
  matmul_channels,
  pad_depth,
  pad_erp,
)
from panojax.ops.policy import KERNELS, resolve, use
from panojax.ops.reduce import channel_sum, reduce_leading
from panojax.ops.resample import avg_pool, upsample_bilinear

__all__ = [
  "KERNELS",
  "avg_pool",
  "batch_norm",
  "channel_sum",
  "conv2d",
  "conv3d_erp",
  "conv3d_tap_outputs",
  "conv3d_valid",
  "conv_transpose3d_x2",
  "matmul_channels",
  "pad_depth",
  "pad_erp",
  "reduce_leading",
  "resolve",
  "upsample_bilinear",
  "use",
]
