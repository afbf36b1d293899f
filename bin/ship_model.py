#!/usr/bin/env python
"""Packs a trained run as the named model `panodepth-synthetic`: writes its model file into
panojax/weights/ with its sha256 in models.json, evaluates the packaged file, and regenerates
its card, docs/models.md, from the run's files and these evaluations.

  python bin/ship_model.py runs/panodepth_synthetic \\
      --replicate runs/panodepth_synthetic_seed1 --compare quickstart=runs/quickstart

Every split is the shipped config's (64 scenes each, at its 128x256): the varied world's test
scenes (in domain), the held-out transfer world, and the basic world's test scenes. The
shipped run is scored by `panojax-evaluate` (final and coarse depth, with the constant
predictor); --compare models (a workdir or model file, e.g. the quickstart's) through their
predictor, which resizes each panorama to its model and the depth back. --replicate: runs of
the same config with another `seed`, whose test Abs Rel gives the seed spread. The card also
states the wheel's size and what float16 storage would change. Nothing in it is typed by hand.
"""

import argparse
import hashlib
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from panojax import cpu_setup  # noqa: E402

cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (does nothing on GPU/TPU)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
NAME = "panodepth-synthetic"
LIMIT_MB = 15
SUMMARY = (
  "two-stage PanoDepth trained on panojax's varied synthetic rooms, 128x256; "
  "not a real-world metric depth model"
)
# (key, title, split, config.data overrides) of each split the card reports.
SPLITS = (
  ("test", "varied test (in domain)", "test", {}),
  ("transfer", "transfer (held-out world)", "transfer", {}),
  ("basic", "basic test", "test", {"world": "basic"}),
)


def training_seconds(workdir, coarse_only_steps):
  """(seconds, seconds of the CoordNet phase, last logged step) from the run's log: each
  logged interval's steps over its rate."""
  seconds, coarse, last = 0.0, 0.0, 0
  for line in (workdir / "metrics.jsonl").read_text().splitlines():
    rec = json.loads(line)
    if rec.get("kind") == "train" and rec.get("steps_per_s"):
      interval = (rec["step"] - last) / rec["steps_per_s"]
      seconds += interval
      coarse += interval if rec["step"] <= coarse_only_steps else 0.0
      last = rec["step"]
  return seconds, coarse, last


def recipe_changes(config):
  """`key=value` of each train/optim field where the run differs from the packaged config
  (but `train.init_from`, a path on the machine that ran it, which the card names in words)."""
  from panojax.configs import panodepth_synthetic

  recipe = panodepth_synthetic.get_config()
  return [
    f"{group}.{k}={v}"
    for group in ("train", "optim")
    for k, v in sorted(config[group].items())
    if k in recipe[group] and recipe[group][k] != v and (group, k) != ("train", "init_from")
  ]


def same_contents(a, b):
  """Whether two safetensors files hold the same header (tensors, offsets, metadata) and data.
  The writer orders the metadata's keys at random, so equal models can differ in bytes."""
  parts = []
  for path in (a, b):
    raw = pathlib.Path(path).read_bytes()
    n = int.from_bytes(raw[:8], "little")
    parts.append((json.loads(raw[8 : 8 + n]), raw[8 + n :]))
  return parts[0] == parts[1]


def cpu_name():
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("model name"):
        return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or platform.machine()


def wheel_mib():
  """The size of the wheel built from this checkout, with the model in it."""
  with tempfile.TemporaryDirectory() as dist:
    cmd = [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q", "-w", dist]
    subprocess.run(cmd, check=True, capture_output=True)
    (wheel,) = pathlib.Path(dist).glob("panojax-*.whl")
    return wheel.stat().st_size / 2**20


def split_config(config, overrides):
  c = config.copy_and_resolve_references()
  c.data.update(overrides)
  return c


def evaluate_run(workdir, step, evaluation):
  """{split: evaluate_workdir's record (final, coarse/, constant)} of the shipped run."""
  out = {}
  for key, _, split, overrides in SPLITS:
    out[key] = evaluation.evaluate_workdir(
      workdir,
      split=split,
      step=step,
      data_overrides=overrides or None,
      baseline="constant",
      out=workdir / "ship" / key,
      overwrite=True,
    )
    print(key, out[key]["table"], sep="\n")
  return out


def float16_difference(predictor, abs_rel32, config, inference, sources):
  """What storing the weights as float16 would change on the test split: the largest and the
  mean |depth difference| (m), and the median-protocol Abs Rel (abs_rel32: the float32
  predictor's, already measured) of each."""
  from panojax.training import evaluation

  rounded = jax.tree.map(
    lambda v: v.astype(jnp.float16).astype(v.dtype) if jnp.issubdtype(v.dtype, jnp.floating) else v,
    predictor.variables,
  )
  p16 = inference.Predictor(config, predictor.graphdef, rounded, predictor.step)
  source = sources.make_source(config.data, "test")
  images = np.stack([source[i]["rgb"] for i in range(len(source))])
  diff = np.abs(p16(images, batch_size=8) - predictor(images, batch_size=8))
  abs_rel16 = evaluation.predictor_metrics(p16, source, config.eval)["median/abs_rel"]
  return {
    "max_m": float(diff.max()),
    "mean_m": float(diff.mean()),
    "float32": abs_rel32,
    "float16": abs_rel16,
  }


def level1_evidence():
  """{row: [per-seed test Abs Rel]} of the ablation rows that chose the stereo's level 1: the
  long phase with the paper's full-range sweep and with the search around the coarse depth."""
  from experiments.claims import seed_means
  from experiments.report import load_results

  results = load_results(ROOT / "docs" / "ablations" / "results")
  return {
    row: list(seed_means(results.get(row, {}), "metric/abs_rel").values())
    for row in ("long_panodepth", "long_prior")
  }


def metric_cells(rec, prefix=""):
  return " | ".join(
    f"{rec[f'{prefix}{p}/{k}']:.4f}" for p in ("median", "metric") for k in ("abs_rel", "delta1")
  )


def card(c):
  """docs/models.md from the figures gathered in main()."""
  config, step, evals = c["config"], c["step"], c["evals"]
  around, sweep = c["level1"]["long_prior"], c["level1"]["long_panodepth"]
  t = config["train"]
  head = (
    "| depth | Abs Rel (median) | δ<1.25 (median) | Abs Rel (metric) | δ<1.25 (metric) |\n"
    "|---|---:|---:|---:|---:|"
  )
  prior, hours, machine = c["prior_steps"], c["seconds"] / 3600, f"{c['cpu']} ({c['cores']} cores)"
  if prior:  # the first steps' workdir is gone: this run continued from their model file
    rate = c["coarse_seconds"] / max(t["coarse_only_steps"], 1)
    start = (
      f"the first {prior} steps (CoordNet) ran in an earlier run whose workdir was lost; this "
      f"run continued from their model file with a fresh optimizer state for the other {step}, "
      f"as `{' '.join(c['changes'])}`"
    )
    time = (
      f"{hours + prior * rate / 3600:.1f} h of training on {machine}: "
      f"{hours:.1f} h for this run's {c['logged_steps']} logged steps, and the earlier {prior} "
      "at this run's CoordNet rate"
    )
  else:
    start = "one run, resumed from its own checkpoints between pieces"
    time = f"{hours:.1f} h of training for {c['logged_steps']} steps on {machine}"
  lines = [
    "# Models",
    "",
    f"## `{NAME}`",
    "",
    "```python",
    "from panojax import inference",
    f'predictor = inference.load_predictor("{NAME}")   # offline: the file ships in the package',
    'depth = predictor("pano.jpg")                                 # [H, W] metres',
    "```",
    "",
    "Two-stage PanoDepth (CoordNet, then DIBR views and the spherical stereo stage, whose "
    "level 1 searches around the coarse depth) trained on panojax's **varied synthetic world "
    "only**: procedural rooms ray cast exactly, never a real photograph. It is **not a "
    "real-world metric depth model**.",
    "",
    f"- file: `panojax/weights/{NAME}.safetensors`, {c['size_mb']:.1f} MiB (float32), "
    f"sha256 `{c['sha']}`; the wheel with it: {c['wheel_mb']:.1f} MiB",
    f"- input: {config['data']['height']}x{2 * config['data']['height']}; any 2:1 panorama is "
    "resized to it, and the depth back to the panorama's size",
    f"- network: a CoordNet of width {config['model']['coarse']['width']} (ASPP "
    f"{config['model']['coarse']['aspp_width']}) and the quickstart's stereo stage, "
    f"{c['weights'] / 1e6:.2f}M weights. Neither the resolution (the least a shipped model "
    "takes) nor these widths were swept against transfer at this budget: a wider or larger "
    "model may transfer better",
    f"- training: step {prior + step} of {prior + t['num_steps']} "
    f"({prior + t['coarse_only_steps']} CoordNet alone, "
    f"then both stages end to end), batch {t['batch_size']}, world `{config['data']['world']}` "
    "with a camera's imperfections in the augmentation (white balance, blur, noise, JPEG), "
    f"seed {config['seed']}; {start}",
    f"- time: {time}",
    "- retrain: `panojax-train --config panodepth_synthetic --workdir runs/panodepth_synthetic`"
    " (run it again to resume), then this card: `python bin/ship_model.py "
    "runs/panodepth_synthetic` (its options: the seed and comparison runs below)",
    "",
    'The stereo\'s level 1 searches around the coarse depth (`model.stereo.level1 = "prior"`) '
    "because that validated best: continued end to end for 3000 steps from a trained CoordNet "
    "in the ablations (64x128, docs/ablations/REPORT.md, `long`), it ended at test Abs Rel "
    f"{np.mean(around):.4f} against {np.mean(sweep):.4f} for the paper's full-range sweep "
    f"({len(around)} seeds).",
    "",
    f"### Accuracy ({evals['test']['num_images']} scenes per split, 0.1-10 m)",
    "",
    "`median` scales each prediction by median(gt) / median(pred) first; `metric` takes it as "
    "it is. The constant predictor answers the training set's mean depth everywhere.",
    "",
  ]
  for key, title, _, _ in SPLITS:
    rec = evals[key]
    lines += [f"**{title}**", "", head]
    lines += [f"| {NAME}, final | {metric_cells(rec)} |"]
    lines += [f"| {NAME}, its coarse depth | {metric_cells(rec, 'coarse/')} |"]
    for name, res in c["compare"].items():
      lines += [f"| {name} | {metric_cells(res[key])} |"]
    lines += [f"| constant | {metric_cells(rec['constant'])} |", ""]
  ratio = evals["transfer"]["median/abs_rel"] / evals["transfer"]["constant"]["median/abs_rel"]
  gain = max(
    abs(evals[k]["coarse/median/abs_rel"] - evals[k]["median/abs_rel"]) for k, *_ in SPLITS
  )
  stages = (
    "at this scale the stereo stage keeps the CoordNet's depth rather than improving it "
    "(docs/ablations/REPORT.md measures that over seeds)"
    if gain < 0.002
    else "the rows above say which is better on each"
  )
  lines += [
    f"On the transfer world its median-protocol Abs Rel is {ratio:.2f} of the constant "
    f"predictor's. The final depth and the coarse depth differ by at most {gain:.4f} Abs Rel "
    f"on any split: {stages}. Reproduce a row: `panojax-evaluate runs/panodepth_synthetic "
    "--split transfer --baseline constant` (`--split test`, and `--config.data.world=basic` "
    "for the basic world). The comparison rows come from their predictor "
    f"({', '.join(f'`{k}`: {v}' for k, v in c['compare_sources'].items()) or 'none given'}).",
    "",
  ]
  if c["seeds"]:
    vals = np.array([v for _, v in c["seeds"]])
    runs = ", ".join(f"seed {s}: {v:.4f}" for s, v in c["seeds"])
    lines += [
      "### Retraining",
      "",
      f"The same command with another `--config.seed` (the initial weights, the scene order "
      f"and the augmentation): varied-test Abs Rel (median) {runs}; spread (max - min) "
      f"{np.ptp(vals):.4f}, mean {vals.mean():.4f}. A retrained model should land within "
      "about that spread of the shipped one.",
      "",
    ]
  else:
    lines += [
      "### Retraining",
      "",
      "One seed so far, so the spread within which a retrained model lands is not measured: "
      "train the command above with `--config.seed=1`, then regenerate this card with "
      "`--replicate` that run.",
      "",
    ]
  f16 = c["float16"]
  lines += [
    "### Storage",
    "",
    "float32. Rounding the weights to float16 would change the test depth by "
    f"{f16['mean_m']:.4f} m on average ({f16['max_m']:.4f} m at most) and the median-protocol "
    f"Abs Rel from {f16['float32']:.4f} to {f16['float16']:.4f}; at "
    f"{c['size_mb']:.1f} MiB the file is well within the {LIMIT_MB} MB a packaged model may "
    "take, so it keeps float32.",
    "",
    "### Limits",
    "",
    "- Synthetic rooms only: box, L-shaped, two-room and corridor layouts with procedural "
    "furniture, textures and lights. Expect room layout and large objects on simple indoor "
    "panoramas, and errors on real clutter, materials, glass, mirrors and outdoor scenes.",
    "- An upright camera at 0.8-1.9 m, depth within 0.1-10 m; the scale is the synthetic "
    "world's, so metric depth on real photographs is not to be trusted (use the median "
    "protocol, or scale by a known distance).",
    f"- {config['data']['height']}x{2 * config['data']['height']}: thin structures and fine "
    "detail of a large panorama are lost in the resize.",
    "",
  ]
  return "\n".join(lines)


def main():
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("workdir")
  p.add_argument("--step", default="latest", help="latest (default), best, or a step number")
  p.add_argument("--replicate", nargs="*", default=[], help="runs of the config at other seeds")
  p.add_argument("--compare", nargs="*", default=[], help="NAME=PATH: other models' rows")
  p.add_argument(
    "--continues",
    help="the model file the run started from (its train.init_from, where that path has "
    "since been overwritten, e.g. by an earlier piece's commit): its steps count in the total",
  )
  args = p.parse_args()

  from panojax import inference, model_file
  from panojax import workdir as wd
  from panojax.data import sources
  from panojax.training import evaluation

  workdir = pathlib.Path(args.workdir)
  config, _, variables, step = inference.load_model(workdir, args.step)
  prior = int(model_file.read_header(args.continues)[1]["step"]) if args.continues else 0
  out = ROOT / "panojax" / "weights" / f"{NAME}.safetensors"
  record = wd.eval_record(workdir, step)
  fresh = out.with_suffix(".new.safetensors")
  model_file.write(fresh, config, variables, step=prior + step, metrics=record)
  if out.is_file() and same_contents(out, fresh):
    fresh.unlink()  # keep the committed bytes: git holds one version of an unchanged model
  else:
    fresh.replace(out)
  size_mb = out.stat().st_size / 2**20
  if size_mb > LIMIT_MB:
    raise SystemExit(f"{out}: {size_mb:.1f} MiB, above the {LIMIT_MB} MB a packaged model may take")
  sha = hashlib.sha256(out.read_bytes()).hexdigest()
  registry = {
    "default": NAME,
    "models": {NAME: {"file": out.name, "sha256": sha, "summary": SUMMARY}},
  }
  (out.parent / "models.json").write_text(json.dumps(registry, indent=2) + "\n")

  evals = evaluate_run(workdir, step, evaluation)
  shipped = inference.load_predictor(out)
  test_source = sources.make_source(config.data, "test")
  packaged = evaluation.predictor_metrics(shipped, test_source, config.eval)["median/abs_rel"]
  if abs(packaged - evals["test"]["median/abs_rel"]) > 1e-4:
    raise SystemExit(f"{out}: scores {packaged:.5f}, its run {evals['test']['median/abs_rel']:.5f}")
  compare, compare_sources = {}, {}
  for item in args.compare:
    name, _, path = item.partition("=")
    predictor = inference.load_predictor(path)
    compare_sources[name] = f"{path} at step {predictor.step}"
    compare[name] = {
      key: evaluation.predictor_metrics(
        predictor,
        sources.make_source(split_config(config, overrides).data, split),
        config.eval,
      )
      for key, _, split, overrides in SPLITS
    }
  seeds = [(config.seed, evals["test"]["median/abs_rel"])]
  for run in args.replicate:
    rec = evaluation.evaluate_workdir(
      run, split="test", out=pathlib.Path(run) / "ship", overwrite=True
    )
    seeds.append((wd.load_config(run).seed, rec["median/abs_rel"]))
  seconds, coarse_seconds, logged = training_seconds(workdir, config.train.coarse_only_steps)
  text = card(
    dict(
      config=config.to_dict(),
      step=step,
      evals=evals,
      size_mb=size_mb,
      weights=sum(int(np.size(v)) for v in jax.tree.leaves(variables)),
      sha=sha,
      wheel_mb=wheel_mib(),
      seconds=seconds,
      coarse_seconds=coarse_seconds,
      logged_steps=logged,
      prior_steps=prior,
      changes=recipe_changes(config.to_dict()),
      cpu=cpu_name(),
      cores=os.cpu_count(),
      compare=compare,
      compare_sources=compare_sources,
      seeds=seeds if args.replicate else [],
      float16=float16_difference(shipped, packaged, config, inference, sources),
      level1=level1_evidence(),
    )
  )
  (ROOT / "docs" / "models.md").write_text(text)
  print(f"wrote {out} ({size_mb:.1f} MiB, step {prior + step}), its models.json and docs/models.md")


if __name__ == "__main__":
  main()
