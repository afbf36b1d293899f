"""Depth for users: a jitted predictor from a training workdir, and a serialized export.

  predictor = load_predictor("runs/quickstart")        # latest checkpoint; step="best" or int
  depth = predictor(image)                        # [H, W, 3] or [B, H, W, 3]: uint8, or float 0-1
  out = predictor(image, outputs=("depth", "coarse", "levels", "synth", "confidence"))
  depth = predictor.fn(predictor.variables, images)    # the pure jitted function (model size)
  predictor.export("model.jaxexport"); f = load_exported("model.jaxexport"); f(images)

Images of any ERP size are resized to the model's resolution (area), predicted in one jitted
call (compiled once per input shape), and the depth maps are resized back (bilinear, in
metres, wrapping around the seam: `io.resize`). Only the model's variables are restored: no
optimizer state is read, and no training code is imported.
"""

import pathlib
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from panojax import checkpoint, io, ops
from panojax.models import panodepth

OUTPUTS = ("depth", "coarse", "levels", "synth", "confidence")
PLATFORMS = ("cpu", "cuda", "tpu")  # what `Predictor.export` lowers for by default


def _as_float_images(images):
  a = np.asarray(images)
  if a.dtype == np.uint8:
    a = a.astype(np.float32) / 255.0
  elif a.dtype == np.uint16:
    a = a.astype(np.float32) / 65535.0
  else:
    a = a.astype(np.float32)
  if a.ndim not in (3, 4) or a.shape[-1] != 3:
    raise ValueError(f"images: expected [H, W, 3] or [B, H, W, 3], got shape {a.shape}")
  if a.shape[-2] != 2 * a.shape[-3]:
    raise ValueError(
      f"images: equirectangular input needs W == 2H, got {a.shape[-3]}x{a.shape[-2]}"
    )
  if not np.all(np.isfinite(a)):
    raise ValueError("images: contains non-finite values")
  lo, hi = float(a.min()), float(a.max())
  if lo < -0.05 or hi > 1.05:  # e.g. 0-255 floats, or mean/std-normalised images
    raise ValueError(
      f"images: float values in [{lo:.3g}, {hi:.3g}]; the model takes RGB in "
      "[0, 1] (pass uint8 / uint16, or divide by 255; tone-map HDR images)"
    )
  return a


def abstract_model(model_config):
  """(graphdef, abstract variables) of `PanoDepth.from_config(model_config)`, built without
  computing anything."""
  model = nnx.eval_shape(lambda: panodepth.PanoDepth.from_config(model_config, rngs=nnx.Rngs(0)))
  return nnx.split(model)


def load_model(path, step: int | str | None = None):
  """(config, graphdef, variables, step): a workdir's model at a checkpoint.

  path: a bin/train.py workdir or its checkpoints/ folder. step: None or "latest", "best"
  (best validation AbsRel; the latest when none was recorded), or a step number (an int, or its
  digits as a string, as a command line gives it).
  """
  with checkpoint.open_run(path, step) as (config, ck, step):
    graphdef, abstract = abstract_model(config.model)
    variables = ck.restore_model(step, abstract)
  return config, graphdef, variables, int(step)


class Predictor:
  """Callable depth predictor bound to trained model variables (see the module docstring)."""

  def __init__(self, config, graphdef, variables, step, *, resolution=None):
    self.config, self.step = config, step
    self.graphdef = graphdef
    self.variables = variables
    self.height = int(resolution or config.data.height)
    if self.height % 16:
      raise ValueError(f"resolution: need a height divisible by 16, got {self.height}")
    self.d_min, self.d_max = float(config.model.d_min), float(config.model.d_max)
    self.translations = np.asarray(config.model.views, np.float32).reshape(-1, 3)
    self.mode = config.model.mode
    if self.mode == "stereo":
      raise ValueError(
        "load_predictor: a stereo-only checkpoint needs real extra views; "
        "monocular prediction needs a two_stage, coarse or refine model"
      )
    self._fns = {}
    self.fn = jax.jit(self._predict(("depth",)))

  def _predict(self, outputs):
    """The pure (variables, images [B, H, W, 3]) -> outputs function, not jitted: a jitted one
    keeps its first trace, and `export` traces it again for other platforms."""
    graphdef = self.graphdef

    def predict(variables, images):
      model = nnx.merge(graphdef, variables)
      model = nnx.view(model, use_running_average=True)
      out = model(images)
      res = {}
      for k in outputs:
        if k == "depth":
          res[k] = jnp.clip(out["depth"], self.d_min, self.d_max)
        elif k in out:
          res[k] = out[k]
      return res["depth"] if outputs == ("depth",) else res

    return predict

  def __call__(self, images, *, outputs=("depth",)):
    """Depth in metres at the input size ([H, W] or [B, H, W]); a dict if several outputs."""
    outputs = tuple(outputs)
    bad = set(outputs) - set(OUTPUTS)
    if bad:
      raise ValueError(f"outputs: unknown {sorted(bad)}; choose from {OUTPUTS}")
    a = _as_float_images(images)
    single = a.ndim == 3
    if single:
      a = a[None]
    h, w = a.shape[1:3]
    model_in = (
      a if h == self.height else np.stack([io.resize(x, self.height, 2 * self.height) for x in a])
    )
    key = outputs
    if key not in self._fns:
      self._fns[key] = self.fn if outputs == ("depth",) else jax.jit(self._predict(outputs))
    res = self._fns[key](self.variables, jnp.asarray(model_in))
    res = {"depth": res} if outputs == ("depth",) else res
    res = jax.tree.map(np.asarray, res)
    back = {}
    for k, v in res.items():
      back[k] = self._resize_back(k, v, h, w)
      if single:
        back[k] = back[k][0] if not isinstance(back[k], list) else [x[0] for x in back[k]]
    return back["depth"] if outputs == ("depth",) else back

  def _resize_back(self, key, v, h, w):
    if isinstance(v, list):
      return [self._resize_back(key, x, h, w) for x in v]
    if v.shape[1] == h:
      return v
    if key == "synth":
      return np.stack([[io.resize(x, h, w) for x in views] for views in v])
    return np.stack([io.resize(x, h, w) for x in v])

  def export(self, path, *, batch_size=1, platforms=PLATFORMS):
    """Serializes the depth function with its weights (jax.export) for `load_exported`: one
    artifact lowered for each of `platforms`, each with its own kernels under the model's
    policy ("auto": the CPU's forms on the CPU, the plain XLA ones elsewhere). Lowering needs
    no device of those platforms."""
    from jax import export

    variables, predict = self.variables, self._predict(("depth",))
    fn = jax.jit(ops.policy.for_platforms(lambda images: predict(variables, images), platforms))
    spec = jax.ShapeDtypeStruct((batch_size, self.height, 2 * self.height, 3), jnp.float32)
    exported = export.export(fn, platforms=tuple(platforms))(spec)
    path = pathlib.Path(path)
    with io.atomic_path(path) as tmp:
      tmp.write_bytes(exported.serialize())
    return path


def load_exported(path) -> Callable[[jax.Array], jax.Array]:
  """A callable images [B, H, W, 3] float32 (the exported size) -> depth [B, H, W], on the
  platform at hand (one of those it was exported for)."""
  from jax import export

  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"no exported model at {path}")
  try:
    exported = export.deserialize(bytearray(path.read_bytes()))
  except Exception as e:  # flatbuffers' own errors say nothing about the file
    raise ValueError(
      f"{path}: not a model written by Predictor.export (jax.export), or a "
      f"damaged one ({type(e).__name__}: {str(e)[:200]})"
    ) from e
  return exported.call


def load_predictor(
  checkpoint_dir, *, step: int | str | None = None, resolution: int | None = None
) -> "Predictor":
  """A `Predictor` from a bin/train.py workdir (or its checkpoints/ folder).

  step: None (latest), "best" (best validation AbsRel) or a step number.
  resolution: the model's input height (default: the training height).
  """
  config, graphdef, variables, step = load_model(checkpoint_dir, step)
  return Predictor(config, graphdef, variables, step, resolution=resolution)
