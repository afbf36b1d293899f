"""Experiment configs: each file has get_config(arg=None) -> ml_collections.ConfigDict.

`load("configs/quickstart.py:coarse_only")` runs a file's get_config with the text after the
colon; `override(config, "train.num_steps", "200")` sets one field from command-line text,
parsed as the field's current type (what `bin/train.py --config.train.num_steps=200` does).
"""

import ast
import importlib.util
import pathlib


def load(spec):
  """The ConfigDict of "path/to/config.py[:arg]"."""
  path, _, arg = str(spec).partition(":")
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"--config: no config file {path}")
  module_spec = importlib.util.spec_from_file_location(f"_config_{path.stem}", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  if not hasattr(module, "get_config"):
    raise ValueError(f"--config: {path} has no get_config()")
  return module.get_config(arg or None)


def _parse(text, old, name):
  if isinstance(old, bool):
    if text.lower() in ("true", "1", "yes"):
      return True
    if text.lower() in ("false", "0", "no"):
      return False
    raise ValueError(f"--config.{name}: expected true or false, got {text!r}")
  if isinstance(old, (int, float)):
    kind = type(old)
    try:
      return kind(text)
    except ValueError:
      raise ValueError(
        f"--config.{name}: expected {'an integer' if kind is int else 'a number'}, got {text!r}"
      ) from None
  if isinstance(old, str):
    return text
  try:  # tuples, lists, None: a Python literal
    value = ast.literal_eval(text)
  except (ValueError, SyntaxError):
    if old is None:
      return text
    raise ValueError(
      f"--config.{name}: expected a Python literal like {old!r}, got {text!r}"
    ) from None
  return tuple(value) if isinstance(old, tuple) and isinstance(value, list) else value


def override(config, name, text):
  """Sets the dotted field `name` of `config` from `text`; an unknown field is an error."""
  *parents, leaf = name.split(".")
  node = config
  for i, key in enumerate(parents):
    if key not in node:
      raise ValueError(f"--config.{name}: no field {'.'.join(parents[: i + 1])!r}")
    node = node[key]
  if leaf not in node:
    raise ValueError(f"--config.{name}: no such field (fields there: {sorted(node.keys())})")
  node[leaf] = _parse(text, node[leaf], name)
  return config


def split_overrides(args):
  """([(field, text)], [other arguments]) of a command line's `--config.FIELD=VALUE` and
  `--config.FIELD VALUE` items, as ml_collections' config_flags takes them."""
  pairs, rest, i = [], [], 0
  while i < len(args):
    item = args[i]
    if item.startswith("--config."):
      name, eq, value = item[len("--config.") :].partition("=")
      if not eq:
        if i + 1 >= len(args):
          raise ValueError(f"{item}: no value (--config.FIELD=VALUE or --config.FIELD VALUE)")
        i, value = i + 1, args[i + 1]
      pairs.append((name, value))
    else:
      rest.append(item)
    i += 1
  return pairs, rest


def apply_overrides(config, pairs):
  """`config` with each (field, text) of `split_overrides` set; an unknown field is an error."""
  for name, text in pairs:
    override(config, name, text)
  return config
