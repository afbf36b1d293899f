#!/usr/bin/env python
"""Trains PanoDepth. With no arguments: configs/quickstart.py on the embedded synthetic data.

  python bin/train.py                                   # quickstart, workdir runs/quickstart
  python bin/train.py --config configs/tiny.py --workdir /tmp/tiny
  python bin/train.py --config experiments/ablations.py:row=coarse_only --workdir runs/x
  python bin/train.py --config.train.num_steps=200      # any field can be overridden
  python bin/train.py --resume=false                    # a fresh run only

A run resumes from the latest checkpoint in its workdir, with the settings given now (the number
of steps, learning rates, evaluation; it lists what changed). A different model, or
--resume=false over existing checkpoints, is refused before anything is written: use a new
--workdir.
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from panojax import cpu_setup  # noqa: E402

cpu_setup.apply()    # XLA:CPU's process settings, before jax starts (does nothing on GPU/TPU)

from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_ROOT = pathlib.Path(__file__).resolve().parents[1]
config_flags.DEFINE_config_file("config", str(_ROOT / "configs" / "quickstart.py"),
                                "experiment config file[:variant]", lock_config=False)
flags.DEFINE_string("workdir", None, "output folder (default: runs/<config name>)")
flags.DEFINE_boolean("resume", None, "resume from the workdir's latest checkpoint "
                     "(default: yes when there is one; false refuses a workdir that has one)")


def main(argv):
  del argv
  import jax
  from absl import logging

  from panojax import parallel, training

  logging.set_verbosity(logging.WARNING)   # orbax logs every save step at INFO

  parallel.maybe_initialize_distributed()
  config = flags.FLAGS.config
  workdir = flags.FLAGS.workdir
  if workdir is None:
    name = pathlib.Path(flags.FLAGS["config"].config_filename.split(":")[0]).stem
    workdir = str(_ROOT / "runs" / name)
  result = training.train(config, workdir, resume=flags.FLAGS.resume)
  if jax.process_index() == 0:      # process 0 writes the run's files
    print((pathlib.Path(workdir) / "summary.md").read_text())
    print(f"workdir: {workdir}")
  return 0 if result.final_eval else 1


if __name__ == "__main__":
  app.run(main)
