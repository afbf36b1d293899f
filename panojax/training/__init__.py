"""Training: the train state, the pure steps, the loop, the workdir and evaluation.

from panojax.training import train
result = train(config, "runs/x")          # config: a configs/*.py get_config()
"""

from panojax.training.loop import NonFiniteLossError, RunResult, train

__all__ = ["NonFiniteLossError", "RunResult", "train"]
