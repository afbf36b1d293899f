# %% [markdown]
# # panojax in a notebook: train briefly (or load a checkpoint), predict, look at the result
#
# Runs top to bottom as a plain script too: `python examples/quickstart.py [WORKDIR]`.
# With no checkpoint in WORKDIR it trains the tiny config for a few steps first (seconds);
# point it at `runs/quickstart` after `python bin/train.py` for a real model.

# %%
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1] if "__file__" in globals() else pathlib.Path()
sys.path.insert(0, str(ROOT))
workdir = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/panojax_example")

# %% Optional, before the first jax computation: XLA:CPU's fast process settings (as bin/ uses).
from panojax import cpu_setup  # noqa: E402

cpu_setup.apply()

# %% Train briefly if there is no checkpoint yet.
from panojax import training  # noqa: E402

if not (workdir / "checkpoints").exists():
  from configs.tiny import get_config

  training.train(get_config(), workdir, progress=False)

# %% Load the predictor and predict one synthetic panorama.
from panojax import dibr, geometry, inference  # noqa: E402
from panojax.data import synthetic  # noqa: E402

predictor = inference.load_predictor(workdir)
example = synthetic.SyntheticScenes(
  seed=123, height=predictor.height, width=2 * predictor.height, length=1
)[0]
out = predictor(example["rgb"], outputs=("depth", "coarse"))
depth = out["depth"]
err = np.abs(depth - example["depth"])[example["mask"]] / example["depth"][example["mask"]]
print(f"depth {depth.shape}, range {depth.min():.2f}-{depth.max():.2f} m, AbsRel {err.mean():.3f}")

# %% Point cloud statistics (metric, in the camera frame: x right, y up, z forward).
points = np.asarray(geometry.depth_to_points(depth))
print("points", points.shape, "extent (m):", np.round(np.ptp(points.reshape(-1, 3), axis=0), 2))

# %% A novel view 10 cm up, rendered from the predicted depth.
view, mask = dibr.render_view(example["rgb"], depth, np.float32([0.0, 0.1, 0.0]))
print(f"novel view {view.shape}, holes {100 * (1 - float(np.mean(mask))):.1f}%")
