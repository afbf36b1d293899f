"""One-file models: a trained model's variables, config and provenance in a safetensors file.

  panojax-export runs/quickstart --out quickstart.safetensors      # write
  predictor = inference.load_predictor("quickstart.safetensors")   # read

safetensors (a JSON header, then the raw little-endian arrays) is what the field shares
weights in: the `safetensors` library, PyTorch and the Hugging Face hub read it, and reading
one runs no code (no pickle). panojax writes and reads it with numpy alone. Each tensor is one
model variable, named by its path in the model ("coarse.aspp.branches.0.bn.bias"); the header's
string metadata holds:

  format            "panojax.model"
  panojax_version   the writer's version; another version is refused (the networks may differ)
  config            JSON: the model config, and the data fields the predictor reads (height)
  step              the training step of the weights
  metrics           JSON: the validation metrics at that step ({} where none was recorded)

The config is data (JSON), never executed.
"""

import json
import math
import pathlib
import struct

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

import panojax
from panojax import io

FORMAT = "panojax.model"
SUFFIX = ".safetensors"
_MAX_HEADER = 100 << 20  # safetensors' own bound on the JSON header
_DTYPES = {
  "F64": "float64",
  "F32": "float32",
  "F16": "float16",
  "BF16": "bfloat16",
  "I64": "int64",
  "I32": "int32",
  "I16": "int16",
  "I8": "int8",
  "U64": "uint64",
  "U32": "uint32",
  "U16": "uint16",
  "U8": "uint8",
  "BOOL": "bool",
}
_CODES = {v: k for k, v in _DTYPES.items()}
DATA_FIELDS = ("name", "height", "width")  # the config.data fields a model file keeps


class ModelFileError(ValueError):
  """A file that is not a readable panojax model (corrupt, foreign, or another version)."""


def variable_name(path) -> str:
  """ "coarse.aspp.branches.0.bn.bias" of a jax key path into the model's variables."""
  parts = []
  for k in path:
    if isinstance(k, jax.tree_util.GetAttrKey) and k.name == "value":
      continue  # an nnx.Variable's payload
    parts.append(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))))
  return ".".join(parts)


def write_safetensors(path, tensors: dict, metadata: dict) -> pathlib.Path:
  """Writes {name: array} and {str: str} metadata as a safetensors file (atomically)."""
  header, offset, arrays = {}, 0, []
  for name, value in tensors.items():
    a = np.ascontiguousarray(value)
    if a.dtype.name not in _CODES:
      raise TypeError(f"{name}: dtype {a.dtype} has no safetensors code")
    a = a.astype(a.dtype.newbyteorder("<"), copy=False)
    header[name] = {
      "dtype": _CODES[a.dtype.name],
      "shape": list(a.shape),
      "data_offsets": [offset, offset + a.nbytes],
    }
    offset += a.nbytes
    arrays.append(a)
  header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
  text = json.dumps(header, separators=(",", ":")).encode()
  text += b" " * (-len(text) % 8)  # the data starts 8-byte aligned
  path = pathlib.Path(path)
  with io.atomic_path(path) as tmp, open(tmp, "wb") as f:
    f.write(struct.pack("<Q", len(text)))
    f.write(text)
    for a in arrays:
      f.write(a.tobytes())
  return path


def read_safetensors(path) -> tuple[dict, dict]:
  """({name: numpy array}, {str: str} metadata) of a safetensors file; a file that does not
  follow the format is a ModelFileError naming what is wrong."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"no model file at {path}")
  raw = path.read_bytes()

  def bad(why):
    return ModelFileError(f"{path}: not a safetensors model file, or a damaged one ({why})")

  if len(raw) < 8:
    raise bad(f"{len(raw)} bytes")
  (n,) = struct.unpack("<Q", raw[:8])
  if n > min(_MAX_HEADER, len(raw) - 8):
    raise bad(f"a header of {n} bytes in a file of {len(raw)}")
  try:
    header = json.loads(raw[8 : 8 + n])
  except (UnicodeDecodeError, json.JSONDecodeError) as e:
    raise bad(f"header: {e}") from None
  if not isinstance(header, dict):
    raise bad("the header is not a JSON object")
  metadata = header.pop("__metadata__", {})
  if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
    raise bad("__metadata__ is not a map of strings")
  data, tensors = memoryview(raw)[8 + n :], {}
  for name, entry in header.items():
    try:
      dtype = np.dtype(_DTYPES[entry["dtype"]]).newbyteorder("<")
      shape = tuple(int(d) for d in entry["shape"])
      start, end = (int(o) for o in entry["data_offsets"])
    except (KeyError, TypeError, ValueError):
      raise bad(f"tensor {name!r}: entry {entry!r}") from None
    if min(shape, default=0) < 0 or not 0 <= start <= end <= len(data):
      raise bad(f"tensor {name!r}: offsets {start}..{end} beyond the {len(data)} data bytes")
    if end - start != math.prod(shape) * dtype.itemsize:
      raise bad(f"tensor {name!r}: {end - start} bytes for shape {shape} {dtype.name}")
    tensors[name] = np.frombuffer(data[start:end], dtype).reshape(shape).astype(dtype.name)
  return tensors, metadata


def write(path, config, variables, *, step: int, metrics: dict | None = None) -> pathlib.Path:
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
      "panojax_version": panojax.__version__,
      "config": json.dumps(kept),
      "step": str(int(step)),
      "metrics": json.dumps(metrics or {}),
    },
  )


def read(path, abstract_model):
  """(config, graphdef, variables, step, metrics) of a model file, the variables on the structure of
  `abstract_model(config.model)` -> (graphdef, abstract variables), e.g.
  `inference.abstract_model`. Raises ModelFileError for a damaged file, one from another
  panojax version, or one whose arrays do not fit the model its config builds."""
  tensors, meta = read_safetensors(path)
  if meta.get("format") != FORMAT:
    raise ModelFileError(
      f"{path}: a safetensors file, but not a panojax model (metadata format "
      f"{meta.get('format')!r}); panojax-export writes them"
    )
  if meta.get("panojax_version") != panojax.__version__:
    raise ModelFileError(
      f"{path}: written by panojax {meta.get('panojax_version')}, this is panojax "
      f"{panojax.__version__}; export it again with this version"
    )
  try:
    config = ml_collections.ConfigDict(json.loads(meta["config"]))
    step, metrics = int(meta["step"]), json.loads(meta["metrics"])
    graphdef, abstract = abstract_model(config.model)
  except (KeyError, ValueError, TypeError) as e:
    raise ModelFileError(f"{path}: unusable metadata ({type(e).__name__}: {e})") from None
  flat, treedef = jax.tree_util.tree_flatten_with_path(abstract)
  names = [variable_name(p) for p, _ in flat]
  missing, extra = sorted(set(names) - set(tensors)), sorted(set(tensors) - set(names))
  if missing or extra:
    raise ModelFileError(
      f"{path}: its arrays do not match the model its config builds (missing "
      f"{missing[:3]}, unexpected {extra[:3]})"
    )
  for name, (_, want) in zip(names, flat, strict=True):
    have = tensors[name]
    if have.shape != tuple(want.shape) or have.dtype != want.dtype:
      raise ModelFileError(
        f"{path}: {name} is {have.shape} {have.dtype}, the model needs "
        f"{tuple(want.shape)} {np.dtype(want.dtype).name}"
      )
  variables = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(tensors[n]) for n in names])
  return config, graphdef, variables, step, metrics
