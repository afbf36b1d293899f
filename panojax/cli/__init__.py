"""The command-line entry points, installed as `panojax-train`, `panojax-evaluate`,
`panojax-predict`, `panojax-render`, `panojax-export`, `panojax-check-data` and `panojax-demo`
(and run by the checkout's `bin/*.py` wrappers). Each module's `main(argv=None) -> int` is the
exit status.

Each `main` applies `panojax.cpu_setup` (XLA:CPU's process settings) before jax starts: a
process that only imports panojax is left as it is.
"""

import argparse
import sys
from collections.abc import Callable

import ml_collections

from panojax import configs


def parse_with_config(
  parser: argparse.ArgumentParser,
  argv: list[str] | None = None,
  *,
  load: Callable[[argparse.Namespace], ml_collections.ConfigDict] | None = None,
  only: str | None = None,
) -> tuple[argparse.Namespace, ml_collections.ConfigDict]:
  """(args, config) of a command line: `parser`'s flags, and the config its `--config` names
  with the `--config.FIELD=VALUE` / `--config.FIELD VALUE` overrides (ml_collections'
  config_flags forms) applied. A bad field or value is a usage error (exit 2).

  load(args): the config to override instead of `--config`'s (e.g. a workdir's); its errors
  are the caller's (a missing run is not a usage error). only: a field prefix ("data.") that
  every override must have."""
  try:
    pairs, argv = configs.split_overrides(sys.argv[1:] if argv is None else list(argv))
  except ValueError as e:
    parser.error(str(e))
  args, rest = parser.parse_known_args(argv)
  if rest:
    parser.error(f"unrecognized arguments {rest} (fields are set as --config.FIELD=VALUE)")
  other = [name for name, _ in pairs if only and not name.startswith(only)]
  if other:
    parser.error(f"--config.{other[0]}: this command takes --config.{only}FIELD overrides only")
  if load is not None:
    config = load(args)
  else:
    try:
      config = configs.load(args.config)
    except (FileNotFoundError, ValueError, TypeError) as e:
      parser.error(str(e))
  try:
    config = configs.apply_overrides(config, pairs)
  except (ValueError, TypeError) as e:
    parser.error(str(e))
  return args, config


def load_errors() -> tuple[type[BaseException], ...]:
  """The exceptions that mean a model cannot be loaded (missing, damaged, foreign, another
  version): a command prints them as one line."""
  from panojax import checkpoint

  return (OSError, ValueError, checkpoint.CheckpointError)


def model_source(checkpoint: str | None, prog: str) -> str:
  """What a command loads: `--checkpoint` when given, else the default named model (saying so
  in one line). ValueError where no model ships with this install."""
  from panojax import pretrained

  if checkpoint is not None:
    return checkpoint
  if pretrained.DEFAULT is None:
    raise ValueError("no named model ships with this install: give --checkpoint")
  print(
    f"{prog}: the named model {pretrained.DEFAULT} ({pretrained.MODELS[pretrained.DEFAULT].card})"
  )
  return pretrained.DEFAULT
