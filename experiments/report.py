"""REPORT.md of the ablations, built from the committed per-row, per-seed results alone.

`write_report(results, suites, rows)` reads `results/ROW/seedS.json` (experiments/runner.py)
and writes REPORT.md beside the results folder, the same bytes for the same results, and one
figure per suite (matplotlib, the `report` extra; without it the figures are left as they are).
"""

import json
import pathlib

import numpy as np

from experiments import stats
from experiments.claims import claims_table, findings, judge_claims, seed_means
from experiments.figures import draw_curves, draw_validation
from panojax.metrics import HEADERS, NAMES

PROTOCOLS = (
  ("metric", "metric protocol: depth as predicted"),
  ("median", "median protocol per image: each prediction scaled by median(gt) / median(pred)"),
)


def load_results(results):
  """{row: {seed: result}} of every result file under `results`."""
  out = {}
  for path in sorted(pathlib.Path(results).glob("*/seed*.json")):
    rec = json.loads(path.read_text())
    out.setdefault(rec["row"], {})[int(rec["seed"])] = rec
  return out


def _pm(values, spec=".4f"):
  v = np.asarray(values, np.float64)
  if v.size == 0:
    return "–"
  if v.size == 1:
    return format(v[0], spec)
  return f"{format(v.mean(), spec)} ± {format(v.std(ddof=1), spec)}"


def _params(n):
  return f"{n / 1e6:.2f}M" if n >= 1e5 else f"{n / 1e3:.0f}k"


def row_table(suite, results, rows, prefix, protocol):
  lines = [
    "| row | what | #params | seeds | " + " | ".join(HEADERS) + " |",
    "|---|---|---:|---:|" + "---:|" * len(HEADERS),
  ]
  for row in suite["rows"]:
    recs = results.get(row, {})
    recs = {s: r for s, r in recs.items() if s in suite["seeds"]}
    if not recs:
      lines.append(f"| `{row}` | {rows[row][0]} | – | 0 |" + " – |" * len(HEADERS))
      continue
    cells = [_pm(list(seed_means(recs, f"{prefix}{protocol}/{k}").values())) for k in NAMES]
    params = _params(next(iter(recs.values()))["params"])
    lines.append(
      f"| `{row}` | {rows[row][0]} | {params} | {len(recs)} | " + " | ".join(cells) + " |"
    )
  return "\n".join(lines)


def pair_table(suite, results):
  """Abs Rel under the paper's evaluation (median over pairs, pixel-weighted)."""
  lines = [
    "| row | seeds | Abs Rel, median per image | Abs Rel, median per pair (paper's code) |",
    "|---|---:|---:|---:|",
  ]
  for row in suite["rows"]:
    recs = {s: r for s, r in results.get(row, {}).items() if s in suite["seeds"]}
    per_image = list(seed_means(recs, "median/abs_rel").values())
    pair = list(seed_means(recs, "abs_rel", pairs=True).values())
    lines.append(f"| `{row}` | {len(recs)} | {_pm(per_image)} | {_pm(pair)} |")
  return "\n".join(lines)


def paper_table(suite):
  rows = [(r, p) for r, p in suite["rows"].items() if p]
  if not rows:
    return None
  lines = [
    "| our row | paper row | #params | " + " | ".join(HEADERS) + " |",
    "|---|---|---:|" + "---:|" * len(HEADERS),
  ]
  for row, p in rows:
    lines.append(
      f"| `{row}` | {p['label']} | {p.get('params') or '–'} | "
      + " | ".join(format(p[k], ".4f") for k in NAMES)
      + " |"
    )
  return "\n".join(lines)


def second_stage(suites, results, rows):
  """Every row with a coarse head: its final depth against its own coarse depth (test Abs Rel,
  metric protocol), the paired per-seed difference, its 95% t-interval (exploratory: before any
  correction) and its p Holm-adjusted over the table's rows, a family of its own (the rows are
  described, not planned claims)."""
  found = []
  for row in dict.fromkeys(r for s in suites.values() for r in s["rows"]):
    recs = {
      s: r for s, r in results.get(row, {}).items() if "coarse/metric/abs_rel" in r["per_image"]
    }
    if recs:
      final = seed_means(recs, "metric/abs_rel")
      coarse = seed_means(recs, "coarse/metric/abs_rel")
      found.append(
        (row, recs, final, coarse, stats.paired_t([final[s] - coarse[s] for s in sorted(recs)]))
      )
  if not found:  # no row has a coarse head yet
    return None
  adjusted = stats.holm([t[3] for *_, t in found])
  lines = [
    "| row | what | steps | seeds | Abs Rel | its coarse depth | Δ = final − coarse | "
    "95% t (exploratory) | Holm p (over this table) |",
    "|---|---|---:|---:|---:|---:|---:|---|---:|",
  ]
  tally = {"better": [], "worse": [], "within": [], "one seed": []}
  for (row, recs, final, coarse, (mean, low, high, _)), p_holm in zip(found, adjusted, strict=True):
    if len(recs) < 2:
      interval, holm, side = "–", "–", "one seed"
    else:
      interval, holm = f"[{low:+.4f}, {high:+.4f}]", f"{p_holm:.3f}"
      side = "within" if p_holm >= 0.05 else "better" if mean < 0 else "worse"
    tally[side].append(f"`{row}`")
    steps = ", ".join(str(n) for n in sorted({r["steps"] for r in recs.values()}))
    lines.append(
      f"| `{row}` | {rows[row][0]} | {steps} | {len(recs)} | {_pm(list(final.values()))} | "
      f"{_pm(list(coarse.values()))} | {mean:+.4f} | {interval} | {holm} |"
    )
  said = {
    "better": "better than its own coarse depth after Holm",
    "worse": "worse than it after Holm",
    "within": "not distinguishable from it after Holm",
    "one seed": "run at one seed only",
  }
  parts = [f"{', '.join(v)} {said[k]}" for k, v in tally.items() if v]
  means = [t[0] for *_, t in found]
  spread = f"mean Δ from {min(means):+.4f} to {max(means):+.4f}"
  return "\n".join(lines) + f"\n\nFinal depth ({spread}): " + "; ".join(parts) + "."


def suite_cost(suite, results):
  recs = [
    r for row in suite["rows"] for s, r in results.get(row, {}).items() if s in suite["seeds"]
  ]
  steal = [r["cpu_steal"] for r in recs if r.get("cpu_steal") is not None]
  return (
    len(recs),
    sum(r["train_seconds"] + r["eval_seconds"] for r in recs),
    sorted({r["steps"] for r in recs}),
    (min(steal), max(steal), len(steal)) if steal else None,
  )


def machines(results):
  seen = {}
  for recs in results.values():
    for r in recs.values():
      m = r["machine"]
      key = (m["cpu"], m["cores"], m["python"], m["jax"], m["jaxlib"], m["flax"])
      seen[key] = seen.get(key, 0) + 1
  return [
    f"- {n} row/seeds: {cpu}, {cores} cores, Python {py}, jax {jax} / jaxlib {jl}, flax {fl}"
    for (cpu, cores, py, jax, jl, fl), n in sorted(seen.items())
  ]


INTRO = (pathlib.Path(__file__).parent / "report_intro.md").read_text()  # the preface
SECOND_STAGE = (pathlib.Path(__file__).parent / "report_second_stage.md").read_text().strip()
FAMILY_TEXT = (
  "A second family of {planned} claims, declared with its rows before any of them ran, so "
  "that what the first family's results suggested is tested rather than read into them; its "
  "p-values are Holm-adjusted over these {planned} alone."
)


def write_report(results, suites, rows, *, out=None, command="python bin/report.py"):
  """Writes out/REPORT.md (out: the folder holding `results`) and the suites' figures."""
  results_dir = pathlib.Path(results)
  out = pathlib.Path(out) if out else results_dir.parent
  out.mkdir(parents=True, exist_ok=True)
  results = load_results(results_dir)
  claims = judge_claims(suites, results)
  body = [
    INTRO,
    f"Rebuilt from `{results_dir.name}/` by `{command}`; the rows are run by "
    "`python bin/ablate.py --suite NAME` (resumable).",
    "",
    "## The claims",
    "",
  ]
  for family in sorted({s.get("family", 1) for s in suites.values()}):
    mine = [c for c in claims if c["family"] == family]
    planned = len({c for s in suites.values() if s.get("family", 1) == family for c in s["claims"]})
    if family > 1:
      body += [f"## Claims, family {family}", "", FAMILY_TEXT.format(planned=planned), ""]
    body += [claims_table(mine) if mine else "No claim has two seeds of both rows yet.", ""]
    not_run = [
      f"`{b}` < `{w}` ({n})"
      for n, s in suites.items()
      if s.get("family", 1) == family
      for b, w in s["claims"]
      if not any(n in c["suites"] and (c["better"], c["worse"]) == (b, w) for c in claims)
    ]
    if not_run:
      body += ["Not judged yet (fewer than 2 seeds of both rows): " + "; ".join(not_run) + ".", ""]
  table = second_stage(suites, results, rows)
  if table:
    body += ["## What the second stage adds", "", SECOND_STAGE, "", table, ""]
  for name, suite in suites.items():
    n, seconds, steps, steal = suite_cost(suite, results)
    body += [f"## {name}", "", f"**{suite['title']}**", ""]
    if not n:
      body += ["Not run yet.", ""]
      continue
    line = (
      f"{n} row/seeds, {', '.join(map(str, steps))} steps each, "
      f"{seconds / 60:.1f} min of training and evaluation (rows shared with other "
      "suites counted in each)."
    )
    if steal:
      low, high, k = steal
      line += (
        f" The virtual machine's host took {100 * low:.0f}–{100 * high:.0f}% of the CPU time "
        f"while {k} of them trained (steal, which stretches a row's time)."
      )
    body += [line, ""]
    for protocol, text in PROTOCOLS:
      body += [f"Test split, {text}:", "", row_table(suite, results, rows, "", protocol), ""]
      if any(
        "coarse/metric/abs_rel" in r["per_image"]
        for row in suite["rows"]
        for r in results.get(row, {}).values()
      ):
        body += [
          f"The same rows' coarse depth, {protocol} protocol:",
          "",
          row_table(suite, results, rows, "coarse/", protocol),
          "",
        ]
    body += ["Abs Rel under the two median protocols:", "", pair_table(suite, results), ""]
    body += [findings(suite, results, claims), ""]
    paper = paper_table(suite)
    if paper:
      body += [f"The paper's {suite['paper_table']} (other data, for orientation):", "", paper, ""]
    figure = f"{name}_loss.png"
    draw_curves(out / figure, name, suite, results)
    if (out / figure).is_file():
      body += [f"![{name}: training loss]({figure})", ""]
    figure = f"{name}_val.png"
    if draw_validation(out / figure, name, suite, results) or (out / figure).is_file():
      body += [f"![{name}: validation Abs Rel]({figure})", ""]
  body += ["## Machines", "", *machines(results), ""]
  path = out / "REPORT.md"
  path.write_text("\n".join(body))
  return path
