"""Depth for users: a jitted predictor from a training workdir, a model file or an export.

  predictor = load_predictor("panodepth-synthetic")    # a model that ships with panojax
  predictor = load_predictor("runs/quickstart")        # latest checkpoint; step="best" or int
  predictor = load_predictor("model.safetensors")      # panojax-export's one-file model
  depth = predictor(image)               # [H, W, 3] or [B, H, W, 3]: uint8, or float 0-1
  depth = predictor("pano.jpg")          # a path; a list of paths or arrays gives a list
  depths = predictor(paths, batch_size=8)     # a long list runs in jitted batches of 8
  out = predictor(image, outputs=("depth", "coarse", "levels", "synth", "confidence"))
  depth = predictor.fn(predictor.variables, images)    # the pure jitted function (model size)
  predictor.export("model.jaxexport"); load_predictor("model.jaxexport")(image)

Images of any ERP size are resized to the model's resolution (area; 8-bit images, from a file
or as uint8 arrays, in uint8, so a large input never takes float32's memory), predicted in jitted
batches (compiled once per batch shape: a short last batch is padded), and the depth maps are
resized back (bilinear, in metres, wrapping around the seam: `io.resize`). Only the model's
variables are restored: no optimizer state is read, and no training code is imported.
"""

import os
import pathlib
import re
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from panojax import io, model_file, ops, pretrained, validate
from panojax import workdir as wd
from panojax.models import panodepth

OUTPUTS = ("depth", "coarse", "levels", "synth", "confidence")
PLATFORMS = ("cpu", "cuda", "tpu")  # what `Predictor.export` lowers for by default
LIST_BATCH_SIZE = 8  # images per jitted call for a list input, unless batch_size= says
# The custom calls a .jaxexport may hold: jax's own sharding and shape-check markers. panojax's
# exports hold none; any other names native code (a kernel library, an FFI handler) to run.
EXPORT_CUSTOM_CALLS = (
  "Sharding",
  "SPMDFullToShardShape",
  "SPMDShardToFullShape",
  "shape_assertion",
)


def _checked_images(images):
  """The images as the predictor keeps them until their resize: uint8 as they are (a quarter
  of float32's memory), anything else as float32 in [0, 1]; ValueError for a bad shape or
  range."""
  a = np.asarray(images)
  if a.dtype == np.uint16:
    a = a.astype(np.float32) / 65535.0
  elif a.dtype != np.uint8:
    a = a.astype(np.float32)
  if a.ndim not in (3, 4) or a.shape[-1] != 3:
    raise ValueError(f"images: expected [H, W, 3] or [B, H, W, 3], got shape {a.shape}")
  validate.check_erp_shape(a.shape[-3], a.shape[-2], "images")
  if a.dtype == np.uint8:
    return a
  if not np.all(np.isfinite(a)):
    raise ValueError("images: contains non-finite values")
  lo, hi = float(a.min()), float(a.max())
  if lo < -0.05 or hi > 1.05:  # e.g. 0-255 floats, or mean/std-normalised images
    raise ValueError(
      f"images: float values in [{lo:.3g}, {hi:.3g}]; the model takes RGB in "
      "[0, 1] (pass uint8 / uint16, or divide by 255; tone-map HDR images)"
    )
  return a


def _model_input(x, height):
  """One checked image [H, W, 3] as the model's float32 input [height, 2 height, 3]: a larger
  uint8 image is area-averaged in uint8 first (as training sees its images: uint8, see
  `pipeline.to_wire`), so a large input never takes float32's memory at its full size."""
  if x.shape[0] > height and x.dtype == np.uint8:
    x = io.resize(x, height, 2 * height)
  if x.dtype == np.uint8:
    x = x.astype(np.float32) / np.float32(255.0)
  return x if x.shape[0] == height else io.resize(x, height, 2 * height)


def _gather(images):
  """(form, [checked [H, W, 3] images]) of a predictor's input: "single" (an array [H, W, 3]
  or a path), "batch" (an array [B, H, W, 3]) or "list" (of paths and arrays, any sizes)."""
  if isinstance(images, (str, os.PathLike)):
    return "single", [_read(images)]
  if isinstance(images, (list, tuple)):
    if not images:
      raise ValueError("images: an empty list")
    out = []
    for i, x in enumerate(images):
      x = _read(x) if isinstance(x, (str, os.PathLike)) else _checked_images(x)
      if x.ndim != 3:
        raise ValueError(f"images[{i}]: a list holds single images [H, W, 3], got {x.shape}")
      out.append(x)
    return "list", out
  a = _checked_images(images)
  return ("single", [a]) if a.ndim == 3 else ("batch", list(a))


def _read(path):
  try:
    return _checked_images(io.read_image(path, keep_uint8=True))
  except ValueError as e:
    raise ValueError(f"{path}: {e}") from None


def _resize_back(key, v, h, w):
  """One image's output `v` at the input size h x w (levels: a list; synth: [V, ...])."""
  if isinstance(v, list):
    return [_resize_back(key, x, h, w) for x in v]
  if key == "synth":
    return np.stack([_resize_back("view", x, h, w) for x in v])
  return v if v.shape[0] == h else io.resize(v, h, w)


def abstract_model(model_config: ml_collections.ConfigDict) -> tuple[nnx.GraphDef, nnx.State]:
  """(graphdef, abstract variables) of `PanoDepth.from_config(model_config)`, built without
  computing anything."""
  model = nnx.eval_shape(lambda: panodepth.PanoDepth.from_config(model_config, rngs=nnx.Rngs(0)))
  return nnx.split(model)


def load_model(
  path: str | pathlib.Path,
  step: int | str | None = None,
  *,
  config: ml_collections.ConfigDict | None = None,
) -> tuple[ml_collections.ConfigDict, nnx.GraphDef, nnx.State, int]:
  """(config, graphdef, variables, step): a workdir's model at a checkpoint.

  path: a panojax-train workdir or its checkpoints/ folder. step: None or "latest", "best"
  (best validation AbsRel; the latest when none was recorded), or a step number (an int, or its
  digits as a string, as a command line gives it). config: the run's config, if the caller has
  read it already (`workdir.load_config`).
  """
  with wd.open_run(path, step, config=config) as (config, ck, step):
    graphdef, abstract = abstract_model(config.model)
    variables = ck.restore_model(step, abstract)
  return config, graphdef, variables, int(step)


class Predictor:
  """Callable depth predictor bound to trained model variables (see the module docstring).

  config: the run's config (model, data.height); step: the training step of the weights;
  metrics: the validation metrics at that step, where known ({} otherwise).
  """

  fixed_batch = None  # a batch size the compiled function requires (an export's)
  supported = OUTPUTS

  def __init__(
    self,
    config: ml_collections.ConfigDict,
    graphdef: nnx.GraphDef,
    variables: nnx.State,
    step: int,
    *,
    resolution: int | None = None,
    metrics: dict | None = None,
  ):
    self.config, self.step, self.metrics = config, step, dict(metrics or {})
    self.graphdef = graphdef
    self.variables = variables
    self.height = int(resolution or config.data.height)
    if self.height % 16:
      raise ValueError(f"resolution: need a height divisible by 16, got {self.height}")
    self.d_min, self.d_max = float(config.model.d_min), float(config.model.d_max)
    if panodepth.MODES[config.model.mode].given_views:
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

  def _run(self, outputs, images):
    """{output: numpy array [B, ...]} of model-size float32 images [B, h, 2h, 3]."""
    if outputs not in self._fns:
      self._fns[outputs] = self.fn if outputs == ("depth",) else jax.jit(self._predict(outputs))
    res = self._fns[outputs](self.variables, jnp.asarray(images))
    return jax.tree.map(np.asarray, {"depth": res} if outputs == ("depth",) else res)

  def __call__(
    self, images: Any, *, outputs: Sequence[str] = ("depth",), batch_size: int | None = None
  ) -> Any:
    """Depth in metres at each input's size: [H, W] for one image (an array or a path),
    [B, H, W] for an array batch, a list for a list; a dict (or a list of dicts) if several
    outputs. batch_size: images per jitted call (default: an array batch whole, a list in
    batches of LIST_BATCH_SIZE)."""
    outputs = tuple(outputs)
    bad = set(outputs) - set(self.supported)
    if bad:
      raise ValueError(f"outputs: {sorted(bad)} not available; choose from {self.supported}")
    form, items = _gather(images)
    if self.fixed_batch and batch_size not in (None, self.fixed_batch):
      raise ValueError(f"batch_size: this export runs batches of {self.fixed_batch} only")
    size = self.fixed_batch or batch_size or (LIST_BATCH_SIZE if form == "list" else len(items))
    if size < 1:
      raise ValueError(f"batch_size: need at least 1, got {size}")
    results = []
    for i in range(0, len(items), size):
      chunk = items[i : i + size]
      model_in = [_model_input(x, self.height) for x in chunk]
      # Every call of one __call__ has one shape (one compile): the last batch is padded.
      pad = (size if self.fixed_batch or len(items) > size else len(chunk)) - len(chunk)
      res = self._run(outputs, np.stack(model_in + model_in[-1:] * pad))
      for j, x in enumerate(chunk):
        one = jax.tree.map(lambda v, j=j: v[j], res)
        results.append({k: _resize_back(k, v, *x.shape[:2]) for k, v in one.items()})
    if outputs == ("depth",):
      results = [r["depth"] for r in results]
    if form == "single":
      return results[0]
    if form == "list":
      return results
    return jax.tree.map(lambda *xs: np.stack(xs), *results)

  def export(
    self, path: str | pathlib.Path, *, batch_size: int = 1, platforms: Sequence[str] = PLATFORMS
  ) -> pathlib.Path:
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


class ExportedPredictor(Predictor):
  """A `Predictor` over a `Predictor.export` file: the same resizing and batching, depth only
  (the export's one output), in batches of the exported size."""

  supported = ("depth",)

  def __init__(self, exported: jax.export.Exported, path: str | pathlib.Path):
    (aval,) = exported.in_avals
    self.fixed_batch, self.height = int(aval.shape[0]), int(aval.shape[1])
    self.config, self.step, self.metrics, self.path = None, None, {}, path
    self.fn = exported.call

  def _run(self, outputs, images):
    return {"depth": np.asarray(self.fn(jnp.asarray(images)))}

  def export(self, path: str | pathlib.Path, **kwargs: Any) -> pathlib.Path:
    raise ValueError(f"{self.path} is an export already; export from the workdir or model file")


def load_exported(path: str | pathlib.Path) -> ExportedPredictor:
  """The `ExportedPredictor` of a `Predictor.export` file, on the platform at hand (one of
  those it was exported for). An export that calls native code (custom calls other than
  `EXPORT_CUSTOM_CALLS`) is refused."""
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
  calls = set(re.findall(r"custom_call\s*@([\w.$-]+)", exported.mlir_module()))
  foreign = sorted(calls - set(EXPORT_CUSTOM_CALLS))
  if foreign:
    raise ValueError(
      f"{path}: the export calls native code that panojax's exports never do "
      f"(custom calls {', '.join(foreign)}): refused, as a program you did not write"
    )
  return ExportedPredictor(exported, path)


def load_predictor(
  source: str | pathlib.Path, *, step: int | str | None = None, resolution: int | None = None
) -> Predictor:
  """A `Predictor` from a named model (`pretrained.names()`, packaged with panojax), a
  panojax-train workdir (or its checkpoints/ folder), a model file (`panojax-export`'s
  .safetensors) or a `Predictor.export` file (.jaxexport).

  step: None (latest), "best" (best validation AbsRel) or a step number: workdirs only.
  resolution: the model's input height (default: the training height; not for an export).
  """
  if pretrained.is_name(source):  # a model that ships with panojax
    source = pretrained.path(str(source))
  path = pathlib.Path(source)
  if path.suffix == ".jaxexport":
    if step is not None or resolution is not None:
      raise ValueError(f"{path}: an export has one step and one resolution")
    return load_exported(path)
  if path.is_file() or path.suffix == model_file.SUFFIX:
    if step is not None:
      raise ValueError(f"{path}: a model file holds one step; step= is for workdirs")
    config, graphdef, variables, step, metrics = model_file.read(path, abstract_model)
    return Predictor(config, graphdef, variables, step, resolution=resolution, metrics=metrics)
  config, graphdef, variables, step = load_model(path, step)
  metrics = wd.eval_record(path, step)
  return Predictor(config, graphdef, variables, step, resolution=resolution, metrics=metrics)
