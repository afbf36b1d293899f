#!/usr/bin/env python
"""Packs a trained run as the named model `panodepth-synthetic`: evaluates it on the test and
transfer splits (both protocols, with the constant predictor), writes the model file into
panojax/weights/ with its sha256 in models.json, and regenerates its card, docs/models.md,
from the run's files.

  python bin/ship_model.py runs/panodepth_synthetic [--step best]

The figures in the card are this script's evaluations and the run's own logs; nothing in it
is typed by hand.
"""

import argparse
import hashlib
import json
import pathlib
import platform
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from panojax import cpu_setup  # noqa: E402

cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (does nothing on GPU/TPU)

ROOT = pathlib.Path(__file__).resolve().parents[1]
NAME = "panodepth-synthetic"
LIMIT_MB = 15
SUMMARY = (
  "two-stage PanoDepth trained on panojax's varied synthetic rooms, 128x256; "
  "not a real-world metric depth model"
)


def training_seconds(workdir):
  """Training time from the run's log: each logged interval's steps over its rate."""
  seconds, last, steps = 0.0, 0, 0
  for line in (workdir / "metrics.jsonl").read_text().splitlines():
    rec = json.loads(line)
    if rec.get("kind") == "train" and rec.get("steps_per_s"):
      seconds += (rec["step"] - last) / rec["steps_per_s"]
      last = steps = rec["step"]
  return seconds, steps


def cpu_name():
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("model name"):
        return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or platform.machine()


def row(label, rec, prefix=""):
  keys = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1")
  out = []
  for protocol in ("metric", "median"):
    vals = " | ".join(f"{rec[f'{prefix}{protocol}/{k}']:.4f}" for k in keys)
    out.append(f"| {label} | {protocol} | {vals} |")
  return out


def card(config, step, seconds, logged_steps, evals, size_mb, sha):
  head = (
    "| depth | protocol | Abs Rel | Sq Rel | RMSE | RMSElog | δ<1.25 |\n"
    "|---|---|---:|---:|---:|---:|---:|"
  )
  lines = [
    "# Models",
    "",
    f"## `{NAME}`",
    "",
    "```python",
    "from panojax import inference",
    f'predictor = inference.load_predictor("{NAME}")   # offline: the file ships in the package',
    "```",
    "",
    "Two-stage PanoDepth (CoordNet, then DIBR views and the spherical stereo stage searching "
    "around the coarse depth) trained on panojax's **varied synthetic world only**: procedural "
    "rooms ray cast exactly, never a real photograph. It is **not a real-world metric depth "
    "model**: expect it to recover room layout and large objects on simple indoor panoramas, "
    "and to be wrong on real clutter, materials and lighting it never saw.",
    "",
    f"- file: `panojax/weights/{NAME}.safetensors`, {size_mb:.1f} MiB (float32), sha256 `{sha}`",
    f"- input: {config['data']['height']}x{2 * config['data']['height']} "
    "(any 2:1 image is resized to it, and the depth back to the image's size)",
    f"- training: step {step} of {config['train']['num_steps']} "
    f"({config['train']['coarse_only_steps']} CoordNet alone, then end to end), batch "
    f"{config['train']['batch_size']}, world `{config['data']['world']}` with a camera's "
    "imperfections in the augmentation",
    f"- time: {seconds / 3600:.1f} h of training for {logged_steps} steps on {cpu_name()} "
    "(2 cores), in resumable pieces",
    "- retrain: `panojax-train --config panodepth_synthetic --workdir runs/panodepth_synthetic`"
    " (run it again to resume), then `python bin/ship_model.py runs/panodepth_synthetic`",
    "",
  ]
  for split, title in (
    ("test", "In domain: the varied world's test scenes"),
    ("transfer", "Transfer: the held-out world (other layouts, textures and lights)"),
  ):
    rec = evals[split]
    lines += [f"### {title} ({rec['num_images']} images, 0.1-10 m)", "", head]
    lines += row("final", rec) + row("coarse", rec, "coarse/") + row("constant", rec["constant"])
    lines += [""]
  lines += [
    "`median` scales each prediction by median(gt) / median(pred) first; the constant "
    "predictor answers the training set's mean depth everywhere. Reproduce: "
    f"`panojax-evaluate runs/panodepth_synthetic --step {step} --split transfer "
    "--baseline constant` (and `--split test`).",
    "",
  ]
  return "\n".join(lines)


def main():
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument("workdir")
  p.add_argument("--step", default="latest", help="latest (default), best, or a step number")
  args = p.parse_args()

  from panojax import inference, model_file
  from panojax import workdir as wd
  from panojax.training import evaluation

  workdir = pathlib.Path(args.workdir)
  evals = {}
  for split in ("test", "transfer"):
    evals[split] = evaluation.evaluate_workdir(
      workdir,
      split=split,
      step=args.step,
      baseline="constant",
      out=workdir / "ship",
      overwrite=True,
    )
    print(evals[split]["table"])
  config, _, variables, step = inference.load_model(workdir, args.step)
  out = ROOT / "panojax" / "weights" / f"{NAME}.safetensors"
  model_file.write(out, config, variables, step=step, metrics=wd.eval_record(workdir, step))
  size_mb = out.stat().st_size / 2**20
  if size_mb > LIMIT_MB:
    raise SystemExit(f"{out}: {size_mb:.1f} MiB, above the {LIMIT_MB} MB a packaged model may take")
  sha = hashlib.sha256(out.read_bytes()).hexdigest()
  registry = {
    "default": NAME,
    "models": {NAME: {"file": out.name, "sha256": sha, "summary": SUMMARY}},
  }
  (out.parent / "models.json").write_text(json.dumps(registry, indent=2) + "\n")
  seconds, logged = training_seconds(workdir)
  text = card(config.to_dict(), step, seconds, logged, evals, size_mb, sha)
  (ROOT / "docs" / "models.md").write_text(text)
  print(f"wrote {out} ({size_mb:.1f} MiB, step {step}), its models.json entry and docs/models.md")


if __name__ == "__main__":
  main()
