"""The ablation suite: every row's config builds and trains a step, the runner resumes over
rows and seeds, the intervals match independent references, and the report is rebuilt from
the results alone, byte for byte."""

import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from experiments import ablations, runner, stats, suites
from panojax.configs import models
from panojax.data import sources
from panojax.models import panodepth
from panojax.training import checks
from panojax.training import state as state_lib
from panojax.training import step as step_lib


def tiny_row(row, steps=2):
  """The row's config with tiny networks (its planes, warp, mode and views kept)."""
  c = ablations.row_config(row)
  t = models.tiny(c.model.mode)
  c.model.coarse = t.coarse
  for k in ("width", "blocks", "feature_channels", "spp_scales", "volume_channels", "hourglasses"):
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
  np.testing.assert_allclose(
    np.asarray(c.data.views).reshape(-1, 3), np.asarray(c.model.views).reshape(-1, 3)
  )
  assert c.data.with_views == (c.model.mode == "stereo")
  checks.check_config(c)


def test_rows_of_a_table_share_budget_data_and_seed():
  for name, suite in suites.SUITES.items():
    cs = [ablations.row_config(r) for r in suite["rows"]]
    # the long and joint runs' starting points
    starts = {r for c in cs for r in (c.get("ablation_from") or "").split(",")} - {""}
    cs = [c for r, c in zip(suite["rows"], cs, strict=True) if r not in starts]
    for key in (
      "train.num_steps",
      "train.batch_size",
      "seed",
      "data.num_train",
      "data.num_val",
      "data.num_test",
      "data.height",
      "data.seed",
    ):
      vals = {eval(f"c.{key}", {"c": c}) for c in cs}  # noqa: S307 - fixed field names
      assert len(vals) == 1, (name, key, vals)
    for better, worse in suite["claims"]:
      for side in (better, worse):
        row, _, head = side.partition("@")
        assert row in suite["rows"] and head in ("", "coarse"), (name, side)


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


def fake_result(row, seed, abs_rel, n=8, noise=0.0, coarse=None, steal=None):
  rng = np.random.default_rng([seed, len(row)])
  base = abs_rel + noise * rng.standard_normal() + 0.01 * np.linspace(-1, 1, n)
  names = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
  per_image = {
    f"{p}/{k}": list(base * (1 + i / 10)) for p in ("metric", "median") for i, k in enumerate(names)
  }
  if coarse is not None:
    per_image |= {
      f"coarse/{p}/{k}": list((base - abs_rel + coarse) * (1 + i / 10))
      for p in ("metric", "median")
      for i, k in enumerate(names)
    }
  return {
    "row": row,
    "seed": seed,
    "steps": 10,
    "params": 12345,
    "train_seconds": 60.0,
    "eval_seconds": 5.0,
    "per_image": per_image,
    "pair_median": {"abs_rel": list(base[::2] * 1.1)},
    "machine": {
      "cpu": "test CPU",
      "cores": 2,
      "python": "3.12",
      "jax": "0.0",
      "jaxlib": "0.0",
      "flax": "0.0",
    },
    "curve": {"train": [[s, 1.0 / s, s * 0.5] for s in (1, 5, 10)], "val": []},
    "cpu_steal": steal,
  }


def write_fake(results, row, seed, abs_rel, **kw):
  path = runner.result_path(results, row, seed)
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(fake_result(row, seed, abs_rel, **kw)))


def test_paired_t_matches_scipy_and_holm_matches_the_definition():
  from scipy import stats as scipy_stats

  d = np.array([-0.012, -0.004, -0.009, 0.001, -0.007])
  mean, low, high, p = stats.paired_t(d)
  ref = scipy_stats.ttest_1samp(d, 0.0)
  ci = ref.confidence_interval(0.95)
  np.testing.assert_allclose(
    [mean, low, high, p], [d.mean(), ci.low, ci.high, ref.pvalue], rtol=1e-10
  )
  np.testing.assert_allclose(
    stats.holm([0.01, 0.04, 0.03, np.nan, 0.2]), [0.04, 0.09, 0.09, np.nan, 0.2]
  )  # 4 tests: 4p, 3p, 2p, p
  np.testing.assert_allclose(stats.holm([0.01, 0.04], num_tests=3), [0.03, 0.08])  # 1 to come
  assert stats.verdict(-0.01, 0.01) == "holds" and stats.verdict(0.01, 0.01) == "fails"
  assert stats.verdict(-0.01, 0.2) == "inconclusive"


def test_the_least_detectable_difference_is_holms_first_step_by_hand():
  from scipy import stats as scipy_stats

  # 3 seeds, 30 claims: t at 1 - 0.05 / 60 with 2 degrees of freedom, about 24.5.
  sd = 0.01
  want = scipy_stats.t.ppf(1 - 0.05 / 60, 2) * sd / np.sqrt(3)
  np.testing.assert_allclose(stats.detectable_difference(sd, 3, 30), want, rtol=1e-12)
  assert 24.4 < want / sd * np.sqrt(3) < 24.5
  n = stats.seeds_needed(sd, 0.03, 30)
  assert stats.detectable_difference(sd, n, 30) < 0.03 <= stats.detectable_difference(sd, n - 1, 30)
  for seeds in (1, 2, 3, 5, 8):  # a t-test passing at Holm's first step passes at that Δ
    if seeds > 1:
      d = np.array([-1.0, 1.0] * 4)[:seeds]
      d = d / d.std(ddof=1) * sd - stats.detectable_difference(sd, seeds, 30) * 1.001
      assert stats.paired_t(d)[3] < 0.05 / 30


def test_a_second_family_is_holm_adjusted_on_its_own(tmp_path):
  from experiments import claims, report

  res = tmp_path / "results"
  for seed in ablations.STEREO_SEEDS:
    write_fake(res, "stereo_base", seed, 0.10, noise=0.002)
    write_fake(res, "swl_1level", seed, 0.15, noise=0.002)
    write_fake(res, "gtdibr_3_b24", seed, 0.10, noise=0.002)
    write_fake(res, "gtdibr_1_b24", seed, 0.15, noise=0.002)
  judged = {
    (c["better"], c["worse"]): c
    for c in claims.judge_claims(suites.SUITES, report.load_results(res))
  }
  first, second = judged["stereo_base", "swl_1level"], judged["gtdibr_3_b24", "gtdibr_1_b24"]
  planned = lambda f: {
    c for s in suites.SUITES.values() if s.get("family", 1) == f for c in s["claims"]
  }
  n1, n2 = len(planned(1)), len(planned(2))
  assert (first["family"], first["planned"], second["family"], second["planned"]) == (1, n1, 2, n2)
  assert n1 == 30  # the planned family stays as planned
  np.testing.assert_allclose(first["p_holm"], n1 * first["p"])
  np.testing.assert_allclose(second["p_holm"], n2 * second["p"])
  text = (tmp_path / "docs").mkdir() or report.write_report(
    res, suites.SUITES, ablations.ROWS, out=tmp_path / "docs"
  )
  assert "## Claims, family 2" in text.read_text()


def test_two_level_bootstrap_matches_a_numpy_reference():
  rng = np.random.default_rng(3)
  diff = rng.normal(-0.01, 0.02, (4, 6))
  low, high = stats.two_level_bootstrap(diff, num=500, seed=11)
  draw = np.random.default_rng(11)
  seeds, images = draw.integers(0, 4, (500, 4)), draw.integers(0, 6, (500, 6))
  means = [np.mean([diff[s, i] for s in seeds[b] for i in images[b]]) for b in range(500)]
  np.testing.assert_allclose([low, high], np.quantile(means, [0.025, 0.975]), rtol=1e-12)
  assert low < diff.mean() < high


def test_an_equal_wall_time_row_takes_its_steps_from_a_pair_timed_together(tmp_path):
  c = ablations.row_config("joint_coarse_time")
  assert c.ablation_wall_time_of == "joint_panodepth" and c.ablation_from == "long_pretrain"
  assert ablations.row_config("joint_panodepth").ablation_from == "long_pretrain,joint_stereo_pre"
  for row, steps, seconds in (("joint_panodepth", 500, 400.0), ("joint_coarse", 500, 80.0)):
    write_fake(tmp_path, row, 0, 0.1)
    rec = json.loads(runner.result_path(tmp_path, row, 0).read_text())
    rec |= {"steps": steps, "piece": runner.PIECE}
    rec["curve"]["train"] = [[250, 0.5, seconds / 2], [500, 0.4, seconds]]
    runner.result_path(tmp_path, row, 0).write_text(json.dumps(rec))
  steps = runner.wall_time_steps("joint_coarse_time", 0, "joint_panodepth", tmp_path)
  assert steps == 2500  # 400 s at 0.16 s per CoordNet step
  cfg = ablations.with_steps(c, steps)
  assert (cfg.train.num_steps, cfg.optim.decay_every, cfg.eval.every) == (2500, 1250, 2500)
  rec["piece"] = "an earlier piece"
  runner.result_path(tmp_path, "joint_coarse", 0).write_text(json.dumps(rec))
  with pytest.raises(
    ValueError, match="timed in the same run of the suite; remove .*joint_coarse/seed0.json "
  ):
    runner.wall_time_steps("joint_coarse_time", 0, "joint_panodepth", tmp_path)


def test_steal_share_is_the_stolen_part_of_the_cpu_ticks():
  assert runner.steal_share((10, 1000), (60, 1500)) == 0.1
  assert runner.steal_share(None, (60, 1500)) is None
  assert runner.steal_share((10, 1000), (10, 1000)) is None
  ticks = runner.cpu_ticks()  # None where there is no /proc/stat
  assert ticks is None or 0 <= ticks[0] <= ticks[1]


def test_runner_resumes_seed_major_and_never_reruns(tmp_path):
  suite = suites.SUITES["swl"]
  write_fake(tmp_path, "stereo_base", 0, 0.1)  # a result left by an earlier piece
  ran = []

  def fake_run(row, seed):  # the training: the slow test below
    ran.append((row, seed))
    write_fake(tmp_path, row, seed, 0.2)
    return json.loads(runner.result_path(tmp_path, row, seed).read_text())

  kw = dict(run=fake_run, log=lambda s: None)
  assert runner.run_suite("swl", suite, None, tmp_path / "wd", tmp_path, max_runs=3, **kw) == 3
  assert ran == [("disparity_1level", 0), ("swl_1level", 0), ("disparity_1level", 1)]
  n = runner.run_suite("swl", suite, None, tmp_path / "wd", tmp_path, **kw)
  assert n == 3 * len(suite["seeds"]) - 4 and len(set(ran)) == len(ran)
  ran.clear()
  assert runner.run_suite("swl", suite, None, tmp_path / "wd", tmp_path, **kw) == 0
  assert ran == []


def report(tmp_path):
  subprocess.run(
    [
      sys.executable,
      "bin/report.py",
      "--results",
      str(tmp_path / "results"),
      "--out",
      str(tmp_path / "docs"),
    ],
    capture_output=True,
    text=True,
    check=True,
  )
  return (tmp_path / "docs" / "REPORT.md").read_text()


def test_report_judges_by_interval_and_is_rebuilt_byte_for_byte(tmp_path):
  res = tmp_path / "results"
  for seed in ablations.STEREO_SEEDS:
    write_fake(res, "stereo_base", seed, 0.10, noise=0.002, steal=0.05 * seed)
    write_fake(res, "swl_1level", seed, 0.15, noise=0.002)  # clearly worse: holds
    write_fake(res, "disparity_1level", seed, 0.13, noise=0.002)  # better than swl: fails
  for seed in ablations.STAGES_SEEDS:
    write_fake(res, "panodepth", seed, 0.180, noise=0.03, coarse=0.17)
    write_fake(res, "coarse_only", seed, 0.181, noise=0.03)  # within the noise
  first = report(tmp_path)
  assert report(tmp_path) == first  # the same bytes again
  claims = {
    line.split("|")[2].strip(): line for line in first.splitlines() if line.startswith("| [")
  }
  assert "**holds**" in claims["`stereo_base` < `swl_1level`"]
  assert "**fails**" in claims["`swl_1level` < `disparity_1level`"]
  assert "**inconclusive**" in claims["`panodepth` < `coarse_only`"]
  assert "| 5 |" in claims["`stereo_base` < `swl_1level`"]
  assert "| 3 | -0.05" in claims["`panodepth@coarse` < `coarse_only`"]  # the coarse head
  assert "The same rows' coarse depth, metric protocol" in first
  # Each pipeline against its own coarse depth: final - coarse is +0.01 on every image.
  assert (
    "| `panodepth` | PanoDepth: CoordNet -> DIBR (3 views) -> two-level SWL stereo | 10 | 3 |"
    in first
  )
  assert "| +0.0100 | [+0.0100, +0.0100] |" in first
  assert "(mean Δ from +0.0100 to +0.0100): `panodepth` worse than it after Holm" in first
  assert "`panodepth` < `coarse_refine` (stages)" in first  # one row missing: not judged
  assert (
    "| `stereo_base` | two-level SWL (linear), D1=24, D2=12, inverse depth, V ±0.24 m | 12k | 5 | 0.10"
    in first
  )
  assert "0.1264" in first and "CoordNet with Refinement" in first  # the paper's numbers
  assert "## directions\n\n**Claim 4" in first and "Not run yet." in first
  assert "- 21 row/seeds: test CPU, 2 cores" in first
  assert "host took 0–20% of the CPU time while 5 of them trained (steal" in first
  # The figures, by matplotlib: each judged suite's loss curves over seeds.
  from panojax import io

  for suite in ("swl", "stages"):
    figure = io.read_image(tmp_path / "docs" / f"{suite}_loss.png")
    assert figure.shape == (440, 770, 3) and figure.std() > 0.05, suite


@pytest.mark.slow
def test_run_row_trains_evaluates_and_records_a_row(tmp_path):
  rec = runner.run_row(
    "swl_1level", 7, tiny_row("swl_1level"), tmp_path / "wd", tmp_path / "results", progress=False
  )
  saved = json.loads(runner.result_path(tmp_path / "results", "swl_1level", 7).read_text())
  assert saved == json.loads(json.dumps(rec))
  assert rec["seed"] == 7 and rec["steps"] == 2 and rec["params"] > 0
  assert len(rec["per_image"]["metric/abs_rel"]) == 2 == 2 * len(rec["pair_median"]["abs_rel"])
  assert np.isfinite(rec["per_image"]["median/rmse"]).all()
  assert [p[0] for p in rec["curve"]["train"]] == [1, 2]
  assert rec["cpu_steal"] is None or 0 <= rec["cpu_steal"] <= 1
  assert (
    json.loads((tmp_path / "wd" / "rows" / "swl_1level" / "seed7" / "config.json").read_text())[
      "seed"
    ]
    == 7
  )


def test_report_refuses_a_missing_results_folder(tmp_path):
  r = subprocess.run(
    [sys.executable, "bin/report.py", "--results", str(tmp_path / "none")],
    capture_output=True,
    text=True,
  )
  assert r.returncode == 1 and "no results folder" in r.stderr
