"""berHu with validity masks, and the two-stage total loss (paper section 4.3)."""

from collections.abc import Sequence

import jax
import jax.numpy as jnp


def berhu(pred: jax.Array, gt: jax.Array, valid: jax.Array) -> jax.Array:
  """Reverse Huber over the valid pixels of the batch (Laina et al. 2016).

  c = 0.2 max |e| over the valid pixels, without gradient through c:
  |e| for |e| <= c, (e^2 + c^2) / (2c) beyond. Mean over valid pixels (0 if there are none).
  """
  # gt outside `valid` may be NaN or inf (no return): zeroed first, or its product with the
  # zero mask would still be NaN, forward and in the gradient.
  gt = jnp.where(valid, gt, 0.0)
  valid = valid.astype(pred.dtype)
  err = jnp.abs(pred - gt) * valid
  c = jax.lax.stop_gradient(0.2 * jnp.max(err))
  c = jnp.maximum(c, 1e-6)
  per_pixel = jnp.where(err <= c, err, (err * err + c * c) / (2 * c)) * valid
  return jnp.sum(per_pixel) / jnp.maximum(jnp.sum(valid), 1.0)


def total_loss(
  outputs: dict,
  gt: jax.Array,
  valid: jax.Array,
  *,
  coarse_weight: float = 1.0,
  stereo_weight: float = 0.02,
  level_weights: Sequence[float] = (1.0, 1.0, 1.0),
  intermediate_weights: Sequence[float] = (0.5, 0.7, 1.0),
  refine_weight: float = 1.0,
  refined: bool = False,
) -> tuple[jax.Array, dict[str, jax.Array]]:
  """omega1 L_coarse + omega2 sum_l lambda_l sum_k mu_k L_berHu(level l, hourglass k).

  The hourglass weights mu are applied to the last len(mu) intermediate outputs of a level
  (PSMNet's 0.5 / 0.7 / 1.0); a level with one hourglass uses the last weight only.
  refined: whether outputs["depth"] is a refinement of outputs["coarse"] (a "refine" model
  past its first stage), which then has a loss term of its own.
  Returns (loss, dict of the terms).
  """
  terms = {}
  loss = 0.0
  if "coarse" in outputs:
    terms["coarse"] = berhu(outputs["coarse"], gt, valid)
    loss = loss + coarse_weight * terms["coarse"]
  if "levels" in outputs:
    stereo = 0.0
    for l, inter in enumerate(outputs["intermediates"]):
      mus = intermediate_weights[-len(inter) :]
      level = sum(mu * berhu(d, gt, valid) for mu, d in zip(mus, inter, strict=True))
      terms[f"level{l + 1}"] = berhu(inter[-1], gt, valid)
      stereo = stereo + level_weights[l] * level
    terms["stereo"] = stereo
    loss = loss + stereo_weight * stereo
  elif refined:
    terms["refined"] = berhu(outputs["depth"], gt, valid)
    loss = loss + refine_weight * terms["refined"]
  return loss, terms
