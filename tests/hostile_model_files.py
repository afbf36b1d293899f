"""Run as a script. `write DIR`: a valid tiny model file and hostile variants of it in DIR.
`load DIR`: loads each through `inference.load_predictor` and prints one JSON line: each case's
error (type and message), the files' sizes, and the peak RSS above the process's baseline
(after its imports and one valid load), in MiB."""

import json
import os
import pathlib
import resource
import struct
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from panojax import inference, model_file  # noqa: E402
from panojax.configs import tiny  # noqa: E402
from panojax.models import panodepth  # noqa: E402


def peak_mib():
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def raw_file(path, header: bytes, data: bytes, size=None):
  with open(path, "wb") as f:
    f.write(struct.pack("<Q", len(header)) + header + data)
    if size is not None:
      f.truncate(size)  # sparse: the disk holds none of it


def write(root):
  c = tiny.get_config()
  model = panodepth.PanoDepth.from_config(c.model, rngs=nnx.Rngs(0))
  good = model_file.write(root / "good.safetensors", c, nnx.state(model), step=1)
  tensors, meta = model_file.read_safetensors(good)
  header, _ = model_file.read_header(good)
  raw = good.read_bytes()
  (n,) = struct.unpack("<Q", raw[:8])
  body = raw[8 + n :]
  names = sorted(header)
  cases = {}

  def case(name, write):
    path = root / f"{name}.safetensors"
    write(path)
    cases[name] = path

  meta_json = {"__metadata__": meta}
  # 256 entries over the same 8 MiB: each would be a copy of all of it.
  alias = {
    f"w{i}": {"dtype": "F32", "shape": [2 << 20], "data_offsets": [0, 8 << 20]} for i in range(256)
  }
  case("aliased", lambda p: raw_file(p, json.dumps(alias | meta_json).encode(), bytes(8 << 20)))
  overlapping = {
    k: dict(v, data_offsets=[0, v["data_offsets"][1] - v["data_offsets"][0]])
    for k, v in header.items()
  }
  case("overlapping", lambda p: raw_file(p, json.dumps(overlapping | meta_json).encode(), body))
  case("huge_header", lambda p: p.write_bytes(struct.pack("<Q", 1 << 40) + b"{}"))
  case("sparse_4gib", lambda p: raw_file(p, raw[8 : 8 + n], body, size=4 << 30))
  inf = json.dumps(header | meta_json).replace(
    '"data_offsets": [0, ', '"data_offsets": [Infinity, ', 1
  )
  case("infinity", lambda p: raw_file(p, inf.encode(), body))
  case("nested", lambda p: raw_file(p, b"[" * 100_000 + b"]" * 100_000, b""))
  floaty = dict(header)
  floaty[names[0]] = dict(
    floaty[names[0]], shape=[float(d) + 0.9 for d in floaty[names[0]]["shape"]]
  )
  case("float_shape", lambda p: raw_file(p, json.dumps(floaty | meta_json).encode(), body))
  dup = (
    json.dumps(header | meta_json)[:-1]
    + ', "'
    + names[0]
    + '": '
    + json.dumps(header[names[0]])
    + "}"
  )
  case("duplicate_name", lambda p: raw_file(p, dup.encode(), body))
  case("utf16_header", lambda p: raw_file(p, json.dumps(header | meta_json).encode("utf-16"), body))
  nan = dict(tensors)
  nan[names[0]] = np.full_like(nan[names[0]], np.nan)
  case("nan_weights", lambda p: model_file.write_safetensors(p, nan, meta))
  big = json.loads(meta["config"])
  big["data"]["height"] = 16384
  case(
    "huge_height",
    lambda p: model_file.write_safetensors(p, tensors, meta | {"config": json.dumps(big)}),
  )
  planes = json.loads(meta["config"])
  planes["model"]["stereo"]["planes"] = [4096, 8]
  case(
    "many_planes",
    lambda p: model_file.write_safetensors(p, tensors, meta | {"config": json.dumps(planes)}),
  )


def load(root):
  inference.load_predictor(root / "good.safetensors")
  cases = {p.stem: p for p in sorted(root.glob("*.safetensors")) if p.stem != "good"}
  base = peak_mib()
  out = {}
  for name, path in cases.items():
    try:
      inference.load_predictor(path)
      out[name] = None
    except Exception as e:  # noqa: BLE001 - reported to the test
      out[name] = [type(e).__name__, str(e)]
  sizes = {name: path.stat().st_size for name, path in cases.items()}
  print(json.dumps({"errors": out, "peak_above_base_mib": peak_mib() - base, "sizes": sizes}))


if __name__ == "__main__":
  {"write": write, "load": load}[sys.argv[1]](pathlib.Path(sys.argv[2]))
