"""One-file models: a trained model's variables, config and provenance in a safetensors file.

  panojax-export runs/quickstart --out quickstart.safetensors      # write
  predictor = inference.load_predictor("quickstart.safetensors")   # read

safetensors (a JSON header, then the raw little-endian arrays) is what the field shares
weights in: PyTorch and the Hugging Face hub read it, and reading one runs no code (no
pickle). panojax writes and reads it through the `safetensors` library (its numpy API), whose
validation is the format's reference: it refuses overlapping, aliased or out-of-range tensors,
gaps and trailing bytes. Each tensor is one model variable, named by its path in the model
("coarse.aspp.branches.0.bn.bias"); the header's string metadata holds:

  format            "panojax.model"
  format_version    the layout of this metadata and of the tensor names (`FORMAT_VERSION`);
                    any panojax reads a file of its own format version or an older one
  panojax_version   the writer's version (provenance only)
  config            JSON: the model config, and the data fields the predictor reads (height)
  step              the training step of the weights
  metrics           JSON: the validation metrics at that step ({} where none was recorded)

The config is data (strict JSON), never executed, and is bounded before any array is read:
a file cannot ask for more pixels, planes or views than `LIMITS`. Non-finite weights are
refused.
"""

import json
import pathlib
import struct
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import safetensors
import safetensors.numpy
from flax import nnx

import panojax
from panojax import io

FORMAT = "panojax.model"
FORMAT_VERSION = 1
SUFFIX = ".safetensors"
_MAX_HEADER = 100 << 20  # safetensors' own bound on the JSON header
DATA_FIELDS = ("name", "world", "height", "width")  # the config.data fields a model file keeps
# What a model file's config may ask for: a predictor compiles for its height, and the stereo
# net's cost volumes grow with the planes and views.
LIMITS = {"height": 2048, "planes": 256, "views": 8}


class ModelFileError(ValueError):
  """A file that is not a readable panojax model (corrupt, foreign, a newer format, or weights
  that are not finite)."""


def variable_name(path: tuple) -> str:
  """ "coarse.aspp.branches.0.bn.bias" of a jax key path into the model's variables."""
  parts = []
  for k in path:
    if isinstance(k, jax.tree_util.GetAttrKey) and k.name == "value":
      continue  # an nnx.Variable's payload
    parts.append(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))))
  return ".".join(parts)


def write_safetensors(path: str | pathlib.Path, tensors: dict, metadata: dict) -> pathlib.Path:
  """Writes {name: array} and {str: str} metadata as a safetensors file (atomically). The bytes
  are written by Python, so the file's mode follows the umask like any other (the library's
  save_file makes it readable by its owner only, which stops a shared model file)."""
  arrays = {name: np.ascontiguousarray(v) for name, v in tensors.items()}
  path = pathlib.Path(path)
  data = safetensors.numpy.save(arrays, {str(k): str(v) for k, v in metadata.items()})
  with io.atomic_path(path) as tmp:
    tmp.write_bytes(data)
  return path


def _strict_json(text: str, what: str) -> Any:
  """JSON without NaN, Infinity or a repeated key (which Python's json accepts)."""

  def constant(name):
    raise ValueError(f"{what}: {name} is not JSON")

  def pairs(items):
    keys = [k for k, _ in items]
    if len(set(keys)) != len(keys):
      raise ValueError(f"{what}: a repeated key")
    return dict(items)

  try:
    return json.loads(text, parse_constant=constant, object_pairs_hook=pairs)
  except RecursionError:
    raise ValueError(f"{what}: nested too deeply") from None


def read_header(path: str | pathlib.Path) -> tuple[dict, dict]:
  """({name: {dtype, shape, data_offsets}}, {str: str} metadata) of a safetensors file, from
  its header alone: the 8-byte length is checked against the file's size before the header
  is read, and the header is strict JSON. A file that breaks the format is a ModelFileError."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"no model file at {path}")
  size = path.stat().st_size

  def bad(why):
    return ModelFileError(f"{path}: not a safetensors model file, or a damaged one ({why})")

  with open(path, "rb") as f:
    first = f.read(8)
    if len(first) < 8:
      raise bad(f"{size} bytes")
    (n,) = struct.unpack("<Q", first)
    if n > min(_MAX_HEADER, size - 8):
      raise bad(f"a header of {n} bytes in a file of {size}")
    text = f.read(n)
  try:
    header = _strict_json(text.decode("utf-8"), "header")  # json.loads(bytes) takes UTF-16
  except UnicodeDecodeError as e:
    raise bad(f"header: not UTF-8 ({e.reason})") from None
  except ValueError as e:
    raise bad(str(e)) from None
  if not isinstance(header, dict):
    raise bad("the header is not a JSON object")
  metadata = header.pop("__metadata__", {})
  if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
    raise bad("__metadata__ is not a map of strings")
  return header, metadata


def read_safetensors(path: str | pathlib.Path) -> tuple[dict, dict]:
  """({name: numpy array}, {str: str} metadata) of a whole safetensors file, validated by the
  `safetensors` library; a file that breaks the format is a ModelFileError."""
  _, metadata = read_header(path)
  with _open(path) as f:
    return {name: _tensor(path, f, name) for name in f.keys()}, metadata


def _open(path):
  try:
    return safetensors.safe_open(str(path), framework="numpy")
  except (safetensors.SafetensorError, OSError) as e:
    raise ModelFileError(f"{path}: not a safetensors model file, or a damaged one ({e})") from None


def _tensor(path, f, name):
  try:
    return f.get_tensor(name)
  except (safetensors.SafetensorError, TypeError, ValueError) as e:
    raise ModelFileError(f"{path}: tensor {name!r} cannot be read ({e})") from None


def check_limits(config: ml_collections.ConfigDict) -> None:
  """Raises ValueError where a model file's config asks for more than `LIMITS`."""
  height = config.get("data", {}).get("height", 0)
  planes = max(config.model.stereo.planes, default=0)
  views = len(config.model.get("views", ()))
  for name, value in (("data.height", height), ("model.stereo.planes", planes)):
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
      raise ValueError(f"{name} {value!r} is not a size")
  asked = {"height": height, "planes": planes, "views": views}
  for key, value in asked.items():
    if value > LIMITS[key]:
      raise ValueError(f"its config asks for {key} {value}, above the limit of {LIMITS[key]}")


def write(
  path: str | pathlib.Path,
  config: ml_collections.ConfigDict,
  variables: nnx.State,
  *,
  step: int,
  metrics: dict | None = None,
) -> pathlib.Path:
  """Writes a model file of `variables` (`nnx.state` of a PanoDepth built from config.model)."""
  flat = jax.tree_util.tree_flatten_with_path(variables)[0]
  tensors = {variable_name(p): np.asarray(jax.device_get(x)) for p, x in flat}
  kept = {
    "model": config.model.to_dict(),
    "data": {k: config.data[k] for k in DATA_FIELDS if k in config.data},
  }
  return write_safetensors(
    path,
    tensors,
    {
      "format": FORMAT,
      "format_version": str(FORMAT_VERSION),
      "panojax_version": panojax.__version__,
      "config": json.dumps(kept),
      "step": str(int(step)),
      "metrics": json.dumps(metrics or {}),
    },
  )


def read(path: str | pathlib.Path, abstract_model: Any) -> tuple:
  """(config, graphdef, variables, step, metrics) of a model file, the variables on the
  structure of `abstract_model(config.model)` -> (graphdef, abstract variables), e.g.
  `inference.abstract_model`. The header, the metadata, the config's limits and every array's
  name, shape and dtype are checked before any array is read; then each array is read once
  (peak memory about the file's size) and must be finite. Raises ModelFileError for a damaged
  file, a newer format, or arrays that do not fit the model its config builds."""
  header, meta = read_header(path)
  if meta.get("format") != FORMAT:
    raise ModelFileError(
      f"{path}: a safetensors file, but not a panojax model (metadata format "
      f"{meta.get('format')!r}); panojax-export writes them"
    )
  # Files from before the format had a version were written as format 1.
  version = meta.get("format_version", "1")
  if not version.isdigit() or int(version) > FORMAT_VERSION:
    raise ModelFileError(
      f"{path}: model file format {version!r} (panojax {meta.get('panojax_version')}); this "
      f"panojax {panojax.__version__} reads format {FORMAT_VERSION} and older: upgrade panojax"
    )
  try:
    config = ml_collections.ConfigDict(_strict_json(meta["config"], "config"))
    step, metrics = int(meta["step"]), _strict_json(meta["metrics"], "metrics")
    check_limits(config)
    graphdef, abstract = abstract_model(config.model)
  except (KeyError, ValueError, TypeError, AttributeError) as e:
    raise ModelFileError(f"{path}: unusable metadata ({type(e).__name__}: {e})") from None
  flat, treedef = jax.tree_util.tree_flatten_with_path(abstract)
  names = [variable_name(p) for p, _ in flat]
  missing, extra = sorted(set(names) - set(header)), sorted(set(header) - set(names))
  if missing or extra:
    raise ModelFileError(
      f"{path}: its arrays do not match the model its config builds (missing "
      f"{missing[:3]}, unexpected {extra[:3]})"
    )
  with _open(path) as f:  # the library's own validation of the whole header
    for name, (_, want) in zip(names, flat, strict=True):
      view = f.get_slice(name)
      shape, dtype = tuple(view.get_shape()), view.get_dtype()
      if shape != tuple(want.shape) or dtype != _code(want.dtype):
        raise ModelFileError(
          f"{path}: {name} is {shape} {dtype}, the model needs "
          f"{tuple(want.shape)} {np.dtype(want.dtype).name}"
        )
    arrays = []
    for name in names:
      a = _tensor(path, f, name)
      if not np.all(np.isfinite(a)):
        raise ModelFileError(
          f"{path}: {name} holds {int(np.sum(~np.isfinite(a)))} non-finite values"
        )
      arrays.append(jnp.asarray(a))
      del a
  variables = jax.tree_util.tree_unflatten(treedef, arrays)
  return config, graphdef, variables, step, metrics


_CODES = {
  "float64": "F64",
  "float32": "F32",
  "float16": "F16",
  "bfloat16": "BF16",
  "int64": "I64",
  "int32": "I32",
  "int16": "I16",
  "int8": "I8",
  "uint64": "U64",
  "uint32": "U32",
  "uint16": "U16",
  "uint8": "U8",
  "bool": "BOOL",
}


def _code(dtype) -> str:
  """safetensors' name of a numpy dtype ("F32", "BF16", ...)."""
  return _CODES.get(np.dtype(dtype).name, np.dtype(dtype).name)
