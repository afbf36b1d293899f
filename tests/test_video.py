"""panojax-predict on an equirectangular video: a depth video of the same frame count, and
frame k's depth equal to the predictor's on frame k (decoded the same way)."""

import numpy as np

from panojax import io, predict
from panojax.data import synthetic


def tiny_predictor():
  from flax import nnx

  from panojax import inference
  from panojax.configs import tiny
  from panojax.models import panodepth

  c = tiny.get_config("coarse")
  model = panodepth.PanoDepth.from_config(c.model, rngs=nnx.Rngs(0))
  return inference.Predictor(c, *nnx.split(model), 0)


def test_a_video_gives_a_depth_video_and_each_frames_depth(tmp_path):
  scenes = synthetic.SyntheticScenes(seed=1, height=32, width=64, length=5)
  clip = tmp_path / "in" / "clip.mp4"
  with io.video_writer(clip, 10.0, (64, 32)) as write:
    for i in range(len(scenes)):
      write(scenes[i]["rgb"])
  predictor = tiny_predictor()
  opts = predict.Options(formats=("npy",), batch_size=2)  # batches of 2, 2 and 1
  report = predict.predict_files(predictor, [clip], tmp_path / "out", opts, progress=False)
  assert not report["failed"], report
  out = io.VideoReader(tmp_path / "out" / "clip_depth.mp4")
  assert out.size == (64 + 64, 32) and len(list(out)) == 5  # the frame, then its colour bar
  frames = list(io.VideoReader(clip))
  assert len(frames) == 5
  for k, frame in enumerate(frames):  # a batch of 2 compiles apart from 1: float rounding
    np.testing.assert_allclose(
      np.load(tmp_path / "out" / "clip_frames" / f"{k:06d}_depth.npy"),
      predictor(frame),
      rtol=1e-5,
      atol=1e-5,
    )
  again = predict.predict_files(predictor, [clip], tmp_path / "out", opts, progress=False)
  assert again["skipped_existing"] == [str(clip)]  # kept unless --overwrite


def test_an_unreadable_video_fails_alone(tmp_path):
  (tmp_path / "bad.mp4").write_bytes(b"not a video")
  io.write_image(tmp_path / "good.png", np.full((32, 64, 3), 100, np.uint8))
  report = predict.predict_files(
    tiny_predictor(),
    [tmp_path / "bad.mp4", tmp_path / "good.png"],
    tmp_path / "out",
    predict.Options(formats=("npy",)),
    progress=False,
  )
  assert "cannot decode video" in dict(report["failed"])[str(tmp_path / "bad.mp4")]
  assert (tmp_path / "out" / "good_depth.npy").is_file()
