"""Run as `python tests/two_processes_preempt.py PROCESS_ID PORT WORKDIR`, once per process of
a 2-process CPU cluster: the tiny config trains, and process 1 alone gets a SIGTERM after step
3. Both must stop at the same step, save it together and exit with preemption.EXIT_PREEMPTED;
each prints one JSON line with the step it saved."""

import json
import os
import signal
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from tests import two_processes  # noqa: E402

pid, (workdir,) = two_processes.join()

from panojax import training  # noqa: E402
from panojax.configs.tiny import get_config  # noqa: E402
from panojax.training import preemption  # noqa: E402

c = get_config()
c.train.num_steps = 40
c.train.log_every = 1
c.eval.every = 40


def signal_process_1(event, step):
  if pid == 1 and (event, step) == ("step", 3):
    os.kill(os.getpid(), signal.SIGTERM)


try:
  training.train(c, workdir, progress=False, callback=signal_process_1)
  saved = None
except preemption.Preempted as e:
  saved = e.step
print(json.dumps({"process": pid, "saved": saved}), flush=True)
sys.exit(preemption.EXIT_PREEMPTED if saved is not None else 0)
