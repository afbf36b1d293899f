import errno
import pathlib
import shutil
import threading

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from panojax import checkpoint, packing
from tests import two_processes


def state_tree():
  rng = np.random.default_rng(0)
  return {
    "params": {
      "w": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32),
      "b": jnp.zeros((4,), jnp.float32),
      "empty": jnp.zeros((0, 2), jnp.float32),
    },
    "opt": [jnp.asarray(7, jnp.int32), jnp.asarray(rng.normal(size=(5,)), jnp.float32)],
    "step": jnp.asarray(12, jnp.uint32),
    "host": np.arange(3, dtype=np.float32),
  }


def abstract(tree):
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), tree)


def assert_same(a, b):
  assert jax.tree.structure(a) == jax.tree.structure(b)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    assert x.shape == y.shape and x.dtype == y.dtype
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_pack_unpack_round_trip():
  tree = state_tree()
  packed, layout = packing.pack(tree)
  assert sorted(packed) == ["float32", "int32", "uint32"]
  assert packed["float32"].size == 12 + 4 + 0 + 5 + 3
  assert [row[0] for row in layout] == [
    jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(tree)[0]
  ]
  back = packing.unpack(packed, layout, abstract(tree))
  assert_same(back, tree)
  assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(back))
  # A dtype with only empty leaves has no packed array (orbax refuses empty ones).
  only_empty = {"e": jnp.zeros((0,), jnp.int32), "x": jnp.ones((2,), jnp.float32)}
  packed_e, layout_e = packing.pack(only_empty)
  assert sorted(packed_e) == ["float32"]
  assert_same(packing.unpack(packed_e, layout_e, abstract(only_empty)), only_empty)


def test_unpack_names_the_leaf_that_differs():
  tree = state_tree()
  packed, layout = packing.pack(tree)
  other = dict(tree, params=dict(tree["params"], w=jnp.zeros((3, 5), jnp.float32)))
  with pytest.raises(ValueError, match=r"\['params'\]\['w'\] \(3, 5\) float32.*\(3, 4\)"):
    packing.unpack(packed, layout, abstract(other))
  with pytest.raises(ValueError, match="int32.*float32|float32.*int32"):
    packing.unpack(packed, layout, abstract(dict(tree, opt=[tree["opt"][1], tree["opt"][1]])))
  fewer = {k: v for k, v in tree.items() if k != "step"}
  with pytest.raises(ValueError, match="the model has 6 state arrays, the checkpoint 7"):
    packing.unpack(packed, layout, abstract(fewer))
  short = dict(packed, float32=packed["float32"][:-1])
  with pytest.raises(ValueError, match="packed arrays hold"):
    packing.unpack(short, layout, abstract(tree))


def test_pack_rejects_typed_prng_keys():
  with pytest.raises(TypeError, match=r"\['rng'\] is a typed PRNG key"):
    packing.pack({"rng": jax.random.key(0)})


def train_state():
  """Shaped as `nnx.state((model, optimizer))`: entry 0 the model, 1 the optimizer."""
  tree = state_tree()
  return {
    0: {"params": tree["params"], "host": tree["host"]},
    1: {"opt": tree["opt"], "step": tree["step"]},
  }


@pytest.mark.parametrize("async_save", [True, False])
def test_save_restore_and_the_interval(tmp_path, async_save):
  tree = train_state()
  ck = checkpoint.Checkpoints(tmp_path, save_every=2, async_save=async_save)
  assert not ck.save(1, tree, {"pos": 1})  # not on the interval: nothing written
  assert ck.save(2, tree, {"pos": 2})
  assert ck.save(3, tree, {"pos": 3}, force=True)
  ck.wait()
  assert sorted(ck.steps()) == [2, 3]
  assert all((tmp_path / "2" / item).exists() for item in ("model", "optimizer", "layout"))
  state, data = ck.restore(2, abstract(tree))
  assert data == {"pos": 2}
  assert_same(state, tree)
  assert_same(ck.restore_model(3, abstract(tree[0])), tree[0])  # the model item alone
  assert ck.choose() == 3 and ck.choose("2") == 2 and ck.choose("best") == 3
  ck.close()


def test_retention_keeps_the_latest_and_the_best_evaluated_only(tmp_path):
  tree = train_state()
  ck = checkpoint.Checkpoints(tmp_path, save_every=1, keep_latest=1, keep_best=1, async_save=False)
  abs_rel = {5 * k: 0.5 - 0.01 * k for k in range(1, 11)}  # evaluated every 5th step
  abs_rel[15] = 0.01  # the best, long past
  for step in range(1, 51):
    metrics = {"abs_rel": abs_rel[step]} if step in abs_rel else None
    ck.save(step, tree, {"pos": step}, metrics=metrics)
    ck.wait()
    on_disk = sorted(int(p.name) for p in tmp_path.iterdir() if p.name.isdigit())
    assert len(on_disk) <= 2 and on_disk[-1] == step, (step, on_disk)
  assert on_disk == [15, 50] and ck.best_step() == 15
  ck.close()


def test_restore_of_another_model_is_a_checkpoint_error(tmp_path):
  tree = train_state()
  ck = checkpoint.Checkpoints(tmp_path, save_every=1)
  ck.save(1, tree, {})
  other = {
    0: dict(tree[0], params=dict(tree[0]["params"], b=jnp.zeros((8,), jnp.float32))),
    1: tree[1],
  }
  with pytest.raises(
    checkpoint.CheckpointError, match=r"step 1 .*cannot be restored.*\['params'\]\['b'\] \(8,\)"
  ):
    ck.restore(1, abstract(other))
  ck.close()


def test_a_checkpoint_without_the_model_item_is_a_checkpoint_error(tmp_path):
  tree = train_state()
  ck = checkpoint.Checkpoints(tmp_path, save_every=1)
  ck.manager.save(1, args=ocp.args.Composite(data=ocp.args.JsonSave({"pos": 5})))
  ck.wait()
  with pytest.raises(checkpoint.CheckpointError, match=r"step 1 .*cannot be restored"):
    ck.restore_model(1, abstract(tree[0]))
  ck.close()


def test_two_processes_save_and_restore_a_replicated_state(tmp_path):
  results = two_processes.run("tests/two_processes_checkpoint.py", tmp_path / "ck", timeout=300)
  for i, res in enumerate(results):
    assert res["process"] == i and not res["fully_addressable"]  # the multi-process path
    assert res["w"] == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]] and res["count"] == 3
    assert res["data"] == {"position": 7}
    assert res["replicated"] and res["devices"] == 2


def no_space(monkeypatch, steps=None):
  """The checkpoints of `steps` (default: all) fail to write as on a full disk: the JSON items
  ("data", "layout"), which orbax writes with its own writer, raise ENOSPC."""
  from orbax.checkpoint._src.handlers import json_checkpoint_handler

  write = json_checkpoint_handler.JsonCheckpointHandler._save_fn

  async def full(self, x, directory):
    step = int(pathlib.Path(str(directory)).parent.name.split(".")[0])
    if steps is None or step in steps:
      raise OSError(errno.ENOSPC, "No space left on device", str(directory))
    return await write(self, x, directory)

  monkeypatch.setattr(json_checkpoint_handler.JsonCheckpointHandler, "_save_fn", full)


def test_a_full_disk_is_a_clear_error_and_the_previous_checkpoint_stays(tmp_path, monkeypatch):
  tree = train_state()
  ck = checkpoint.Checkpoints(tmp_path, save_every=1, writer=True)
  ck.save(1, tree, {"pos": 1})
  ck.wait()
  with monkeypatch.context() as m:
    no_space(m)
    with pytest.raises(
      checkpoint.CheckpointError,
      match=r"saving a checkpoint .*failed.*No space left on device.*"
      r"last complete checkpoint is step 1",
    ):
      ck.save(2, tree, {"pos": 2})
      ck.save(3, tree, {"pos": 3})  # an asynchronous failure surfaces by the next save
      ck.wait()
  ck.close()
  # close() waited for the writes that orbax left running after the first failed one
  assert not [
    t.name
    for t in threading.enumerate()
    if type(t).__module__.startswith("orbax.") and t.is_alive()
  ]
  assert any(".orbax-checkpoint-tmp" in p.name for p in tmp_path.iterdir())  # the partial one
  ck = checkpoint.Checkpoints(tmp_path, save_every=1, writer=True)  # a resumed run
  state, data = ck.restore(ck.latest_step(), abstract(tree))
  assert ck.steps() == [1] and data == {"pos": 1}
  assert_same(state, tree)
  ck.close()
  assert sorted(p.name for p in tmp_path.iterdir()) == ["1"]  # its leftovers are removed


# A refused restore leaves orbax's sibling tensorstore reads in flight: orbax runs the restore
# in `asyncio.run`, which closes its loop once the first read fails, and the reads that finish
# afterwards call `loop.call_soon_threadsafe` from tensorstore's threads on the closed loop
# ("RuntimeError: Event loop is closed", reported unraisable as "Exception ignored in: None").
# Nothing is lost: the restore was already refused with a CheckpointError.
@pytest.mark.filterwarnings(
  "ignore:Exception ignored in. None:pytest.PytestUnraisableExceptionWarning"
)
def test_every_truncated_or_missing_file_restores_exactly_or_is_a_checkpoint_error(tmp_path):
  tree = train_state()
  ck = checkpoint.Checkpoints(tmp_path / "ck", save_every=1, async_save=False)
  ck.save(1, tree, {"pos": 1})
  ck.close()
  files = sorted(
    p.relative_to(tmp_path / "ck") for p in (tmp_path / "ck").rglob("*") if p.is_file()
  )
  assert len(files) >= 10
  outcomes = {"restored": 0, "refused": 0}
  for rel in files:
    for fault in ("truncated", "missing"):
      work = tmp_path / "faulty"
      shutil.copytree(tmp_path / "ck", work)
      f = work / rel
      if fault == "truncated":
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
      else:
        f.unlink()
      ck = checkpoint.Checkpoints(work, save_every=1)
      try:
        state, data = ck.restore(1, abstract(tree))
      except checkpoint.CheckpointError as e:
        assert f"step 1 ({work / '1'}) cannot be restored" in str(e), (rel, fault, e)
        outcomes["refused"] += 1
      else:  # orbax did not need that file: then the state is exact
        assert_same(state, tree)
        assert data == {"pos": 1}
        outcomes["restored"] += 1
      finally:
        ck.close()
      shutil.rmtree(work)
  print(f"{2 * len(files)} faults: {outcomes}")
  assert outcomes["refused"] >= len(files) // 2, outcomes
