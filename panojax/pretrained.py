"""The models that ship inside panojax, by name: `load_predictor("panodepth-synthetic")`.

Each name maps to a model file in the package (`panojax/weights/`, listed in its models.json),
its sha256 (checked before the file is read, once per process) and its card in docs/models.md.
They load offline, from any install. `DEFAULT` is what `panojax-predict`, `panojax-render` and
`panojax-demo` use without `--checkpoint`.
"""

import dataclasses
import functools
import hashlib
import importlib.resources
import json
import pathlib


@dataclasses.dataclass(frozen=True)
class Model:
  file: str  # under panojax/weights/
  sha256: str
  summary: str  # one line: what it is and where it holds
  card: str = "docs/models.md"


def _registry() -> tuple[dict[str, Model], str | None]:
  """The packaged registry, panojax/weights/models.json ({"default": name, "models": {name:
  {file, sha256, summary}}}), written by bin/ship_model.py with each model file."""
  text = _weights() / "models.json"
  if not text.is_file():
    return {}, None
  data = json.loads(text.read_text())
  return {k: Model(**v) for k, v in data["models"].items()}, data.get("default")


def _weights() -> pathlib.Path:
  return pathlib.Path(str(importlib.resources.files("panojax") / "weights"))


MODELS, DEFAULT = _registry()  # DEFAULT: what the commands use without --checkpoint


def names() -> list[str]:
  return sorted(MODELS)


def describe() -> str:
  """One line per named model (what `panojax-predict --list-models` prints)."""
  if not MODELS:
    return "no named model ships with this install"
  return "\n".join(
    f"{name}{' (default)' if name == DEFAULT else ''}: {m.summary} [{m.card}]"
    for name, m in sorted(MODELS.items())
  )


def is_name(source: str | pathlib.Path) -> bool:
  """Whether `source` reads as a model name rather than a path: no folder separator and no
  file suffix, and nothing of that name in the working folder."""
  text = str(source)
  return not any(c in text for c in "/\\") and "." not in text and not pathlib.Path(text).exists()


def path(name: str) -> pathlib.Path:
  """The packaged file of a named model, its sha256 checked. ValueError for an unknown name
  (with the known ones) or a file that is not the one registered."""
  if name not in MODELS:
    known = ", ".join(names()) or "none ship with this install"
    raise ValueError(
      f"{name!r}: not a named model (known: {known}) nor a workdir or model file path"
    )
  model = MODELS[name]
  file = _weights() / model.file
  if not file.is_file():
    raise FileNotFoundError(f"{name}: its file {file} is missing from this install")
  if _sha256(file) != model.sha256:
    raise ValueError(f"{name}: {file} is not the registered file (sha256 differs)")
  return file


@functools.cache
def _sha256(file: pathlib.Path) -> str:
  digest = hashlib.sha256()
  with open(file, "rb") as f:
    while chunk := f.read(1 << 20):
      digest.update(chunk)
  return digest.hexdigest()
