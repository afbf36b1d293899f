"""TensorBoard beside metrics.jsonl: the event file holds the losses, the learning rates, the
validation metrics under both protocols and the sample panel."""

import struct

import cv2
import numpy as np
import optax
from tensorboardX.proto import event_pb2

from panojax import training
from tests import test_train


def read_events(directory):
  """Every Event of the event files under `directory` (TFRecord framing: length, CRC, data,
  CRC)."""
  events = []
  for path in sorted(directory.glob("events.out.tfevents.*")):
    data, i = path.read_bytes(), 0
    while i < len(data):
      (n,) = struct.unpack("<Q", data[i : i + 8])
      event = event_pb2.Event()
      event.ParseFromString(data[i + 12 : i + 12 + n])
      events.append(event)
      i += 12 + n + 4
  return events


def test_a_tensorboard_run_logs_losses_validation_and_a_panel(tmp_path):
  c = test_train.tiny(4)
  c.train.tensorboard = True
  training.train(c, tmp_path / "run", progress=False)
  scalars, images = {}, {}
  for event in read_events(tmp_path / "run" / "tensorboard"):
    for value in event.summary.value:
      if value.HasField("image"):
        images[(value.tag, event.step)] = value.image.encoded_image_string
      elif value.HasField("simple_value") or value.simple_value:
        scalars.setdefault(value.tag, {})[event.step] = value.simple_value
  assert sorted(scalars["train/loss"]) == [2, 4] and np.isfinite(scalars["train/loss"][4])
  assert sorted(scalars["val/metric/abs_rel"]) == [3, 4]
  assert sorted(scalars["val/median/abs_rel"]) == [3, 4]
  assert "val/coarse/metric/abs_rel" in scalars
  # The 4th update's rate (count 3) of the stereo group's own optax schedule.
  stereo = optax.exponential_decay(c.optim.lr_stereo, c.optim.decay_every, 0.5, staircase=True)
  np.testing.assert_allclose(
    scalars["train/lr_stereo"][4], stereo(3 - c.train.coarse_only_steps), rtol=1e-6
  )
  panel = cv2.imdecode(np.frombuffer(images[("val/sample", 3)], np.uint8), cv2.IMREAD_COLOR)
  assert panel.ndim == 3 and panel.std() > 0


def test_without_tensorboard_no_event_files_are_written(tmp_path):
  training.train(test_train.tiny(2), tmp_path / "run", progress=False)
  assert not (tmp_path / "run" / "tensorboard").exists()
