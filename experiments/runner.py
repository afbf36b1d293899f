"""Ablation tables: run a suite's rows (resumable), evaluate each on the test split, report.

A suite is a dict (see experiments/ablations.py `SUITES`): a title, its rows (row name -> the
paper's matching row, or None) and claims, pairs (better, worse) on Abs Rel. Rows live in
`workdir/rows/NAME/` (a bin/train.py workdir plus `row.json`), so a row shared by several
suites is trained once and a finished row is never re-run.
"""

import json
import math
import pathlib
import time

import numpy as np

from panojax.metrics import HEADERS
from panojax.metrics import NAMES as COLUMNS


def row_dir(workdir, row):
  return pathlib.Path(workdir) / "rows" / row


def row_result(workdir, row):
  """The finished row's record (row.json), or None."""
  path = row_dir(workdir, row) / "row.json"
  return json.loads(path.read_text()) if path.is_file() else None


def run_row(row, config, workdir, *, progress=True):
  """Trains one row's config (resuming a partial run), evaluates it on the test split, and
  writes row.json: the test metrics (both protocols), #params and the seconds it took."""
  from flax import nnx

  from panojax import training
  from panojax.models import panodepth
  from panojax.training import evaluation

  d = row_dir(workdir, row)
  t0 = time.perf_counter()
  training.train(config, d, progress=progress)
  t1 = time.perf_counter()
  res = evaluation.evaluate_workdir(d, split="test", overwrite=True)   # a rerun row's own
  t2 = time.perf_counter()
  model = nnx.eval_shape(lambda: panodepth.PanoDepth.from_config(config.model,
                                                                 rngs=nnx.Rngs(0)))
  record = {"row": row, "steps": int(config.train.num_steps),
            "params": panodepth.num_params(model), "train_seconds": t1 - t0,
            "eval_seconds": t2 - t1, "test": {k: v for k, v in res.items()
                                              if k not in ("table", "path")}}
  (d / "row.json").write_text(json.dumps(record, indent=2))
  return record


def run_suite(name, suite, row_config, workdir, *, progress=True, log=print, skip=()):
  """Runs every unfinished row of `suite` (but those in `skip`); returns {row: record}.
  `row_config(row)` gives the row's training config."""
  workdir = pathlib.Path(workdir)
  out = {}
  t0 = time.perf_counter()
  for row in suite["rows"]:
    rec = row_result(workdir, row)
    if rec is None and row in skip:
      log(f"[{name}] {row}: not run (--skip)")
      continue
    if rec is not None:
      log(f"[{name}] {row}: done already (Abs Rel {rec['test']['metric/abs_rel']:.4f}), skipped")
    else:
      log(f"[{name}] {row}: training ...")
      rec = run_row(row, row_config(row), workdir, progress=progress)
      log(f"[{name}] {row}: Abs Rel {rec['test']['metric/abs_rel']:.4f} "
          f"({rec['train_seconds'] + rec['eval_seconds']:.0f} s)")
    out[row] = rec
  suite_path = workdir / "suites" / f"{name}.json"
  suite_path.parent.mkdir(parents=True, exist_ok=True)
  prev = json.loads(suite_path.read_text()) if suite_path.is_file() else {}
  cost = sum(r["train_seconds"] + r["eval_seconds"] for r in out.values())
  suite_path.write_text(json.dumps({
      "suite": name, "rows": list(out),
      "row_seconds": cost,             # training + evaluation of its rows, shared rows included
      "last_invocation_seconds": time.perf_counter() - t0,
      "first_run": prev.get("first_run", time.strftime("%Y-%m-%d %H:%M:%S"))}, indent=2))
  return out


def check_claims(suite, records, protocol="metric"):
  """[(better, worse, held, abs_rel_better, abs_rel_worse)] for the suite's claims whose two
  rows have results."""
  out = []
  for better, worse in suite["claims"]:
    if better not in records or worse not in records:
      continue
    a = records.get(better, {}).get("test", {}).get(f"{protocol}/abs_rel", math.nan)
    b = records.get(worse, {}).get("test", {}).get(f"{protocol}/abs_rel", math.nan)
    out.append((better, worse, bool(a < b), a, b))
  return out


def _fmt(v, spec=".4f"):
  return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _params(n):
  return f"{n / 1e6:.2f}M" if n >= 1e5 else f"{n / 1e3:.0f}k"


def suite_table(suite, records, descriptions, protocol="metric"):
  lines = ["| row | what | #params | " + " | ".join(HEADERS) + " |",
           "|---|---|---:|" + "---:|" * len(HEADERS)]
  for row in suite["rows"]:
    rec = records.get(row)
    vals = [rec["test"].get(f"{protocol}/{k}") if rec else None for k in COLUMNS]
    params = _params(rec["params"]) if rec else "–"
    lines.append(f"| `{row}` | {descriptions.get(row, '')} | {params} | "
                 + " | ".join(_fmt(v) for v in vals) + " |")
  return "\n".join(lines)


def paper_table(suite):
  rows = [(r, p) for r, p in suite["rows"].items() if p]
  if not rows:
    return None
  lines = ["| our row | paper row | #params | " + " | ".join(HEADERS) + " |",
           "|---|---|---:|" + "---:|" * len(HEADERS)]
  for row, p in rows:
    lines.append(f"| `{row}` | {p['label']} | {p.get('params') or '–'} | "
                 + " | ".join(_fmt(p[k]) for k in COLUMNS) + " |")
  return "\n".join(lines)


def claims_sentence(suite, records):
  checks = check_claims(suite, records)
  if not checks:
    return "No comparison has both of its rows finished, so the ordering is not judged yet."
  held = [c for c in checks if c[2]]
  parts = [f"`{b}` {'<' if ok else '≥'} `{w}` ({a:.4f} vs {wv:.4f})"
           for b, w, ok, a, wv in checks]
  if len(held) == len(checks):
    verdict = "**The paper's ordering held here**"
  elif not held:
    verdict = "**The paper's ordering did not hold here**"
  else:
    verdict = f"**The paper's ordering held in {len(held)} of {len(checks)} comparisons**"
  missing = [r for r in suite["rows"] if r not in records]
  note = (f" Rows not run, so their comparisons are not judged: "
          f"{', '.join(f'`{r}`' for r in missing)}." if missing else "")
  return f"{verdict} (Abs Rel, metric protocol): " + "; ".join(parts) + "." + note


def training_curves(workdir, rows):
  """{row: (steps, losses)} from each row's metrics.jsonl (training records)."""
  out = {}
  for row in rows:
    path = row_dir(workdir, row) / "metrics.jsonl"
    if not path.is_file():
      continue
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    recs = [r for r in recs if r.get("kind") == "train"]
    if recs:
      out[row] = (np.array([r["step"] for r in recs]), np.array([r["loss"] for r in recs]))
  return out


def write_report(workdir, suites, descriptions, *, out=None, command=None):
  """Writes REPORT.md (and one curve PNG per suite) for every suite with results."""
  from panojax import io, viz

  workdir = pathlib.Path(workdir)
  out = pathlib.Path(out) if out else workdir
  out.mkdir(parents=True, exist_ok=True)
  lines = ["# panojax ablations: the paper's claims at CPU scale", "",
           "Every row is trained here on the embedded synthetic scenes at 64x128 (see "
           "`experiments/ablations.py`) and evaluated on the same 64 held-out test scenes. The "
           "paper's numbers are beside ours for orientation only: they were measured on "
           "other data (3D60, Stanford2D3D) at 256x512 with full-width networks and hundreds of "
           "epochs, so only the orderings are comparable, not the values. Each row is one "
           "short run with one seed and the seed-to-seed spread was not measured, so a gap of "
           "a few thousandths (say 0.132 vs 0.133) is no evidence either way; the verdicts "
           "below are the raw orderings.", ""]
  if command:
    lines += [f"Produced by: `{command}`", ""]
  summary = ["| suite | claim | held here? |", "|---|---|---|"]
  body = []
  for name, suite in suites.items():
    records = {r: rec for r in suite["rows"] if (rec := row_result(workdir, r)) is not None}
    if not records:
      continue
    checks = check_claims(suite, records)
    n_held = sum(c[2] for c in checks)
    verdict = ("not judged" if not checks else "yes" if n_held == len(checks)
               else "no" if n_held == 0 else f"partly ({n_held}/{len(checks)})")
    if checks and len(checks) < len(suite["claims"]):
      verdict += f", {len(checks)} of {len(suite['claims'])} comparisons run"
    summary.append(f"| [{name}](#{name}) | {suite['title']} | {verdict} |")
    body += [f"## {name}", "", f"**{suite['title']}**", "",
             "Ours (test split, metric protocol: depth as predicted):", "",
             suite_table(suite, records, descriptions), "",
             "Ours, median protocol (each prediction scaled by median(gt)/median(pred)):", "",
             suite_table(suite, records, descriptions, protocol="median"), ""]
    paper = paper_table(suite)
    if paper:
      body += [f"The paper's {suite['paper_table']} (measured on other data, for "
               "orientation):", "", paper, ""]
    body += [claims_sentence(suite, records), ""]
    steps = {rec["steps"] for rec in records.values()}
    secs = sum(rec["train_seconds"] + rec["eval_seconds"] for rec in records.values())
    body += [f"Run details: {', '.join(map(str, sorted(steps)))} steps per row, "
             f"{len(records)} rows, {secs / 60:.1f} min of training and evaluation on this "
             "machine (rows shared with other suites counted here too).", ""]
    curves = training_curves(workdir, suite["rows"])
    if curves:
      plot = viz.line_plot(curves, title=f"{name}: training loss", xlabel="step",
                           ylabel="loss", log_y=True)
      io.write_image(out / f"{name}_loss.png", plot)
      body += [f"![{name} training loss]({name}_loss.png)", ""]
  text = "\n".join(lines + summary + [""] + body)
  (out / "REPORT.md").write_text(text)
  return out / "REPORT.md"


__all__ = ["run_suite", "run_row", "write_report", "check_claims", "row_result"]
