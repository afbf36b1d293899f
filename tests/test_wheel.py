"""The built wheel, installed as a user installs it (not editable), works outside a checkout.

The wheel goes into a fresh virtual environment; its dependencies come from this test's own
environment (a .pth file names its site-packages), so the test needs no download beyond the
build backend and checks panojax's packaging alone: the configs shipped as panojax.configs, the
console commands, and a model file read in a new process. Run from a folder outside the
checkout, so nothing resolves to the source tree.
"""

import pathlib
import subprocess
import sys
import sysconfig
import zipfile

import pytest

from tests.test_readme import fresh_copy


def run(cmd, cwd, timeout=900):
  res = subprocess.run(
    [str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout
  )
  assert res.returncode == 0, f"{cmd}\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}"
  return res.stdout


@pytest.mark.slow
def test_the_wheel_installs_and_its_commands_train_export_and_predict(tmp_path):
  source, dist = tmp_path / "source", tmp_path / "dist"
  fresh_copy(source)  # a clean clone's files: the build leaves nothing in the checkout
  run([sys.executable, "-m", "pip", "wheel", source, "--no-deps", "-q", "-w", dist], tmp_path)
  (wheel,) = dist.glob("panojax-*.whl")
  names = zipfile.ZipFile(wheel).namelist()
  for want in ("panojax/configs/tiny.py", "panojax/configs/__init__.py", "panojax/cli/train.py"):
    assert want in names, want
  assert not [n for n in names if n.startswith(("tests/", "configs/", "bin/", "experiments/"))]
  entry_points = next(n for n in names if n.endswith("entry_points.txt"))
  points = zipfile.ZipFile(wheel).read(entry_points).decode()
  for cmd in ("train", "evaluate", "predict", "render", "export", "check-data", "demo"):
    assert f"panojax-{cmd} = panojax.cli." in points, cmd

  venv = tmp_path / "venv"
  run([sys.executable, "-m", "venv", "--without-pip", venv], tmp_path)
  python, bin_dir = venv / "bin" / "python", venv / "bin"
  run(
    [sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", wheel], tmp_path
  )
  site = run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path)
  deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
  (pathlib.Path(site.strip()) / "_test_deps.pth").write_text("\n".join(deps) + "\n")

  where = run(
    [python, "-c", "import panojax.configs.tiny as t, panojax.cli; print(t.__file__)"], tmp_path
  )
  assert where.startswith(str(venv)), where  # the wheel's copy, not the checkout's
  assert "panojax-predict" in run([bin_dir / "panojax-predict", "--help"], tmp_path)
  run(
    [
      bin_dir / "panojax-train",
      "--config",
      "tiny",
      "--workdir",
      "run",
      "--config.train.num_steps",
      "2",
      "--no-progress",
    ],
    tmp_path,
  )
  assert (tmp_path / "run" / "summary.md").is_file()
  run([bin_dir / "panojax-export", "run", "--out", "model.safetensors"], tmp_path)
  load = (
    "import numpy as np; from panojax import inference; "
    "p = inference.load_predictor('model.safetensors'); "
    "print(p(np.zeros((64, 128, 3), np.uint8)).shape, p.step)"
  )
  assert run([python, "-c", load], tmp_path).split() == ["(64,", "128)", "2"]
  import numpy as np

  from panojax import io

  io.write_image(tmp_path / "pano.png", np.full((64, 128, 3), 0.5, np.float32))
  run(
    [
      bin_dir / "panojax-predict",
      "pano.png",
      "--checkpoint",
      "model.safetensors",
      "--out",
      "out",
      "--no-progress",
    ],
    tmp_path,
  )
  assert np.load(tmp_path / "out" / "pano_depth.npy").shape == (64, 128)

  # The shipped model, by name, from the wheel, with the network off.
  assert "panojax/weights/panodepth-synthetic.safetensors" in names
  assert "panojax/weights/models.json" in names
  assert wheel.stat().st_size < 16 * 2**20
  (pathlib.Path(site.strip()) / "_no_network.py").write_text(NO_NETWORK)
  (pathlib.Path(site.strip()) / "_no_network.pth").write_text("import _no_network\n")
  probe = "import socket; socket.create_connection(('127.0.0.1', 9))"
  res = subprocess.run([python, "-c", probe], cwd=tmp_path, capture_output=True, text=True)
  assert "the network is off in this test" in res.stderr
  said = run([bin_dir / "panojax-predict", "pano.png", "--out", "named", "--no-progress"], tmp_path)
  assert "the named model panodepth-synthetic" in said
  assert np.load(tmp_path / "named" / "pano_depth.npy").shape == (64, 128)
  load = (
    "from panojax import inference; p = inference.load_predictor('panodepth-synthetic'); "
    "print(p.config.model.mode, p.height)"
  )
  assert run([python, "-c", load], tmp_path).split() == ["two_stage", "128"]


NO_NETWORK = '''"""Imported by a .pth file at start-up: any connection attempt fails."""
import socket


def _refused(*args, **kwargs):
  raise OSError("the network is off in this test")


socket.socket.connect = socket.socket.connect_ex = _refused
socket.create_connection = _refused
'''
