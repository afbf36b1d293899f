"""The README's commands, run as a newcomer would: in a copy of the repository, in order.

Each command of the README's `bash` blocks must be listed in COMMANDS, with the extra flags
that keep it short (training runs other than the main job) or None when it is not run here
(installs, the test run itself: `.ci/run` runs those). A README command missing from COMMANDS,
or listed but gone from the README, fails the test.
"""

import pathlib
import re
import shlex
import shutil
import subprocess
import sys

import numpy as np
import pytest

from panojax import io

ROOT = pathlib.Path(__file__).resolve().parents[1]

COMMANDS = {
  'pip install -e ".[test]"': None,  # .ci/run
  "panojax-train": [],  # the main job, as it is
  "python -m pytest -q -n 2": None,  # .ci/run
  "panojax-train --config tiny --workdir /tmp/tiny": [],
  "panojax-train --config quickstart:coarse_only --workdir runs/qs_coarse": [
    "--config.train.num_steps=20"
  ],
  "panojax-train --workdir runs/lr --config.optim.lr_stereo=5e-4": [
    "--config.train.num_steps=6",
    "--config.train.coarse_only_steps=4",
  ],
  "panojax-train --workdir runs/two_stage --config.train.init_from=runs/qs_coarse "
  "--config.train.coarse_only_steps=0": ["--config.train.num_steps=2"],
  "panojax-evaluate runs/quickstart --split test --baseline constant --lat-weighted": [],
  "panojax-predict pano.png --out depth_named": [],
  "panojax-predict my_panos/ --checkpoint runs/quickstart --out depth_out "
  "--formats npy png16 exr color ply glb views panel --batch-size 4": [],
  "panojax-export runs/quickstart --step best --out quickstart.safetensors": [],
  "panojax-render pano.png --checkpoint quickstart.safetensors --translation 0 0.1 0 "
  "--out up.png": [],
  "python bin/dibr_views.py --out views.png": [],
  "python bin/bench.py --suite foundation": [],
}


def readme_commands():
  """The commands of the README's bash blocks (continuations joined, comments dropped)."""
  text = (ROOT / "README.md").read_text()
  commands = []
  for block in re.findall(r"```bash\n(.*?)```", text, re.S):
    for line in block.replace("\\\n", " ").splitlines():
      line = re.sub(r"\s+#.*$", "", line).strip()
      if line:
        commands.append(" ".join(line.split()))
  return commands


def test_the_readme_and_the_command_list_agree():
  listed = readme_commands()
  assert [c for c in listed if c not in COMMANDS] == [], "add them to COMMANDS"
  assert [c for c in COMMANDS if c not in listed] == [], "gone from the README"
  ci = (ROOT / ".ci" / "run").read_text()
  assert 'pip install -e ".[test]"' in ci and "python -m pytest -q -n 2" in ci


def fresh_copy(dest):
  """The repository's tracked files (as a clone has them) under dest."""
  files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
  for name in files.stdout.decode().split("\0"):
    if name and (ROOT / name).is_file():
      (dest / name).parent.mkdir(parents=True, exist_ok=True)
      shutil.copy2(ROOT / name, dest / name)


@pytest.mark.heavy
def test_every_readme_command_does_what_it_says(tmp_path):
  repo = tmp_path / "panojax"
  fresh_copy(repo)
  rng = np.random.default_rng(0)
  for name in ("my_panos/a/x.png", "my_panos/b/x.jpg", "pano.png"):
    (repo / name).parent.mkdir(parents=True, exist_ok=True)
    io.write_image(repo / name, rng.uniform(size=(64, 128, 3)))
  outputs = {}
  for command in readme_commands():
    extra = COMMANDS[command]
    if extra is None:
      continue
    argv = [a.replace("/tmp/tiny", str(tmp_path / "tiny")) for a in shlex.split(command)]
    # An installed command runs its module, so the copy's code is what runs.
    head = ["-m", f"panojax.cli.{argv[0][8:].replace('-', '_')}"] if argv[0] != "python" else []
    argv = [sys.executable, *head] + argv[1:] + extra
    res = subprocess.run(argv, cwd=repo, capture_output=True, text=True, timeout=1800)
    assert res.returncode == 0, (command, res.stdout[-2000:], res.stderr[-4000:])
    outputs[command] = res.stdout

  # The main job trains the quickstart and reaches what the README says (reruns: 0.102-0.111).
  summary = (repo / "runs" / "quickstart" / "summary.md").read_text()
  abs_rel = float(re.search(r"Final depth:.*?\| metric \| ([0-9.]+)", summary, re.S)[1])
  assert abs_rel < 0.125, summary
  assert summary in outputs["panojax-train"]
  assert (tmp_path / "tiny" / "summary.md").is_file()
  for run in ("qs_coarse", "lr", "two_stage"):
    assert (repo / "runs" / run / "summary.md").is_file(), run
  assert "init_from:" in outputs[next(c for c in COMMANDS if "init_from" in c)]
  assert list((repo / "runs" / "quickstart").glob("eval_test*.json"))
  assert (
    "the named model panodepth-synthetic" in outputs["panojax-predict pano.png --out depth_named"]
  )
  assert (repo / "depth_named" / "pano_depth.npy").is_file()
  for stem in ("a/x", "b/x"):  # the input tree, mirrored
    assert (repo / "depth_out" / f"{stem}_depth.npy").is_file(), stem
  assert (repo / "up.png").is_file() and (repo / "views.png").is_file()
  assert (repo / "quickstart.safetensors").is_file()
  assert (repo / "bench.json").is_file() and "| " in (repo / "bench.md").read_text()
