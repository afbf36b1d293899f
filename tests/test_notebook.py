"""examples/quickstart.ipynb is examples/quickstart.py's cells (`# %%`), and its code runs.

The notebook is generated from the script (`python -m tests.test_notebook` rewrites it), so the
two cannot drift: the default test compares them. The slow test runs the notebook's code cells
in order in a fresh process, as a kernel would (no Jupyter server needed).
"""

import json
import os
import pathlib
import subprocess
import sys

import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"
SCRIPT, NOTEBOOK = EXAMPLES / "quickstart.py", EXAMPLES / "quickstart.ipynb"


def notebook_of_script(text):
  """The nbformat-4 notebook of a `# %%` script: a `# %% [markdown]` cell's comment lines
  become Markdown, every other cell code (its `# %% title` kept as a comment)."""
  cells = []
  for chunk in text.split("# %%")[1:]:
    head, _, body = chunk.partition("\n")
    if head.strip() == "[markdown]":
      lines = [
        line[2:] if line.startswith("# ") else line.lstrip("#") for line in body.splitlines()
      ]
      cell = {"cell_type": "markdown", "metadata": {}}
    else:
      lines = ([f"#{head}"] if head.strip() else []) + body.splitlines()
      cell = {"cell_type": "code", "execution_count": None, "metadata": {}, "outputs": []}
    while lines and not lines[-1].strip():
      lines.pop()
    cell["source"] = [line + "\n" for line in lines[:-1]] + lines[-1:]
    cells.append(cell)
  return {
    "cells": cells,
    "metadata": {
      "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
      "language_info": {"name": "python"},
    },
    "nbformat": 4,
    "nbformat_minor": 4,
  }


def write_notebook():
  NOTEBOOK.write_text(json.dumps(notebook_of_script(SCRIPT.read_text()), indent=1) + "\n")


def test_the_notebook_is_the_script():
  assert json.loads(NOTEBOOK.read_text()) == notebook_of_script(SCRIPT.read_text()), (
    "examples/quickstart.ipynb is stale: python -m tests.test_notebook"
  )


RUN_CELLS = """
import json, sys
namespace = {"__name__": "__main__"}
for cell in json.load(open(sys.argv[1]))["cells"]:
  if cell["cell_type"] == "code":
    exec(compile("".join(cell["source"]), "<cell>", "exec"), namespace)
"""


@pytest.mark.slow
def test_the_notebook_runs_top_to_bottom(tmp_path):
  res = subprocess.run(
    [sys.executable, "-c", RUN_CELLS, str(NOTEBOOK)],
    cwd=tmp_path,
    env={**os.environ, "PANOJAX_WORKDIR": str(tmp_path / "run")},
    capture_output=True,
    text=True,
    timeout=900,
  )
  assert res.returncode == 0, res.stderr[-3000:]
  assert "AbsRel" in res.stdout and "same depth: True" in res.stdout, res.stdout


if __name__ == "__main__":
  write_notebook()
