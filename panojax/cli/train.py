"""panojax-train: trains PanoDepth. With no arguments: the quickstart config on the embedded
synthetic data, in runs/quickstart.

  panojax-train                                        # quickstart, workdir runs/quickstart
  panojax-train --config tiny --workdir /tmp/tiny      # a packaged config, by name
  panojax-train --config my_config.py:variant --workdir runs/x    # a config file[:argument]
  panojax-train --config.train.num_steps 2000          # any field: here, train on to 2000
  panojax-train --resume=false                         # a fresh run only
  panojax-train --config tiny --print-config           # the resolved config (JSON), and exit

A run resumes from the latest checkpoint in its workdir, with the settings given now (the number
of steps, learning rates, evaluation; it lists what changed). A different model, or
--resume=false over existing checkpoints, is refused before anything is written: use a new
--workdir.

SIGTERM (SLURM preemption, scancel) or Ctrl-C saves a checkpoint after the step in flight and
exits with status 75 (EX_TEMPFAIL); the same command resumes. 0: done; 1: an error (named).
"""

import argparse
import os
import pathlib
import sys

import ml_collections

from panojax import cli, configs, cpu_setup


def _bool(text):
  try:
    return configs.parse_bool(text)
  except ValueError as e:
    raise argparse.ArgumentTypeError(str(e)) from None


def parse_args(
  argv: list[str] | None = None,
) -> tuple[argparse.Namespace, ml_collections.ConfigDict]:
  """(args, config): the flags, and the config with its --config.FIELD=VALUE overrides."""
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument(
    "--config",
    default="quickstart",
    help=f"a packaged config ({', '.join(configs.names())}) or a config file, "
    "either with an optional :argument",
  )
  p.add_argument("--workdir", default=None, help="output folder (default: runs/<config name>)")
  p.add_argument(
    "--resume",
    type=_bool,
    default=None,
    help="resume from the workdir's latest checkpoint (default: yes when there is "
    "one; false refuses a workdir that has one)",
  )
  p.add_argument(
    "--no-progress",
    action="store_true",
    help="plain log lines every train.log_every steps instead of a progress bar "
    "(for batch-job logs)",
  )
  p.add_argument(
    "--print-config", action="store_true", help="print the resolved config (JSON) and exit"
  )
  args, config = cli.parse_with_config(p, argv)
  return args, config, p.prog


def main(argv: list[str] | None = None) -> int:
  cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (nothing on GPU/TPU)
  args, config, prog = parse_args(argv)
  if args.print_config:
    print(config.to_json_best_effort(indent=2))
    return 0
  import jax
  from absl import logging

  from panojax import checkpoint, parallel, training
  from panojax import workdir as wd
  from panojax.data import pipeline, readers
  from panojax.training import preemption

  logging.set_verbosity(logging.WARNING)  # orbax logs every save step at INFO

  parallel.maybe_initialize_distributed()
  workdir = args.workdir or str(pathlib.Path("runs") / configs.stem(args.config))
  try:
    result = training.train(config, workdir, resume=args.resume, progress=not args.no_progress)
  except preemption.Preempted as e:
    print(f"{prog}: {e}", file=sys.stderr, flush=True)
    if e.step is None:  # the save outlived train.save_on_signal_timeout: do not wait
      os._exit(preemption.EXIT_PREEMPTED)
    return preemption.EXIT_PREEMPTED
  except (
    checkpoint.CheckpointError,
    training.NonFiniteLossError,
    readers.DataError,
    pipeline.DataWorkerError,
    wd.WorkdirInUse,
    OSError,  # e.g. a full disk under metrics.jsonl: what was written stays
    ValueError,  # a setting or a workdir the run refuses, before it writes anything
  ) as e:
    print(f"{prog}: error: {e}", file=sys.stderr)  # the message says what is left on disk
    return 1
  if jax.process_index() == 0:  # process 0 writes the run's files
    print((pathlib.Path(workdir) / "summary.md").read_text())
    print(f"workdir: {workdir}")
  return 0 if result.final_eval else 1


if __name__ == "__main__":
  sys.exit(main())
