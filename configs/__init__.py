"""Experiment configs, `panojax.configs` (the checkout's top-level `configs/`, shipped in the
wheel under this one name): each module has get_config(arg=None) -> ml_collections.ConfigDict.

`load("tiny")` is a packaged config by name, `load("path/to/config.py:coarse_only")` runs a
file's get_config with the text after the colon (a name takes one too). A config file of your
own builds on ours with `from panojax.configs.base import base_config`.
`override(config, "train.num_steps", "200")` sets one field from command-line text, parsed as
the field's current type (what `panojax-train --config.train.num_steps=200` does).
"""

import ast
import importlib
import importlib.util
import pathlib
import pkgutil

_HELPERS = ("base", "models")  # building blocks, not configs to train


def names():
  """The packaged configs' names (what `load` takes without a path)."""
  found = (m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))
  return sorted(n for n in found if n not in _HELPERS)


def stem(spec):
  """The name of a config spec without its argument: "tiny", or a file's stem."""
  return pathlib.Path(str(spec).partition(":")[0]).stem


def load(spec):
  """The ConfigDict of "name[:arg]" (a packaged config) or "path/to/config.py[:arg]"."""
  where, _, arg = str(spec).partition(":")
  if where.endswith(".py") or "/" in where or "\\" in where:
    path = pathlib.Path(where)
    if not path.is_file():
      raise FileNotFoundError(f"--config: no config file {path}")
    module_spec = importlib.util.spec_from_file_location(f"_config_{path.stem}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
  elif where in names():
    module = importlib.import_module(f"{__name__}.{where}")
  else:
    raise FileNotFoundError(
      f"--config: no packaged config {where!r} (choose from {', '.join(names())}, "
      "or give a path to a .py file)"
    )
  if not hasattr(module, "get_config"):
    raise ValueError(f"--config: {where} has no get_config()")
  return module.get_config(arg or None)


def parse_bool(text):
  """True for true / 1 / yes, False for false / 0 / no (any case); ValueError otherwise."""
  if text.lower() in ("true", "1", "yes"):
    return True
  if text.lower() in ("false", "0", "no"):
    return False
  raise ValueError(f"expected true or false, got {text!r}")


def _parse(text, old, name):
  if isinstance(old, bool):
    try:
      return parse_bool(text)
    except ValueError as e:
      raise ValueError(f"--config.{name}: {e}") from None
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
