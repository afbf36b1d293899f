"""cpu_setup: nothing at import; XLA:CPU's process settings when asked, never over the user's."""

import ctypes
import json
import os
import resource
import subprocess
import sys

import pytest

from panojax import cpu_setup


def test_import_changes_nothing_in_the_process():
  probe = """
import ctypes, json, os, sys
before = os.environ.get("XLA_FLAGS")
import panojax, panojax.inference, panojax.models.panodepth, panojax.ops
import jax
print(json.dumps({"xla_flags": os.environ.get("XLA_FLAGS"), "before": before,
                  "async": jax.config.values["jax_cpu_enable_async_dispatch"],
                  "cpu_setup": "panojax.cpu_setup" in sys.modules}))
"""
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  out = subprocess.run(
    [sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True, timeout=300
  )
  state = json.loads(out.stdout.strip().splitlines()[-1])
  assert state == {"xla_flags": None, "before": None, "async": True, "cpu_setup": False}


def _glibc_trims(libc):
  """Whether a freed 128 MiB block goes back to the kernel (glibc's default: it is mmap'ed)."""
  libc.malloc.restype = ctypes.c_void_p
  libc.free.argtypes = [ctypes.c_void_p]
  n = 2**27
  for _ in range(2):
    start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block = libc.malloc(n)
    ctypes.memset(block, 1, n)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start
    libc.free(block)
  return faults >= n // 4096 // 10


@pytest.mark.skipif(cpu_setup._glibc() is None, reason="glibc's mallopt only")
def test_import_leaves_glibc_alone_and_apply_keeps_freed_memory():
  probe = f"""
import sys
sys.path.insert(0, {os.path.dirname(__file__)!r})
import panojax, panojax.inference
from panojax import cpu_setup
import test_cpu_setup as t
libc = cpu_setup._glibc()
print(t._glibc_trims(libc), cpu_setup.apply()["allocator"], t._glibc_trims(libc))
"""
  env = {k: v for k, v in os.environ.items() if k != "PANOJAX_CPU_SETUP"}
  out = subprocess.run(
    [sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True, timeout=300
  )
  assert out.stdout.split() == ["True", "True", "False"]


def test_set_xla_flags_adds_the_flag_and_keeps_other_flags(monkeypatch):
  monkeypatch.setattr(cpu_setup, "_jaxlib_version", lambda: (0, 10))
  env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
  assert cpu_setup.set_xla_flags(env)
  assert env["XLA_FLAGS"] == (
    "--xla_force_host_platform_device_count=2 --xla_cpu_experimental_ynn_fusion_type=dot"
  )
  assert cpu_setup.set_xla_flags(env)  # idempotent
  assert env["XLA_FLAGS"].count(cpu_setup.YNN_FLAG) == 1


def test_set_xla_flags_respects_the_user_and_untested_jaxlibs(monkeypatch):
  monkeypatch.setattr(cpu_setup, "_jaxlib_version", lambda: (0, 10))
  env = {"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=eltwise"}
  assert not cpu_setup.set_xla_flags(env)  # the user's choice stands
  assert env["XLA_FLAGS"] == "--xla_cpu_experimental_ynn_fusion_type=eltwise"
  for version in ((0, 9), (0, 13), None):  # an unknown flag would abort XLA
    monkeypatch.setattr(cpu_setup, "_jaxlib_version", lambda v=version: v)
    env = {}
    assert not cpu_setup.set_xla_flags(env) and "XLA_FLAGS" not in env


def test_the_installed_jaxlib_runs_a_convolution_with_the_flag():
  """The flag set_xla_flags adds for this jaxlib is one XLA knows (an unknown one aborts)."""
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PANOJAX_CPU_SETUP")}
  env["JAX_PLATFORMS"] = "cpu"
  probe = """
from panojax import cpu_setup
added = cpu_setup.set_xla_flags()
import jax, jax.numpy as jnp
y = jax.lax.conv_general_dilated(jnp.ones((1, 8, 8, 4)), jnp.ones((3, 3, 4, 2)), (1, 1), "VALID",
                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
print(added, float(y.sum()))
"""
  out = subprocess.run(
    [sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True, timeout=300
  )
  assert out.stdout.split() == ["True", str(36.0 * 36 * 2)]


def test_apply_does_nothing_when_switched_off_or_off_cpu(monkeypatch):
  calls = []
  monkeypatch.setattr(cpu_setup, "keep_freed_memory", lambda: calls.append(1) or True)
  monkeypatch.setattr(cpu_setup, "_jaxlib_version", lambda: (0, 10))
  for env in ({"PANOJAX_CPU_SETUP": "0"}, {"JAX_PLATFORMS": "cuda"}, {"JAX_PLATFORMS": "tpu"}):
    assert cpu_setup.apply(env) == {"xla_flags": False, "allocator": False}
    assert "XLA_FLAGS" not in env
  assert calls == []
  env = {"JAX_PLATFORMS": "cpu"}
  assert cpu_setup.apply(env) == {"xla_flags": True, "allocator": True} and calls == [1]


class _FakeConfig:
  def __init__(self):
    self.values = {}

  def update(self, name, value):
    self.values[name] = value


def test_keep_freed_memory_asks_glibc_then_dispatches_on_the_calling_thread():
  calls = []

  class FakeLibc:
    def __init__(self, took):
      self.took = took

    def mallopt(self, param, value):
      calls.append((param, value))
      return int(self.took)

  config = _FakeConfig()
  assert cpu_setup.keep_freed_memory(FakeLibc(True), config)
  # M_ARENA_MAX, M_MMAP_MAX, M_TRIM_THRESHOLD, M_TOP_PAD
  assert calls == [(-8, 2), (-4, 0), (-1, -1), (-2, 64 << 20)]
  assert config.values == {"jax_cpu_enable_async_dispatch": False}
  config = _FakeConfig()  # glibc refused: async dispatch stays
  assert not cpu_setup.keep_freed_memory(FakeLibc(False), config)
  assert config.values == {}
