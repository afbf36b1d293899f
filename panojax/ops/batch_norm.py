"""Training-mode BatchNorm (+ ReLU) as one fused function with a closed-form VJP."""

import functools

import jax
import jax.numpy as jnp

from panojax.ops import policy
from panojax.ops.reduce import channel_sum


def batch_norm(
  x: jax.Array,
  scale: jax.Array,
  bias: jax.Array,
  epsilon: float = 1e-5,
  relu: bool = False,
  *,
  kernels: str | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Training-mode BatchNorm over all axes but the last, optionally followed by ReLU.

  Args:
    x: [..., W, C] (float32 or bfloat16: the statistics and the normalisation are float32
      either way, y is x's dtype); scale, bias: [C] float32.
    kernels: the policy of the statistics' sums (`channel_sum`), resolved here so that the
      backward pass, traced later, uses the same.
  Returns:
    (y [..., W, C], mean [C], var [C]): the batch's mean and (biased) variance, two-pass
    (E[(x - mean)^2]: one pass, E[x^2] - E[x]^2, cancels catastrophically for large means).
    The VJP is the closed form (two passes over x), with the gradients of mean and var.
  """
  return _batch_norm(x, scale, bias, float(epsilon), bool(relu), policy.resolve(kernels))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def _batch_norm(x, scale, bias, epsilon, relu, kernels):
  return _batch_norm_fwd(x, scale, bias, epsilon, relu, kernels)[0]


def _batch_norm_fwd(x, scale, bias, epsilon, relu, kernels):
  if x.ndim < 2 or scale.shape != x.shape[-1:] or bias.shape != x.shape[-1:]:
    raise ValueError(
      f"batch_norm: expected x [..., W, C] with scale and bias [C], got x "
      f"{x.shape}, scale {scale.shape}, bias {bias.shape}"
    )
  n = x.size // x.shape[-1]
  x32 = x.astype(jnp.float32)
  mean = channel_sum(x32, kernels) / n
  centred = x32 - mean
  var = channel_sum(jnp.square(centred), kernels) / n
  rstd = jax.lax.rsqrt(var + epsilon)
  y = centred * (rstd * scale) + bias
  if relu:
    y = jax.nn.relu(y)
  return (y.astype(x.dtype), mean, var), (x, mean, rstd, scale, bias)


def _batch_norm_bwd(epsilon, relu, kernels, residuals, cotangents):
  x, mean, rstd, scale, bias = residuals
  g, g_mean, g_var = cotangents
  n = x.size // x.shape[-1]
  g = g.astype(jnp.float32)
  centred = x.astype(jnp.float32) - mean
  if relu:  # the forward's pre-activation, recomputed (same expression, same mask)
    g = jnp.where(centred * (rstd * scale) + bias > 0, g, 0.0)
  xhat = centred * rstd
  d_bias = channel_sum(g, kernels)
  d_scale = channel_sum(g * xhat, kernels)
  dx = (scale * rstd) * (g - d_bias / n - xhat * (d_scale / n))
  dx = dx + g_mean / n + centred * (2.0 * g_var / n)
  return dx.astype(x.dtype), d_scale, d_bias


_batch_norm.defvjp(_batch_norm_fwd, _batch_norm_bwd)
