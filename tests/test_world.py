"""The embedded world: deterministic scenes, exact depth from any camera centre, cameras in free
space, the families each world samples (and the transfer world's kept out of training), the
transfer split, and the camera imperfections of the training augmentation."""

import ml_collections
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from panojax import geometry
from panojax.data import pipeline, sources, synthetic
from panojax.data.world import materials, raycast, transfer, varied

NEW_WORLDS = {"varied": varied.make_scene, "transfer": transfer.make_scene}


@pytest.mark.parametrize("world", ["basic", "varied", "transfer"])
def test_scenes_are_deterministic_in_seed_and_index(world):
  def render(seed, index):
    return synthetic.SyntheticScenes(
      seed=seed, height=16, width=32, start=index, length=1, world=world
    )[0]

  a, b, other = render(3, 5), render(3, 5), render(3, 6)
  for key in ("rgb", "depth"):
    np.testing.assert_array_equal(a[key], b[key])
  assert not np.array_equal(a["depth"], other["depth"])


@settings(max_examples=12, deadline=None)
@given(
  world=st.sampled_from(sorted(NEW_WORLDS)),
  index=st.integers(0, 10_000),
  t=st.tuples(*[st.floats(-0.2, 0.2)] * 3),
)
def test_depth_is_exact_from_a_moved_camera(world, index, t):
  """Every point the reference camera sees lies on a surface: from a camera moved by t (its
  own frame), the ray towards that point hits nothing beyond it, and mostly hits it."""
  scene = NEW_WORLDS[world](1, index)
  h = 24
  _, depth = raycast.render_scene(scene, h, 2 * h)
  rot = raycast._yaw_matrix(scene.yaw)
  rays = geometry.erp_grid_np(h, 2 * h)[2].reshape(-1, 3) @ rot.T
  points = scene.camera + rays * depth.reshape(-1, 1)
  origin = scene.camera + rot @ np.asarray(t)
  to_points = points - origin
  dist = np.linalg.norm(to_points, axis=1)
  hit, _, _ = raycast.intersect(
    scene, origin.astype(np.float32), (to_points / dist[:, None]).astype(np.float32)
  )
  assert np.all(hit <= dist * (1 + 1e-4) + 1e-4)
  assert np.mean(np.abs(hit - dist) < 1e-3 * dist + 1e-4) > 0.5  # occlusion hides the rest


@pytest.mark.parametrize("world", sorted(NEW_WORLDS))
def test_cameras_stand_in_free_space_and_every_ray_hits(world):
  for index in range(25):
    scene = NEW_WORLDS[world](0, index)
    assert raycast.clearance(scene, scene.camera) >= 0.2, index
    assert 0.8 <= scene.camera[1] <= 1.9
    _, depth = raycast.render_scene(scene, 16, 32)
    assert np.all(np.isfinite(depth)) and depth.min() > 0.1, index


def test_each_world_samples_its_own_families():
  def families(make, n=40):
    seen = set()
    for i in range(n):
      seen |= set(make(2, i).family.tolist())
    return seen

  assert families(varied.make_scene) == set(materials.TRAINING)
  assert families(transfer.make_scene) == set(materials.HELD_OUT)
  scenes = [varied.make_scene(2, i) for i in range(40)]
  assert any(len(s.suns) for s in scenes) and all(s.spots is None for s in scenes)
  assert len({len(s.boxes) for s in scenes}) > 10  # layouts and furniture of many sizes
  held_out = [transfer.make_scene(2, i) for i in range(12)]
  assert all(s.spots is not None for s in held_out)
  assert any(s.round_room is not None for s in held_out)


def test_the_basic_world_is_todays_with_white_grey_light():
  scene = synthetic.make_scene(0, 0)
  assert scene.family is None and scene.ambient is None and scene.yaw == 0.0


def _data(**kw):
  cfg = ml_collections.ConfigDict(
    dict(
      name="synthetic",
      world="basic",
      seed=0,
      height=16,
      num_train=4,
      num_val=2,
      num_test=3,
      num_transfer=0,
      views=(),
      with_views=False,
    )
  )
  cfg.update(kw)
  return cfg


def test_the_transfer_split_is_the_held_out_world_whatever_the_training_world():
  for world in ("basic", "varied"):
    split = sources.synthetic_split(_data(world=world), "transfer")
    assert split.world == "transfer" and len(split) == 3  # as many as test
  assert len(sources.synthetic_split(_data(num_transfer=5), "transfer")) == 5
  assert sources.synthetic_split(_data(world="varied"), "train").world == "varied"
  with pytest.raises(ValueError, match="data.world"):
    sources.synthetic_split(_data(world="transfer"), "train")
  with pytest.raises(ValueError, match="held-out scene family"):
    sources.check_split("transfer")


def test_camera_imperfections_are_shared_by_the_views_but_noise():
  rng = np.random.default_rng(0)
  rgb = rng.uniform(size=(16, 32, 3)).astype(np.float32)
  ex = {"rgb": rgb, "views": np.stack([rgb, rgb]), "depth": np.ones((16, 32), np.float32)}
  same = pipeline.Augment(
    roll=False,
    flip=False,
    brightness=0,
    contrast=0,
    saturation=0,
    gamma=0,
    white_balance=0.2,
    blur=1.0,
    jpeg=1.0,
  )
  out = same(ex, np.random.default_rng(1))
  assert not np.allclose(out["rgb"], rgb, atol=0.02)
  for view in out["views"]:
    np.testing.assert_array_equal(view, out["rgb"])
  noisy = pipeline.Augment(
    roll=False, flip=False, brightness=0, contrast=0, saturation=0, gamma=0, noise=0.05
  )
  out = noisy(ex, np.random.default_rng(2))
  assert not np.array_equal(out["views"][0], out["rgb"])
  assert abs(float((out["views"][0] - out["rgb"]).mean())) < 0.01
  plain = pipeline.Augment()  # the defaults draw nothing new: today's augmentation
  np.testing.assert_array_equal(
    plain(ex, np.random.default_rng(3))["rgb"],
    pipeline.Augment(white_balance=0.0)(ex, np.random.default_rng(3))["rgb"],
  )


def test_training_on_the_transfer_world_is_refused():
  from panojax.configs import tiny
  from panojax.training import checks

  c = tiny.get_config("coarse")
  c.data.world = "transfer"
  with pytest.raises(ValueError, match="evaluation only"):
    checks.check_config(c)
  c.data.world = "varied"
  checks.check_config(c)
