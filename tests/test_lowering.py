"""What GPUs and TPUs get, proven from a CPU: the training step and the predictor lowered for
"cuda" and "tpu" by jax.export (no device needed), and their StableHLO inspected."""

import json
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest
from jax import export

from panojax import ops
from panojax.configs import models
from panojax.configs.tiny import get_config
from panojax.ops import winograd
from panojax.training import state as state_lib
from panojax.training import step as step_lib


def lowered_step(config, platforms):
  """The StableHLO text of `config`'s end-to-end training step lowered for `platforms`, which
  take the same kernels (one trace)."""
  graphdef, _ = state_lib.create_state(config)
  step = step_lib.make_train_step(graphdef, config)  # a fresh jit: traced anew here
  with ops.policy.target(platforms[0]):
    exp = export.export(step, platforms=platforms)(
      state_lib.abstract_state(config), state_lib.abstract_batch(config)
    )
  return exp.mlir_module()


def convolutions(text):
  """The spatial rank of every stablehlo.convolution (2 or 3)."""
  dims = re.findall(r"stablehlo\.convolution.*?dim_numbers = \[b, ([0-9, ]+), f\]", text)
  return [len(d.split(",")) for d in dims]


def callbacks(text):
  return [t for t in re.findall(r'custom_call @?"?([\w.]+)', text) if "callback" in t]


@pytest.fixture
def no_winograd(monkeypatch):
  """Tracing a Winograd transform fails: the CPU's wide-layer form is not reached."""

  def refuse(*args, **kwargs):
    raise AssertionError("a Winograd transform was traced")

  for name in dir(winograd):
    if callable(getattr(winograd, name)) and not name.startswith("_"):
      monkeypatch.setattr(winograd, name, refuse)


def test_the_training_step_lowers_for_accelerators_with_their_kernels(no_winograd):
  text = lowered_step(get_config(), ("cuda", "tpu"))
  ranks = convolutions(text)
  assert 3 in ranks and 2 in ranks  # native 3D convolutions (cost volumes), and 2D
  assert callbacks(text) == []


@pytest.mark.slow
def test_the_cpu_lowering_takes_its_own_forms():
  # The check above can tell: on the CPU the 3D convolutions are sums of 2D ones.
  assert 3 not in convolutions(lowered_step(get_config(), ("cpu",)))


@pytest.mark.slow
def test_the_paper_model_lowers_for_accelerators(no_winograd):
  c = get_config()
  c.model = models.panodepth()
  c.data.height, c.train.batch_size = 256, 8
  text = lowered_step(c, ("cuda", "tpu"))
  ranks = convolutions(text)
  assert ranks.count(3) >= 20 and callbacks(text) == []
  # Inference: the predictor's pure function, the weights an argument.
  from panojax import inference

  graphdef, variables = inference.abstract_model(c.model)
  predict = inference.Predictor(c, graphdef, variables, 0)._predict(("depth",))
  with ops.policy.target("cuda"):
    exp = export.export(jax.jit(predict), platforms=("cuda", "tpu"))(
      variables, jax.ShapeDtypeStruct((1, 256, 512, 3), jnp.float32)
    )
  text = exp.mlir_module()
  assert convolutions(text).count(3) >= 10 and callbacks(text) == []


@pytest.mark.slow
@pytest.mark.parametrize("kernels", ["xla", "cpu"])
def test_a_sharded_step_moves_no_feature_maps_between_devices(kernels):
  # 8 host devices, the batch over the `data` axis: the compiled step's only collectives are
  # all-reduces of gradients and BatchNorm statistics, none larger than a state array (a
  # feature map of one image has 8192 values per channel here). The CPU's halving sums once
  # paired rows of different examples: 3773 collectives, collective-permutes of 65536 values.
  out = subprocess.run(
    [sys.executable, "tests/eight_devices.py", kernels], capture_output=True, text=True, timeout=600
  )
  assert out.returncode == 0, out.stderr[-3000:]
  res = json.loads(out.stdout.strip().splitlines()[-1])
  ops = {op for op, _ in res["collectives"]}
  largest = max(max(sizes) for _, sizes in res["collectives"])
  assert ops == {"all-reduce"}, ops
  assert largest <= res["largest_state_leaf"] < res["activation"], res
