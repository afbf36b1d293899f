"""The ablation suite: every row's config builds and trains a step, the runner skips finished
rows and runs the others for real, and the report has the tables and verdicts."""

import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs import models
from experiments import ablations, runner
from panojax import io
from panojax.data import sources
from panojax.models import panodepth
from panojax.training import state as state_lib
from panojax.training import step as step_lib
from panojax.training import workdir as wd


def tiny_row(row, steps=2):
  """The row's config with tiny networks (its planes, warp, mode and views kept)."""
  c = ablations.row_config(row)
  t = models.tiny(c.model.mode)
  c.model.coarse = t.coarse
  for k in ("width", "blocks", "feature_channels", "spp_scales", "volume_channels",
            "hourglasses"):
    c.model.stereo[k] = t.stereo[k]
  c.data.num_train, c.data.num_val, c.data.num_test = 8, 2, 2
  c.train.batch_size, c.eval.batch_size = 2, 2
  c.train.num_steps = steps
  c.train.coarse_only_steps = min(c.train.coarse_only_steps, 1)
  c.train.log_every = c.train.checkpoint_every = c.eval.every = 1
  return c


@pytest.mark.parametrize("row", list(ablations.ROWS))
def test_every_row_builds(row):
  c = ablations.get_config(f"row={row}")
  assert c.ablation_row == row
  model = nnx.eval_shape(lambda: panodepth.PanoDepth.from_config(c.model, rngs=nnx.Rngs(0)))
  assert panodepth.num_params(model) > 0
  np.testing.assert_allclose(np.asarray(c.data.views).reshape(-1, 3),
                             np.asarray(c.model.views).reshape(-1, 3))
  assert c.data.with_views == (c.model.mode == "stereo")
  wd.check_config(c)


def test_rows_of_a_table_share_budget_data_and_seed():
  for name, suite in ablations.SUITES.items():
    cs = [ablations.row_config(r) for r in suite["rows"]]
    for key in ("train.num_steps", "train.batch_size", "seed", "data.num_train",
                "data.num_val", "data.num_test", "data.height", "data.seed"):
      vals = {eval(f"c.{key}", {"c": c}) for c in cs}   # noqa: S307 - fixed field names
      assert len(vals) == 1, (name, key, vals)
    for better, worse in suite["claims"]:
      assert better in suite["rows"] and worse in suite["rows"], (name, better, worse)


def test_unknown_row_is_refused():
  with pytest.raises(ValueError, match="unknown row"):
    ablations.get_config("row=bogus")
  with pytest.raises(ValueError, match="needs a row"):
    ablations.get_config(None)


def one_step(row):
  c = tiny_row(row)
  graphdef, state = state_lib.create_state(c)
  src = sources.make_source(c.data, "train")
  exs = [src[i] for i in range(2)]
  keys = ("rgb", "depth", "mask") + (("views",) if c.data.with_views else ())
  batch = {k: jnp.asarray(np.stack([e[k] for e in exs])) for k in keys}
  _, m = step_lib.make_train_step(graphdef, c)(state, batch)
  assert np.isfinite(float(m["loss"])) and int(m["skipped"]) == 0, (row, m)


@pytest.mark.slow
@pytest.mark.parametrize("row", list(ablations.ROWS))
def test_every_row_trains_one_step(row):
  one_step(row)


def fake_record(row, abs_rel):
  test = {f"{p}/{k}": abs_rel * (1 + i / 10) for p in ("metric", "median")
          for i, k in enumerate(runner.COLUMNS)}
  return {"row": row, "steps": 10, "params": 12345, "train_seconds": 60.0,
          "eval_seconds": 5.0, "test": {**test, "num_images": 64}}


def write_fake(workdir, row, abs_rel, with_curve=True):
  d = runner.row_dir(workdir, row)
  d.mkdir(parents=True)
  (d / "row.json").write_text(json.dumps(fake_record(row, abs_rel)))
  if with_curve:
    lines = [json.dumps({"kind": "train", "step": s, "loss": 1.0 / s}) for s in (1, 5, 10)]
    (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")


def test_runner_skips_finished_rows_and_runs_the_rest(tmp_path, monkeypatch):
  suite = ablations.SUITES["swl"]
  write_fake(tmp_path, "disparity_1level", 0.2)
  write_fake(tmp_path, "stereo_base", 0.1)
  trained = []

  def fake_run_row(row, config, workdir, **kw):      # the training itself: the slow test below
    trained.append(row)
    write_fake(workdir, row, 0.15)
    return runner.row_result(workdir, row)

  monkeypatch.setattr(runner, "run_row", fake_run_row)
  out = runner.run_suite("swl", suite, tiny_row, tmp_path, progress=False, log=lambda s: None)
  assert trained == ["swl_1level"]
  assert out["stereo_base"]["test"]["metric/abs_rel"] == pytest.approx(0.1)
  assert out["swl_1level"]["test"]["metric/abs_rel"] == pytest.approx(0.15)
  # A second invocation trains nothing.
  trained.clear()
  runner.run_suite("swl", suite, tiny_row, tmp_path, progress=False, log=lambda s: None)
  assert trained == []
  assert json.loads((tmp_path / "suites" / "swl.json").read_text())["rows"] == list(suite["rows"])


@pytest.mark.slow
def test_run_row_trains_evaluates_and_records_a_row(tmp_path):
  rec = runner.run_row("swl_1level", tiny_row("swl_1level"), tmp_path, progress=False)
  saved = json.loads((runner.row_dir(tmp_path, "swl_1level") / "row.json").read_text())
  assert saved == rec
  assert rec["steps"] == 2 and rec["test"]["num_images"] == 2 and rec["params"] > 0
  assert np.isfinite(rec["test"]["metric/abs_rel"]) and np.isfinite(rec["test"]["median/rmse"])


def test_report_tables_and_verdicts(tmp_path):
  write_fake(tmp_path, "coarse_only", 0.20)
  write_fake(tmp_path, "coarse_refine", 0.15)
  write_fake(tmp_path, "panodepth", 0.18)          # beats coarse_only, not coarse_refine
  write_fake(tmp_path, "disparity_1level", 0.3, with_curve=False)
  write_fake(tmp_path, "swl_1level", 0.2)
  write_fake(tmp_path, "stereo_base", 0.1)
  r = subprocess.run([sys.executable, "bin/report.py", str(tmp_path), "--out",
                      str(tmp_path / "docs")], capture_output=True, text=True, check=True)
  assert "REPORT.md" in r.stdout
  text = (tmp_path / "docs" / "REPORT.md").read_text()
  assert "| [stages](#stages) |" in text and "partly (1/2)" in text
  assert "| [swl](#swl) |" in text and "| yes |" in text
  cascade = next(line for line in text.splitlines() if line.startswith("| [cascade]"))
  assert cascade.endswith("| yes, 1 of 7 comparisons run |")   # 2 of its 6 rows exist
  assert "Rows not run, so their comparisons are not judged: `planes_1x16`" in text
  assert "directions" not in text                      # no rows at all: no section
  assert "0.1264" in text and "CoordNet with Refinement" in text    # the paper's numbers
  assert "`panodepth` < `coarse_only` (0.1800 vs 0.2000)" in text
  assert "`panodepth` ≥ `coarse_refine`" in text
  assert "| `coarse_refine` |" in text and "0.1500" in text and "12k" in text
  assert "median protocol" in text
  assert (tmp_path / "docs" / "stages_loss.png").is_file()
  img = io.read_image(tmp_path / "docs" / "swl_loss.png")
  assert img.ndim == 3 and img.std() > 0


def test_report_refuses_a_folder_without_rows(tmp_path):
  r = subprocess.run([sys.executable, "bin/report.py", str(tmp_path)], capture_output=True,
                     text=True)
  assert r.returncode == 1 and "no rows/ folder" in r.stderr


def test_runner_leaves_out_skipped_rows(tmp_path, monkeypatch):
  write_fake(tmp_path, "disparity_1level", 0.2)
  write_fake(tmp_path, "stereo_base", 0.1)
  monkeypatch.setattr(runner, "run_row", lambda *a, **k: pytest.fail("nothing to train"))
  out = runner.run_suite("swl", ablations.SUITES["swl"], tiny_row, tmp_path, progress=False,
                           log=lambda s: None, skip={"swl_1level"})
  assert set(out) == {"disparity_1level", "stereo_base"}
  checks = runner.check_claims(ablations.SUITES["swl"], out)
  assert checks == []          # both claims involve the skipped row
