"""A 2-process CPU cluster (gloo collectives) for the multi-process tests: `run` starts a script
as both processes and returns what each printed; the script calls `join` first."""

import json
import os
import socket
import subprocess
import sys


def run(script, *args, timeout, returncode=0):
  """Runs `python script PROCESS_ID PORT *args` as processes 0 and 1 of one cluster; returns
  the JSON object each printed on its last line (fails the test on another exit status)."""
  with socket.socket() as s:
    s.bind(("localhost", 0))
    port = str(s.getsockname()[1])
  # No persistent compilation cache: a process that loads the executable the other one compiled
  # and cached waits in its collectives for good (seen: both processes stuck at the first
  # step's result, with the tests' cache directory in the environment).
  env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
  env["JAX_ENABLE_COMPILATION_CACHE"] = "false"
  procs = [
    subprocess.Popen(
      [sys.executable, str(script), str(i), port, *map(str, args)],
      stdout=subprocess.PIPE,
      stderr=subprocess.PIPE,
      text=True,
      env=env,
    )
    for i in range(2)
  ]
  try:
    outs = [p.communicate(timeout=timeout) for p in procs]
  finally:
    for p in procs:
      p.kill()
  for p, (_, err) in zip(procs, outs, strict=True):
    assert p.returncode == returncode, err[-3000:]
  return [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]


def join():
  """In the script: joins the cluster named by argv (PROCESS_ID PORT ...); returns
  (process id, the remaining arguments)."""
  import jax

  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  pid, port = int(sys.argv[1]), sys.argv[2]
  jax.distributed.initialize(f"localhost:{port}", num_processes=2, process_id=pid)
  return pid, sys.argv[3:]
