"""Run as `python tests/two_processes_train.py PROCESS_ID PORT WORKDIR`, once per process of a
2-process CPU cluster: the tiny config trains 2 steps, stops, and resumes to 4 in WORKDIR
(shared). Prints one JSON line with this process's final validation metrics and the steps
it logged."""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from tests import two_processes  # noqa: E402

pid, (workdir,) = two_processes.join()

import jax  # noqa: E402

from panojax import training  # noqa: E402
from panojax.configs.tiny import get_config  # noqa: E402

c = get_config()
c.train.num_steps = 4
c.train.checkpoint_every = 2
c.eval.every = 4
first = training.train(c, workdir, progress=False, max_steps=2)
res = training.train(c, workdir, progress=False)
print(
  json.dumps(
    {
      "process": pid,
      "devices": jax.device_count(),
      "abs_rel": res.final_eval["metric/abs_rel"],
      "num_images": res.final_eval["num_images"],
      "steps": [r["step"] for r in first.history + res.history],
    }
  )
)
