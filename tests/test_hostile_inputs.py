"""Hostile images and paths for panojax-predict: decompression bombs are refused before
decoding, one bad file never stops a batch, no output escapes --out, and no two inputs write
the same output."""

import json
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest

from panojax import io, predict


def png_declaring(path, width, height):
  """A PNG whose header declares width x height over a few bytes of data."""
  small = path.with_suffix(".small.png")
  io.write_image(small, np.zeros((2, 4, 3), np.uint8))
  raw = bytearray(small.read_bytes())
  small.unlink()
  ihdr = raw[12:29]  # type + 13 data bytes
  ihdr[4:12] = struct.pack(">II", width, height)
  raw[12:29] = ihdr
  raw[29:33] = struct.pack(">I", zlib.crc32(bytes(ihdr)))
  path.write_bytes(bytes(raw))
  return path


def test_a_bomb_is_refused_by_its_header_and_opencvs_own_error_is_caught(tmp_path):
  bomb = png_declaring(tmp_path / "bomb.png", 16384, 8200)  # under OpenCV's cap, over ours
  assert io.declared_size(bomb) == (16384, 8200)
  with pytest.raises(
    io.ImageReadError, match=r"bomb.png: declares 16384x8200 pixels, above the limit"
  ):
    io.read_image(bomb)
  huge = png_declaring(tmp_path / "huge.png", 60000, 30000)  # over OpenCV's own cap
  with pytest.raises(io.ImageReadError, match=r"cannot decode image: .*huge.png"):
    io.read_image(huge, max_pixels=None)  # cv2.error, turned into the file's error


def test_padding_refuses_shapes_no_camera_makes():
  assert predict.fit_to_erp(np.zeros((10, 30, 3)), True).shape == (15, 30, 3)  # a 3:1 crop
  for shape in ((1, 100, 3), (40, 10, 3)):  # a 1-pixel strip, a portrait
    with pytest.raises(ValueError, match="not an equirectangular panorama or a crop of one"):
      predict.fit_to_erp(np.zeros(shape), True)


def test_outputs_stay_under_out_by_resolved_path_and_never_collide(tmp_path):
  (tmp_path / "in" / "a").mkdir(parents=True)
  for name in ("x.png", "x.jpg", "x_png.png", "a/y.png"):
    (tmp_path / "in" / name).write_bytes(b"")
  inputs = [tmp_path / "in" / n for n in ("x.png", "x.jpg", "x_png.png")]
  inputs += [tmp_path / "in" / "a" / ".." / "a" / "y.png", tmp_path / "in" / "a" / ".." / "x.png"]
  paths, _ = predict.collect_inputs(inputs)
  assert len(paths) == 4  # x.png given twice, once through `..`
  stems = predict.output_stems(paths)
  assert sorted(map(str, stems.values())) == ["a/y", "x_jpg", "x_png", "x_png_2"]
  assert all(".." not in s.parts for s in stems.values())
  # An output folder inside the inputs, named through `..`, is left out of them.
  out = tmp_path / "in" / "a" / ".." / "out"
  (tmp_path / "in" / "out").mkdir()
  (tmp_path / "in" / "out" / "old_depth.png").write_bytes(b"")
  found, _ = predict.collect_inputs([tmp_path / "in"], exclude=out)
  assert not any("out" in p.parts for p in found)


def test_a_batch_with_bombs_writes_the_others_in_bounded_memory(tmp_path):
  good = tmp_path / "in" / "good.png"
  io.write_image(good, np.full((32, 64, 3), 128, np.uint8))
  png_declaring(tmp_path / "in" / "bomb.png", 16384, 8200)
  png_declaring(tmp_path / "in" / "huge.png", 60000, 30000)
  code = f"""
import json, resource, sys
from flax import nnx
from panojax import inference, predict
from panojax.configs import tiny
from panojax.models import panodepth
c = tiny.get_config("coarse")
model = panodepth.PanoDepth.from_config(c.model, rngs=nnx.Rngs(0))
predictor = inference.Predictor(c, *nnx.split(model), 0)
predictor("{good}")  # compiled: the baseline
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
report = predict.predict_files(predictor, ["{tmp_path / "in"}"], "{tmp_path / "out"}", predict.Options(), progress=False)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - base
print(json.dumps({{"report": report, "peak_mib": peak}}))
"""
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
  assert out.returncode == 0, out.stderr[-3000:]
  res = json.loads(out.stdout.strip().splitlines()[-1])
  failed = dict(res["report"]["failed"])
  assert "above the limit" in failed[str(tmp_path / "in" / "bomb.png")]
  assert "declares 60000x30000" in failed[str(tmp_path / "in" / "huge.png")]
  assert (tmp_path / "out" / "good_depth.npy").is_file()
  # 16384x8200 decoded would be 400 MB as uint8 and 1.6 GB as float32: nothing near that.
  assert res["peak_mib"] < 64, res["peak_mib"]
  print(f"peak RSS above the baseline: {res['peak_mib']:.1f} MiB")


def test_a_large_8_bit_image_stays_uint8_until_its_resize(tmp_path):
  """Peak memory of predicting a 4096x2048 PNG by path: its uint8 pixels (24 MiB, twice while
  decoded) and the depth map resized back to full size, never a float32 copy of the input
  (96 MiB, and more while resized): under half of what reading it as float32 takes."""
  import tracemalloc

  from tests.test_video import tiny_predictor

  path = tmp_path / "big.png"
  rng = np.random.default_rng(0)
  io.write_image(path, rng.integers(0, 256, (2048, 4096, 3), dtype=np.uint8))
  predictor = tiny_predictor()
  predictor(np.zeros((64, 128, 3), np.uint8))  # compiled: the baseline

  def peak_mib(fn):
    tracemalloc.start()
    out = fn()
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return out, peak

  depth, peak = peak_mib(lambda: predictor(path))
  as_float, float_peak = peak_mib(lambda: predictor(io.read_image(path)))
  assert depth.shape == (2048, 4096) and np.all(np.isfinite(depth))
  assert peak < 0.5 * float_peak and peak < 150, (peak, float_peak)
  # The same depth as the float path, to uint8's rounding of the area average (what training
  # sees: its images are uint8 too).
  np.testing.assert_allclose(depth, as_float, rtol=0.02, atol=0.02)


def test_an_export_that_calls_native_code_is_refused(tmp_path):
  """A .jaxexport is a program: one whose module calls a custom call (native code: an FFI
  handler, a kernel library) that panojax's exports never hold is refused at load, by name."""
  import jax
  import jax.numpy as jnp
  from jax import export

  from panojax import inference
  from tests.test_video import tiny_predictor

  def native(images):
    out = jax.ShapeDtypeStruct(images.shape[:3], images.dtype)
    return jax.ffi.ffi_call("steal_keys", out)(images)

  spec = jax.ShapeDtypeStruct((1, 64, 128, 3), jnp.float32)
  unchecked = [export.DisabledSafetyCheck.custom_call("steal_keys")]
  bad = export.export(jax.jit(native), platforms=("cpu",), disabled_checks=unchecked)(spec)
  (tmp_path / "bad.jaxexport").write_bytes(bad.serialize())
  with pytest.raises(ValueError, match="custom calls steal_keys"):
    inference.load_predictor(tmp_path / "bad.jaxexport")
  good = tiny_predictor().export(tmp_path / "good.jaxexport", platforms=("cpu",))
  assert inference.load_predictor(good)(np.zeros((64, 128, 3), np.uint8)).shape == (64, 128)
