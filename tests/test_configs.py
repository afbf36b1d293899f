"""Every shipped config (and variant) builds its model; the data fields are consistent."""

import importlib
import json
import subprocess
import sys

import numpy as np
import pytest
from flax import nnx

from panojax import configs
from panojax.models import panodepth
from panojax.training import checks

CONFIGS = [
  ("quickstart", None),
  ("quickstart", "sweep"),
  ("quickstart", "coarse_only"),
  ("tiny", None),
  ("tiny", "stereo"),
  ("panodepth_3d60", None),
  ("panodepth_stanford2d3d", None),
  ("panodepth_matterport3d", None),
  ("stereo_3d60", None),
  ("stereo_3d60", "one_level"),
  ("stereo_3d60", "disparity"),
  ("panodepth_synthetic", None),
]


@pytest.mark.parametrize("name,arg", CONFIGS)
def test_config_builds(name, arg):
  c = importlib.import_module(f"panojax.configs.{name}").get_config(arg)
  model = nnx.eval_shape(lambda: panodepth.PanoDepth.from_config(c.model, rngs=nnx.Rngs(0)))
  assert panodepth.num_params(model) > 0
  np.testing.assert_allclose(
    np.asarray(c.data.views, np.float32).reshape(-1, 3),
    np.asarray(c.model.views, np.float32).reshape(-1, 3),
  )
  checks.check_config(c)
  assert c.train.num_steps > 0


def test_every_packaged_config_is_listed_and_loads_by_name_or_path():
  assert sorted({name for name, _ in CONFIGS}) == configs.names()
  assert configs.load("tiny:stereo").to_dict() == configs.load("configs/tiny.py:stereo").to_dict()
  with pytest.raises(FileNotFoundError, match=r"no packaged config 'tinny' \(choose from"):
    configs.load("tinny")
  assert configs.stem("configs/tiny.py:stereo") == configs.stem("tiny") == "tiny"


def test_unknown_variant_is_refused():
  with pytest.raises(ValueError, match="unknown variant"):
    importlib.import_module("panojax.configs.quickstart").get_config("bogus")


def test_load_and_override_parse_fields_as_their_types():
  c = configs.load("configs/quickstart.py:coarse_only")
  assert c.model.mode == "coarse"
  for name, text, want in (
    ("train.num_steps", "200", 200),
    ("optim.lr_stereo", "1e-3", 1e-3),
    ("data.augment.flip", "false", False),
    ("data.name", "3d60", "3d60"),
    ("model.stereo.planes", "(16, 8)", (16, 8)),
    ("model.views", "[[0, 0.3, 0]]", ([0, 0.3, 0],)),
    ("eval.max_batches", "3", 3),
  ):
    configs.override(c, name, text)
    node = c
    for key in name.split("."):
      node = node[key]
    assert node == want, (name, node)
  np.testing.assert_allclose(np.asarray(c.data.views), [[0, 0.3, 0]])  # a shared reference
  for name, text, match in (
    ("train.num_stpes", "1", "no such field"),
    ("trian.num_steps", "1", "no field 'trian'"),
    ("train.num_steps", "2.5", "expected an integer"),
    ("data.augment.flip", "maybe", "expected true or false"),
  ):
    with pytest.raises(ValueError, match=match):
      configs.override(c, name, text)
  with pytest.raises(FileNotFoundError, match="no config file"):
    configs.load("configs/nope.py")


def test_train_cli_refuses_a_bad_field_before_training(tmp_path):
  res = subprocess.run(
    [
      sys.executable,
      "bin/train.py",
      "--config",
      "configs/tiny.py",
      "--workdir",
      str(tmp_path / "run"),
      "--config.train.num_stpes=3",
    ],
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert res.returncode == 2 and "no such field" in res.stderr, res.stderr[-2000:]
  assert not (tmp_path / "run").exists()


def test_overrides_take_both_config_flags_forms_and_print_config_shows_them():
  pairs, rest = configs.split_overrides(
    ["--config.train.num_steps=7", "--workdir", "w", "--config.optim.lr_stereo", "5e-4", "-x"]
  )
  assert pairs == [("train.num_steps", "7"), ("optim.lr_stereo", "5e-4")]
  assert rest == ["--workdir", "w", "-x"]
  with pytest.raises(ValueError, match="no value"):
    configs.split_overrides(["--config.seed"])
  res = subprocess.run(
    [
      sys.executable,
      "bin/train.py",
      "--config",
      "configs/tiny.py",
      "--print-config",
      "--config.train.num_steps",
      "7",
      "--config.seed=3",
    ],
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert res.returncode == 0, res.stderr[-2000:]
  printed = json.loads(res.stdout)
  assert printed["train"]["num_steps"] == 7 and printed["seed"] == 3
