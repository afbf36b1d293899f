"""Where a run's numbers go besides metrics.jsonl: a small writer interface, and TensorBoard.

metrics.jsonl (training.workdir) is always written and is what resuming and the tools read.
`train.tensorboard = True` also writes TensorBoard event files to workdir/tensorboard/ through
tensorboardX (`pip install "panojax[tensorboard]"`): it needs no TensorFlow or PyTorch, only
protobuf, which the core already installs. Only process 0 writes.
"""

from collections.abc import Mapping

import numpy as np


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


def _flat(d, prefix=""):
  out = {}
  for k, v in d.items():
    if isinstance(v, Mapping):
      out.update(_flat(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


class TensorBoardWriter(Writer):
  """TensorBoard event files in `logdir` (tensorboardX)."""

  def __init__(self, logdir):
    try:
      from tensorboardX import SummaryWriter
    except ImportError:
      raise ImportError(
        "train.tensorboard=True needs tensorboardX: pip install 'panojax[tensorboard]'"
      ) from None
    self._writer = SummaryWriter(str(logdir))

  def scalars(self, step, values):
    for name, value in values.items():
      self._writer.add_scalar(name, float(value), int(step))
    self._writer.flush()

  def image(self, step, name, image):
    image = np.asarray(image)
    if image.dtype != np.uint8:
      image = (np.clip(image, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    self._writer.add_image(name, image, int(step), dataformats="HWC")
    self._writer.flush()

  def hparams(self, config):
    text = "\n".join(f"    {k} = {v!r}" for k, v in sorted(_flat(config).items()))
    self._writer.add_text("config", text, 0)

  def close(self):
    self._writer.close()


def make_writer(config, workdir, *, write: bool) -> Writer:
  """The run's writer: TensorBoard under workdir/tensorboard/ where config.train.tensorboard
  (and this process writes the run's files), else one that writes nothing."""
  if write and config.train.get("tensorboard", False):
    return TensorBoardWriter(workdir / "tensorboard")
  return Writer()
