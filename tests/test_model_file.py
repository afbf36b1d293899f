"""Hostile model files: each is refused in one line naming the file and the problem, with
memory bounded by the file's size whatever it declares."""

import json
import subprocess
import sys

EXPECTED = {
  "aliased": "do not match the model",
  "overlapping": "invalid offset",
  "huge_header": "a header of 1099511627776 bytes in a file of 10",
  "sparse_4gib": "file not fully covered",
  "infinity": "Infinity is not JSON",
  "nested": "nested too deeply",
  "float_shape": "invalid type: floating point",
  "duplicate_name": "a repeated key",
  "utf16_header": "not UTF-8",
  "nan_weights": "non-finite values",
  "huge_height": "asks for height 16384, above the limit of 2048",
  "many_planes": "asks for planes 4096, above the limit of 256",
}


def test_hostile_model_files_are_refused_by_name_in_bounded_memory(tmp_path):
  script = "tests/hostile_model_files.py"
  subprocess.run([sys.executable, script, "write", str(tmp_path)], check=True, timeout=300)
  out = subprocess.run(
    [sys.executable, script, "load", str(tmp_path)], capture_output=True, text=True, timeout=300
  )
  assert out.returncode == 0, out.stderr[-3000:]
  res = json.loads(out.stdout.strip().splitlines()[-1])
  assert set(res["errors"]) == set(EXPECTED)
  for name, expected in EXPECTED.items():
    kind, message = res["errors"][name]
    assert kind == "ModelFileError", (name, kind, message)  # what the commands print in a line
    assert message.startswith(str(tmp_path / f"{name}.safetensors")), message
    assert expected in message and "\n" not in message, (name, message)
  # Nothing read beyond each header and the arrays checked: far below the largest file
  # (8 MiB of aliased data, a sparse 4 GiB one).
  assert res["sizes"]["sparse_4gib"] == 4 << 30
  assert res["peak_above_base_mib"] < 2 * 8, res["peak_above_base_mib"]
