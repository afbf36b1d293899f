# %% [markdown]
# # panojax in a notebook: train briefly (or load a model), predict, look at the result
#
# Runs top to bottom as a plain script too: `python examples/quickstart.py`, and as the
# notebook `examples/quickstart.ipynb` (the same cells). With no checkpoint in `workdir` it
# trains the tiny config for a few steps first; set `workdir` to `runs/quickstart` after
# `panojax-train` for a real model (or the environment variable PANOJAX_WORKDIR).

# %%
import os
import pathlib
import tempfile

import numpy as np

workdir = pathlib.Path(os.environ.get("PANOJAX_WORKDIR", "/tmp/panojax_example"))

# %% Optional, before the first jax computation: XLA:CPU's fast process settings.
from panojax import cpu_setup

cpu_setup.apply()

# %% Train briefly if there is no checkpoint yet.
from panojax import training

if not (workdir / "checkpoints").exists():
  from panojax.configs.tiny import get_config

  training.train(get_config(), workdir, progress=False)

# %% Load the predictor and predict one synthetic panorama.
from panojax import dibr, geometry, inference, io
from panojax.data import synthetic

predictor = inference.load_predictor(workdir)
example = synthetic.SyntheticScenes(
  seed=123, height=predictor.height, width=2 * predictor.height, length=1
)[0]
out = predictor(example["rgb"], outputs=("depth", "coarse"))
depth = out["depth"]
err = np.abs(depth - example["depth"])[example["mask"]] / example["depth"][example["mask"]]
print(f"depth {depth.shape}, range {depth.min():.2f}-{depth.max():.2f} m, AbsRel {err.mean():.3f}")

# %% Files work too: a path, or a list of paths and arrays of any 2:1 sizes, in batches.
scratch = pathlib.Path(tempfile.mkdtemp())
io.write_image(scratch / "pano.png", example["rgb"])
depths = predictor([scratch / "pano.png", example["rgb"]], batch_size=2)
print("from a file and an array:", [d.shape for d in depths])

# %% Point cloud statistics (metric, in the camera frame: x right, y up, z forward).
points = np.asarray(geometry.depth_to_points(depth))
print("points", points.shape, "extent (m):", np.round(np.ptp(points.reshape(-1, 3), axis=0), 2))

# %% A novel view 10 cm up, rendered from the predicted depth.
view, mask = dibr.render_view(example["rgb"], depth, np.float32([0.0, 0.1, 0.0]))
print(f"novel view {view.shape}, holes {100 * (1 - float(np.mean(mask))):.1f}%")

# %% Share the model as one file (what `panojax-export` writes), and load it back.
from panojax import model_file

model_file.write(
  scratch / "model.safetensors",
  predictor.config,
  predictor.variables,
  step=predictor.step,
  metrics=predictor.metrics,
)
shared = inference.load_predictor(scratch / "model.safetensors")
print(f"model file: step {shared.step}, same depth: {np.allclose(shared(example['rgb']), depth)}")
