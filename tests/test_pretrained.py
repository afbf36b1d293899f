"""Models by name: the packaged registry's lookups, its checks, and the commands' defaults (on a
registry of a tiny model written into a temporary weights folder), and the shipped model
itself where the package holds one."""

import hashlib
import json

import numpy as np
import pytest

from panojax import inference, io, pretrained


@pytest.fixture
def registry(tmp_path, monkeypatch):
  """A weights folder holding a tiny coarse model as the default named model "tiny-test"."""
  from tests.test_demo import tiny_model_file

  weights = tmp_path / "weights"
  weights.mkdir()
  file = tiny_model_file(weights / "tiny-test.safetensors", mode="coarse")
  sha = hashlib.sha256(file.read_bytes()).hexdigest()
  (weights / "models.json").write_text(
    json.dumps(
      {
        "default": "tiny-test",
        "models": {
          "tiny-test": {"file": file.name, "sha256": sha, "summary": "a tiny untrained model"}
        },
      }
    )
  )
  monkeypatch.setattr(pretrained, "_weights", lambda: weights)
  models, default = pretrained._registry()
  monkeypatch.setattr(pretrained, "MODELS", models)
  monkeypatch.setattr(pretrained, "DEFAULT", default)
  monkeypatch.chdir(tmp_path)
  return weights


def test_a_name_loads_its_packaged_file(registry):
  predictor = inference.load_predictor("tiny-test")
  assert predictor.config.model.mode == "coarse"
  depth = predictor(np.full((64, 128, 3), 0.5, np.float32))
  assert depth.shape == (64, 128) and np.all(np.isfinite(depth))


def test_an_unknown_name_is_refused_with_the_known_ones(registry):
  with pytest.raises(ValueError, match=r"'panodepth-nope': not a named model \(known: tiny-test\)"):
    inference.load_predictor("panodepth-nope")
  (registry.parent / "myrun").mkdir()  # a folder of that name is a path, not a name
  assert not pretrained.is_name("myrun") and pretrained.is_name("tiny-test")
  assert not pretrained.is_name("runs/x") and not pretrained.is_name("model.safetensors")


def test_a_file_that_is_not_the_registered_one_is_refused(registry):
  pretrained._sha256.cache_clear()
  file = registry / "tiny-test.safetensors"
  file.write_bytes(file.read_bytes() + b" ")
  with pytest.raises(ValueError, match="not the registered file"):
    pretrained.path("tiny-test")
  pretrained._sha256.cache_clear()


@pytest.mark.slow  # the default run's 10 minutes from an empty cache
def test_the_commands_use_the_default_name_and_list_the_names(registry, tmp_path, capsys):
  from panojax.cli import predict, render

  assert predict.main(["--list-models"]) == 0
  assert "tiny-test (default): a tiny untrained model" in capsys.readouterr().out
  io.write_image(tmp_path / "pano.png", np.full((64, 128, 3), 120, np.uint8))
  assert predict.main(["pano.png", "--out", "out", "--no-progress"]) == 0
  assert "the named model tiny-test" in capsys.readouterr().out
  assert (tmp_path / "out" / "pano_depth.npy").is_file()
  argv = ["pano.png", "--translation", "0", "0.1", "0", "--out", "up.png"]
  assert render.main(argv) == 0
  assert (tmp_path / "up.png").is_file()


def test_without_a_registry_the_commands_ask_for_a_checkpoint(monkeypatch, tmp_path, capsys):
  from panojax.cli import predict

  monkeypatch.setattr(pretrained, "MODELS", {})
  monkeypatch.setattr(pretrained, "DEFAULT", None)
  io.write_image(tmp_path / "pano.png", np.full((64, 128, 3), 120, np.uint8))
  assert predict.main([str(tmp_path / "pano.png"), "--out", str(tmp_path / "o")]) == 1
  assert "no named model ships with this install: give --checkpoint" in capsys.readouterr().err


def test_the_shipped_model_is_registered_and_is_its_file():
  assert pretrained.DEFAULT == "panodepth-synthetic" and "panodepth-synthetic" in pretrained.MODELS
  file = pretrained.path("panodepth-synthetic")  # raises where the sha256 differs
  model = pretrained.MODELS["panodepth-synthetic"]
  assert hashlib.sha256(file.read_bytes()).hexdigest() == model.sha256
  assert file.stat().st_size < 15 * 2**20


@pytest.mark.slow  # compiles the shipped two-stage model at 128x256
def test_the_shipped_model_beats_the_constant_predictor_on_test_scenes():
  from panojax.configs import panodepth_synthetic
  from panojax.data import sources
  from panojax.training import evaluation

  predictor = inference.load_predictor("panodepth-synthetic")
  config = panodepth_synthetic.get_config()  # the recipe it was trained by
  assert json.loads(predictor.config.model.to_json()) == json.loads(config.model.to_json())
  assert predictor.config.data.world == "varied"
  assert predictor.step > config.train.coarse_only_steps  # trained end to end, not a stub
  config.data.num_test = 4  # the first of the card's test scenes
  test = sources.make_source(config.data, "test")
  value = evaluation.constant_prediction(sources.make_source(config.data, "train"), num=16)
  ours = evaluation.predictor_metrics(predictor, test, config.eval, batch_size=4)
  constant = evaluation.constant_metrics(test, value, config.eval)
  for protocol in ("median", "metric"):
    assert ours[f"{protocol}/abs_rel"] < 0.5 * constant[f"{protocol}/abs_rel"], protocol
