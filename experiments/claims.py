"""The report's claims: each planned "A beats B" of the suites judged from the per-seed
results (paired t-interval, two-level bootstrap, Holm over the planned family), their table,
and each suite's findings in words."""

import numpy as np

from experiments import stats


def seed_means(records, key, *, pairs=False):
  """{seed: mean over test images of `key`} (pairs: of the pair-median values)."""
  field = "pair_median" if pairs else "per_image"
  return {s: float(np.mean(r[field][key])) for s, r in records.items() if key in r[field]}


def _side(results, name, key):
  """(the row's results, the per-image key) of a claim's side: `row`, or `row@coarse` for the
  row's coarse depth."""
  row, _, head = name.partition("@")
  return results.get(row, {}), (f"{head}/{key}" if head else key)


TARGET = 0.03  # the Abs Rel difference the report asks each claim to be able to detect


def _cpu_seconds(rec):
  return rec["train_seconds"] + rec["eval_seconds"]


def judge_claims(suites, results, *, key="metric/abs_rel"):
  """[claim dict] for every distinct claim (a pair in several suites is one test) whose two
  rows share at least 2 seeds, with the t-interval, the two-level bootstrap, the Holm-adjusted
  p (over every claim planned in its family: a suite's `family`, 1 unless it says), the
  verdict, and the test's reach: the smallest Δ it could detect at its seeds (`detect`), the
  seeds that would bring that below TARGET (`need`) and the CPU time of the ones missing."""
  claims = {}
  for name, suite in suites.items():
    for better, worse in suite["claims"]:
      if (better, worse) in claims:
        claims[better, worse]["suites"].append(name)
        continue
      (a, ka), (b, kb) = (_side(results, better, key), _side(results, worse, key))
      seeds = sorted(
        s
        for s in suite["seeds"]
        if s in a and s in b and ka in a[s]["per_image"] and kb in b[s]["per_image"]
      )
      if len(seeds) < 2:
        continue
      diff = np.array([np.subtract(a[s]["per_image"][ka], b[s]["per_image"][kb]) for s in seeds])
      mean, low, high, p = stats.paired_t(diff.mean(axis=1))
      boot = stats.two_level_bootstrap(diff, seed=len(claims))
      pa = seed_means({s: a[s] for s in seeds}, ka.replace("metric/", ""), pairs=True)
      pb = seed_means({s: b[s] for s in seeds}, kb.replace("metric/", ""), pairs=True)
      pair = stats.paired_t([pa[s] - pb[s] for s in seeds if s in pa and s in pb])
      claims[better, worse] = dict(
        suites=[name],
        family=suite.get("family", 1),
        better=better,
        worse=worse,
        seeds=seeds,
        mean=mean,
        low=low,
        high=high,
        p=p,
        boot=boot,
        pair=pair,
        sd=float(diff.mean(axis=1).std(ddof=1)),
        seed_seconds=float(np.mean([_cpu_seconds(a[s]) + _cpu_seconds(b[s]) for s in seeds])),
      )
  claims = list(claims.values())
  for family in sorted({c["family"] for c in claims}):
    planned = {
      pair
      for suite in suites.values()
      if suite.get("family", 1) == family
      for pair in suite["claims"]
    }
    mine = [c for c in claims if c["family"] == family]
    adjusted = stats.holm([c["p"] for c in mine], num_tests=len(planned))
    for c, pa in zip(mine, adjusted, strict=True):
      c["p_holm"] = float(pa)
      c["verdict"] = stats.verdict(c["mean"], c["p_holm"])
      c["planned"] = len(planned)
      c["detect"] = stats.detectable_difference(c["sd"], len(c["seeds"]), len(planned))
      c["need"] = stats.seeds_needed(c["sd"], TARGET, len(planned))
  return claims


def _reach(c):
  """The claim's reach: the least detectable Δ, and the seeds (and CPU hours) for TARGET."""
  if c["need"] is None:
    more = "over 1000 seeds"
  elif c["need"] <= len(c["seeds"]):
    more = "reached"
  else:
    hours = (c["need"] - len(c["seeds"])) * c["seed_seconds"] / 3600
    more = f"{c['need']} seeds (+{hours:.1f} CPU h)"
  return f"{c['detect']:.4f} | {more}"


def claims_table(claims):
  lines = [
    "| suite | claim: A beats B | seeds | Δ = A − B | 95% t-interval | "
    "95% bootstrap | Holm p | verdict | Δ, paper's protocol (95% t) | "
    f"least detectable Δ | for {TARGET} |",
    "|---|---|---:|---:|---|---|---:|---|---|---:|---|",
  ]
  for c in claims:
    pm, plo, phi, _ = c["pair"]
    paper_way = "–" if np.isnan(plo) else f"{pm:+.4f} [{plo:+.4f}, {phi:+.4f}]"
    lines.append(
      f"| {', '.join(f'[{s}](#{s})' for s in c['suites'])} | "
      f"`{c['better']}` < `{c['worse']}` | "
      f"{len(c['seeds'])} | {c['mean']:+.4f} | [{c['low']:+.4f}, {c['high']:+.4f}] | "
      f"[{c['boot'][0]:+.4f}, {c['boot'][1]:+.4f}] | {c['p_holm']:.3f} | "
      f"**{c['verdict']}** | {paper_way} | {_reach(c)} |"
    )
  return "\n".join(lines)


def findings(suite, results, claims):
  """The suite's rows ranked by mean test Abs Rel (metric protocol), and its claims' verdicts,
  in one paragraph: what the tables say, stated no stronger than the intervals."""
  means = {}
  for row in suite["rows"]:
    recs = {s: r for s, r in results.get(row, {}).items() if s in suite["seeds"]}
    values = list(seed_means(recs, "metric/abs_rel").values())
    if values:
      means[row] = (float(np.mean(values)), len(values))
  ranked = sorted(means.items(), key=lambda kv: kv[1][0])
  text = "Ranked by mean test Abs Rel: " + ", ".join(
    f"`{row}` {m:.4f} ({n} seed{'s' * (n != 1)})" for row, (m, n) in ranked
  )
  mine = [c for c in claims if suite["claims"] and (c["better"], c["worse"]) in suite["claims"]]
  if mine:
    text += ". Verdicts: " + "; ".join(
      f"`{c['better']}` < `{c['worse']}` {c['verdict']}" for c in mine
    )
  return text + "."
