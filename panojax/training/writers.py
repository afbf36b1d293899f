"""Where a training run reports: `RunReport` (metrics.jsonl, the printed lines or a progress
bar, and an optional `Writer`), and the writers: TensorBoard, or none.

metrics.jsonl (`panojax.workdir`) is always written and is what resuming and the tools read.
`train.tensorboard = True` also writes TensorBoard event files to workdir/tensorboard/ through
tensorboardX (`pip install "panojax[tensorboard]"`): it needs no TensorFlow or PyTorch, only
protobuf, which the core already installs. Only process 0 writes.
"""

import json
import os
import pathlib
import time
from collections.abc import Mapping

import ml_collections
import numpy as np

from panojax import io
from panojax import workdir as wd
from panojax.training.evaluation import summary_line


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

  def __init__(self, logdir: str | pathlib.Path):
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
    png = io.encode_png(image)
    h, w, c = np.shape(image)
    encoded = self._proto.Image(height=h, width=w, colorspace=c, encoded_image_string=png)
    self._files.add_summary(
      self._proto(value=[self._proto.Value(tag=name, image=encoded)]), int(step)
    )
    self._files.flush()

  def hparams(self, config: Mapping) -> None:
    text = "\n".join(f"    {k} = {v!r}" for k, v in sorted(wd.flat_keys(config).items()))
    self._files.add_summary(self._summary.text("config", text), 0)

  def close(self) -> None:
    self._files.close()


def make_writer(config: ml_collections.ConfigDict, workdir: pathlib.Path, *, write: bool) -> Writer:
  """The run's writer: TensorBoard under workdir/tensorboard/ where config.train.tensorboard
  (and this process writes the run's files), else one that writes nothing."""
  if write and config.train.get("tensorboard", False):
    return TensorBoardWriter(workdir / "tensorboard")
  return Writer()


class RunReport:
  """A training run's reporting: metrics.jsonl (`workdir.open_log`, kept up to step `start`),
  `make_writer`'s writer, the samples/ panels, and a tqdm bar (`progress`) or plain printed
  lines. A process that does not `write` (not process 0) writes and prints nothing."""

  def __init__(
    self,
    config: ml_collections.ConfigDict,
    workdir: str | pathlib.Path,
    start: int,
    total: int,
    *,
    write: bool,
    progress: bool,
  ):
    self.workdir, self.write = pathlib.Path(workdir), write
    self.log = (
      wd.open_log(self.workdir / "metrics.jsonl", start) if write else open(os.devnull, "w")
    )
    self.writer = make_writer(config, self.workdir, write=write)
    self.writer.hparams(config.to_dict())
    self.bar = None
    if progress and write:
      from tqdm import tqdm

      self.bar = tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
    self.total = total
    self._since = (time.perf_counter(), start)  # the rate's start: time and step

  def say(self, line: str) -> None:
    if self.write:
      (self.bar.write if self.bar is not None else print)(line)

  def _record(self, rec: dict) -> None:
    self.log.write(json.dumps(rec) + "\n")
    self.log.flush()

  def train(self, step: int, metrics: Mapping, *, skipped: int, stage: str, rates: Mapping) -> dict:
    """Logs the metrics of step `step` (host floats) with the steps/s since the last log;
    returns the record."""
    now = time.perf_counter()
    rate = (step - self._since[1]) / max(now - self._since[0], 1e-9)
    self._since = (now, step)
    rec = {
      "kind": "train",
      "step": step,
      "steps_per_s": rate,
      "skipped_total": skipped,
      "stage": stage,
      **{k: float(v) for k, v in metrics.items()},
    }
    self._record(rec)
    self.writer.scalars(
      step,
      {**{f"train/{k}": v for k, v in metrics.items()}, "train/steps_per_s": rate}
      | {f"train/lr_{k}": v for k, v in rates.items()},
    )
    if self.bar is not None:
      self.bar.set_postfix(loss=f"{rec['loss']:.4f}", sps=f"{rate:.2f}")
    elif self.write:
      print(f"step {step}/{self.total}: loss {rec['loss']:.4f}, {rate:.2f} steps/s", flush=True)
    return rec

  def evaluation(self, res: dict, panel: np.ndarray | None) -> None:
    """Logs an evaluation record (`res`: "step", "seconds" and the averaged metrics) and its
    panel of the first batch, if any."""
    step = res["step"]
    self._record(wd.jsonable(res))
    self.say(summary_line(res))
    self.writer.scalars(step, {f"val/{k}": v for k, v in res.items() if "/" in k})
    if panel is not None and self.write:
      io.write_image(self.workdir / "samples" / f"step_{step:07d}.png", panel)
      self.writer.image(step, "val/sample", panel)

  def advance(self) -> None:
    if self.bar is not None:
      self.bar.update(1)

  def close(self) -> None:
    if self.bar is not None:
      self.bar.close()
    self.log.close()
    self.writer.close()
