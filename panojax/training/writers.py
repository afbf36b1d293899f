"""Where a run's numbers go besides metrics.jsonl: a small writer interface, and TensorBoard.

metrics.jsonl (`panojax.workdir`) is always written and is what resuming and the tools read.
`train.tensorboard = True` also writes TensorBoard event files to workdir/tensorboard/ through
tensorboardX (`pip install "panojax[tensorboard]"`): it needs no TensorFlow or PyTorch, only
protobuf, which the core already installs. Only process 0 writes.
"""

from collections.abc import Mapping

import numpy as np

from panojax.workdir import flat_keys


class Writer:
  """The interface: scalars per step, images [H, W, 3] (uint8 or float in [0, 1]), and the
  run's hyperparameters once. The base class writes nothing."""

  def scalars(self, step: int, values: Mapping[str, float]) -> None:
    pass

  def image(self, step: int, name: str, image: np.ndarray) -> None:
    pass

  def hparams(self, config: Mapping) -> None:
    pass

  def close(self) -> None:
    pass


class TensorBoardWriter(Writer):
  """TensorBoard event files in `logdir`: tensorboardX's FileWriter and summary protos; images
  are PNGs encoded by OpenCV (tensorboardX's own image path needs Pillow)."""

  def __init__(self, logdir):
    try:
      from tensorboardX import FileWriter, summary
      from tensorboardX.proto.summary_pb2 import Summary
    except ImportError:
      raise ImportError(
        "train.tensorboard=True needs tensorboardX: pip install 'panojax[tensorboard]'"
      ) from None
    self._files, self._summary, self._proto = FileWriter(str(logdir)), summary, Summary

  def scalars(self, step: int, values: Mapping[str, float]) -> None:
    for name, value in values.items():
      self._files.add_summary(self._summary.scalar(name, float(value)), int(step))
    self._files.flush()

  def image(self, step: int, name: str, image: np.ndarray) -> None:
    import cv2

    image = np.asarray(image)
    if image.dtype != np.uint8:
      image = (np.clip(image, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))  # RGB -> BGR
    if not ok:
      raise ValueError(f"TensorBoard image {name}: cannot encode an array {image.shape}")
    h, w, c = image.shape
    encoded = self._proto.Image(height=h, width=w, colorspace=c, encoded_image_string=png.tobytes())
    self._files.add_summary(
      self._proto(value=[self._proto.Value(tag=name, image=encoded)]), int(step)
    )
    self._files.flush()

  def hparams(self, config: Mapping) -> None:
    text = "\n".join(f"    {k} = {v!r}" for k, v in sorted(flat_keys(config).items()))
    self._files.add_summary(self._summary.text("config", text), 0)

  def close(self) -> None:
    self._files.close()


def make_writer(config, workdir, *, write: bool) -> Writer:
  """The run's writer: TensorBoard under workdir/tensorboard/ where config.train.tensorboard
  (and this process writes the run's files), else one that writes nothing."""
  if write and config.train.get("tensorboard", False):
    return TensorBoardWriter(workdir / "tensorboard")
  return Writer()
