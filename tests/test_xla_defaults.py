"""panojax's XLA:CPU defaults: added before the backend starts, never over the user's flags."""

import ctypes
import os
import resource

import pytest

from panojax import xla_defaults


def test_import_asks_for_ynn_dot_fusion_in_this_process():
  # conftest imports jax but computes nothing before panojax is imported: the flag is in effect.
  version = xla_defaults._jaxlib_version()
  tested = version is not None and xla_defaults._TESTED[0] <= version < xla_defaults._TESTED[1]
  wanted = tested and not xla_defaults._turned_off(os.environ)
  if wanted:
    assert xla_defaults.ynn_requested()
    assert f"{xla_defaults.YNN_FLAG}=dot" in os.environ["XLA_FLAGS"]


def test_apply_adds_the_flag_and_keeps_other_flags(monkeypatch):
  monkeypatch.setattr(xla_defaults, "_jaxlib_version", lambda: (0, 10))
  env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
  assert xla_defaults.apply(env)
  assert env["XLA_FLAGS"] == ("--xla_force_host_platform_device_count=2 "
                              "--xla_cpu_experimental_ynn_fusion_type=dot")
  assert xla_defaults.apply(env)                      # idempotent
  assert env["XLA_FLAGS"].count(xla_defaults.YNN_FLAG) == 1


def test_apply_respects_the_user_and_untested_jaxlibs(monkeypatch):
  monkeypatch.setattr(xla_defaults, "_jaxlib_version", lambda: (0, 10))
  env = {"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=eltwise"}
  assert not xla_defaults.apply(env)                  # the user's choice stands
  assert env["XLA_FLAGS"] == "--xla_cpu_experimental_ynn_fusion_type=eltwise"
  env = {"PANOJAX_XLA_DEFAULTS": "0"}
  assert not xla_defaults.apply(env) and "XLA_FLAGS" not in env
  for version in ((0, 9), (0, 11), None):             # an unknown flag would abort XLA
    monkeypatch.setattr(xla_defaults, "_jaxlib_version", lambda v=version: v)
    env = {}
    assert not xla_defaults.apply(env) and "XLA_FLAGS" not in env
  assert xla_defaults.ynn_requested({"XLA_FLAGS": "--xla_cpu_experimental_ynn_fusion_type=+dot"})


def _minor_faults():
  return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


@pytest.mark.skipif(xla_defaults._glibc() is None, reason="glibc's mallopt only")
def test_import_keeps_freed_memory_so_a_second_large_buffer_does_not_fault_again():
  if xla_defaults._turned_off(os.environ, "PANOJAX_KEEP_FREED_MEMORY"):
    pytest.skip("panojax's process defaults are turned off")
  libc = xla_defaults._glibc()
  libc.malloc.restype = ctypes.c_void_p
  libc.free.argtypes = [ctypes.c_void_p]
  n = 2**27                          # 128 MiB: glibc would mmap it and unmap it on free
  for _ in range(2):                 # (numpy's large arrays ask for huge pages: raw malloc here)
    start = _minor_faults()
    block = libc.malloc(n)
    ctypes.memset(block, 1, n)
    faults = _minor_faults() - start
    libc.free(block)
  assert faults < n // 4096 // 10, faults      # glibc's default: one fault per 4 KiB page


class _FakeConfig:
  def __init__(self):
    self.values = {}

  def update(self, name, value):
    self.values[name] = value


def test_keep_freed_memory_asks_glibc_and_respects_the_switch():
  calls = []

  class FakeLibc:
    def mallopt(self, param, value):
      calls.append((param, value))
      return 1

  assert xla_defaults.keep_freed_memory({}, FakeLibc(), _FakeConfig())
  # M_ARENA_MAX, M_MMAP_MAX, M_TRIM_THRESHOLD, M_TOP_PAD
  assert calls == [(-8, 2), (-4, 0), (-1, -1), (-2, 64 << 20)]
  calls.clear()
  for switch in ("PANOJAX_XLA_DEFAULTS", "PANOJAX_KEEP_FREED_MEMORY"):
    config = _FakeConfig()
    assert not xla_defaults.keep_freed_memory({switch: "0"}, FakeLibc(), config)
    assert config.values == {}                         # dispatch left alone too
  assert calls == []


def test_import_runs_computations_on_the_calling_thread():
  import jax
  if xla_defaults._turned_off(os.environ, "PANOJAX_KEEP_FREED_MEMORY") or (
      xla_defaults._glibc() is None):
    pytest.skip("panojax's process defaults are off here")
  assert jax.config.values["jax_cpu_enable_async_dispatch"] is False


def test_keep_freed_memory_dispatches_on_the_calling_thread_with_two_arenas_only():
  class FakeLibc:
    def __init__(self, took):
      self.took = took

    def mallopt(self, param, value):
      return int(self.took)

  config = _FakeConfig()
  assert xla_defaults.keep_freed_memory({}, FakeLibc(True), config)
  assert config.values == {"jax_cpu_enable_async_dispatch": False}
  config = _FakeConfig()                               # glibc refused: async dispatch stays
  assert not xla_defaults.keep_freed_memory({}, FakeLibc(False), config)
  assert config.values == {}
