"""The ablation report's figures (matplotlib, the `report` extra): each suite's training loss
over seeds, and its validation curves against steps and training time. Without matplotlib
the figures are left as they are and the report's text is unchanged."""

import numpy as np


def draw_curves(path, name, suite, results):
  """The training loss of each row against steps: the mean over seeds and its range."""
  try:
    import matplotlib
  except ImportError:
    return False
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt

  fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
  for row in suite["rows"]:
    recs = [r for s, r in sorted(results.get(row, {}).items()) if s in suite["seeds"]]
    if not recs:
      continue
    n = min(len(r["curve"]["train"]) for r in recs)
    steps = np.array([p[0] for p in recs[0]["curve"]["train"][:n]])
    loss = np.array([[p[1] for p in r["curve"]["train"][:n]] for r in recs])
    (line,) = ax.plot(steps, loss.mean(0), label=f"{row} ({len(recs)} seeds)")
    ax.fill_between(steps, loss.min(0), loss.max(0), color=line.get_color(), alpha=0.15)
  ax.set(
    title=f"{name}: training loss (mean over seeds, band: min to max)",
    xlabel="step",
    ylabel="loss",
    yscale="log",
  )
  ax.grid(True, which="both", alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path)
  plt.close(fig)
  return True


def draw_validation(path, name, suite, results):
  """Validation Abs Rel of each row against steps and against training seconds (seed 0's
  curve, for suites whose rows evaluate during training), and dashed, a pipeline's own coarse
  depth; False where there is none."""
  curves = {}
  for row in suite["rows"]:
    rec = results.get(row, {}).get(suite["seeds"][0])
    if rec and len(rec["curve"]["val"]) >= 3:
      train_steps = np.array([p[0] for p in rec["curve"]["train"]])
      train_seconds = np.array([p[2] for p in rec["curve"]["train"]])
      steps = np.array([p[0] for p in rec["curve"]["val"]])
      abs_rel = np.array([p[1] for p in rec["curve"]["val"]])
      coarse = [p[2] for p in rec["curve"]["val"]]
      coarse = None if None in coarse else np.array(coarse)
      curves[row] = steps, np.interp(steps, train_steps, train_seconds), abs_rel, coarse
  if not curves:
    return False
  try:
    import matplotlib
  except ImportError:
    return False
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt

  fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=110, sharey=True)
  for row, (steps, seconds, abs_rel, coarse) in curves.items():
    (line,) = axes[0].plot(steps, abs_rel, marker=".", label=row)
    axes[1].plot(seconds / 60, abs_rel, marker=".", color=line.get_color())
    if coarse is not None:
      style = dict(linestyle="--", color=line.get_color())
      axes[0].plot(steps, coarse, label=f"{row}, its coarse depth", **style)
      axes[1].plot(seconds / 60, coarse, **style)
  axes[0].set(xlabel="step", ylabel="validation Abs Rel (metric protocol)")
  axes[1].set(xlabel="training minutes (this machine)")
  for ax in axes:
    ax.grid(True, alpha=0.3)
  axes[0].legend(fontsize=8)
  fig.suptitle(f"{name}: validation Abs Rel, seed {suite['seeds'][0]}")
  fig.tight_layout()
  fig.savefig(path)
  plt.close(fig)
  return True
