import json
import os
import pathlib
import subprocess
import sys

import cv2
import jax
import numpy as np
import pytest

from panojax import inference, io, predict, training
from panojax.configs.tiny import get_config
from panojax.data import sources
from panojax.training import evaluation
from panojax.training import state as state_lib


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  wd = tmp_path_factory.mktemp("infer") / "run"
  c = get_config()
  c.train.num_steps = 2
  training.train(c, wd, progress=False)
  return wd


@pytest.fixture(scope="module")
def predictor(workdir):
  return inference.load_predictor(workdir)


def read_ply(path):
  """(points [N, 3] float32, colours [N, 3] uint8 or None) of a PLY written by `write_ply`."""
  raw = pathlib.Path(path).read_bytes()
  end = raw.index(b"end_header\n") + len(b"end_header\n")
  header = raw[:end].decode("ascii").splitlines()
  if "format binary_little_endian 1.0" not in header:
    raise ValueError(f"{path}: only binary little-endian PLY is supported")
  n = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
  has_colour = "property uchar red" in header
  fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
  if has_colour:
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
  data = np.frombuffer(raw[end:], dtype=fields, count=n)
  pts = np.stack([data["x"], data["y"], data["z"]], -1)
  cols = np.stack([data["red"], data["green"], data["blue"]], -1) if has_colour else None
  return pts, cols


def _images(n=2, h=64):
  rng = np.random.default_rng(0)
  return rng.uniform(size=(n, h, 2 * h, 3)).astype(np.float32)


def test_the_summary_names_the_split_that_chose_the_checkpoint(workdir):
  assert (
    "chosen (`best`) on the validation split: synthetic scenes 16-19, disjoint from the "
    "train and test scenes"
  ) in (workdir / "summary.md").read_text()


def test_single_batch_uint8_and_compile_once(predictor):
  images = _images()
  batch = predictor(images)
  assert batch.shape == (2, 64, 128) and batch.dtype == np.float32
  traces = predictor.fn._cache_size()
  single = predictor(images[0])
  np.testing.assert_allclose(single, batch[0], rtol=1e-4, atol=1e-4)
  u8 = np.round(images * 255).astype(np.uint8)
  np.testing.assert_allclose(predictor(u8), predictor(u8.astype(np.float32) / 255), atol=1e-5)
  predictor(images)
  assert predictor.fn._cache_size() == traces + 1  # the single-image shape compiled once, no more
  assert np.all(batch >= predictor.d_min) and np.all(batch <= predictor.d_max)
  with pytest.raises(ValueError, match=r"float values in \[0, 255\]; the model takes RGB in"):
    predictor(u8.astype(np.float32))  # 0-255 floats gave a silently wrong depth


def test_evaluate_workdir_matches_the_predictor_and_writes_its_files(workdir, predictor, tmp_path):
  # 3 images in batches of 2: the short last batch is padded for the step and cut back.
  res = evaluation.evaluate_workdir(
    workdir,
    max_images=3,
    save_predictions=True,
    lat_weighted=True,
    baseline="constant",
    out=tmp_path,
  )
  assert res["num_images"] == 3 and res["constant"]["num_images"] == 3
  c = get_config()
  val = sources.make_source(c.data, "val")
  exs = [val[i] for i in range(3)]
  pred = predictor(np.stack([ex["rgb"] for ex in exs]))
  abs_rel, lat_abs_rel = [], []
  lat = np.pi / 2 - np.pi * (np.arange(64) + 0.5) / 64
  cos_lat = np.broadcast_to(np.cos(lat)[:, None], (64, 128))
  for i, ex in enumerate(exs):
    np.testing.assert_allclose(
      np.load(tmp_path / "predictions" / f"{i:05d}_depth.npy"), pred[i], rtol=1e-4, atol=1e-4
    )
    assert (tmp_path / "predictions" / f"{i:05d}_panel.png").is_file()
    gt = ex["depth"].astype(np.float64)
    valid = (gt > c.eval.d_min) & (gt <= c.eval.d_max) & ex["mask"].astype(bool)
    err = np.abs(pred[i][valid] - gt[valid]) / gt[valid]
    abs_rel.append(np.mean(err))
    lat_abs_rel.append(np.sum(err * cos_lat[valid]) / np.sum(cos_lat[valid]))
  np.testing.assert_allclose(res["metric/abs_rel"], np.mean(abs_rel), rtol=1e-4)
  np.testing.assert_allclose(res["lat/metric/abs_rel"], np.mean(lat_abs_rel), rtol=1e-4)
  # Any predictor scores the same way, in batches with a short last one.
  scored = evaluation.predictor_metrics(predictor, val, c.eval, max_images=3, batch_size=2)
  assert scored["num_images"] == 3
  for key in ("metric/abs_rel", "median/abs_rel", "median/delta1"):
    np.testing.assert_allclose(scored[key], res[key], rtol=1e-4)
  assert "latitude-weighted" in res["table"] and np.isfinite(res["lat/median/rmse"])
  saved = json.loads((tmp_path / "eval_val.json").read_text())
  assert saved["metric/abs_rel"] == res["metric/abs_rel"] and "table" in saved
  assert "constant" in res["table"] and res["constant"]["value_m"] > 0
  # An earlier evaluation's files are not replaced silently (it overwrote them).
  with pytest.raises(FileExistsError, match=r"eval_val.json exists .*--overwrite"):
    evaluation.evaluate_workdir(workdir, max_images=1, out=tmp_path)
  assert json.loads((tmp_path / "eval_val.json").read_text()) == saved
  assert not list(tmp_path.glob(".*partial*"))  # no temporary left behind
  with pytest.raises(ValueError, match="unknown keys"):  # a misspelt key did nothing
    evaluation.evaluate_workdir(
      workdir, data_overrides={"nmae": "stanford2d3d"}, out=tmp_path, overwrite=True
    )
  for bad in ({"batch_size": 0}, {"max_images": 0}):
    with pytest.raises(ValueError, match=next(iter(bad))):
      evaluation.evaluate_workdir(workdir, out=tmp_path, overwrite=True, **bad)


def test_other_resolutions_in_and_out(predictor):
  big = _images(1, 128)[0]
  depth = predictor(big)
  assert depth.shape == (128, 256)
  out = predictor(big, outputs=("depth", "coarse", "levels", "synth", "confidence"))
  assert out["coarse"].shape == (128, 256) and out["confidence"].shape == (128, 256)
  assert [lv.shape for lv in out["levels"]] == [(128, 256)] * 2
  assert out["synth"].shape == (3, 128, 256, 3)
  with pytest.raises(ValueError, match="W == 2H"):
    predictor(np.zeros((64, 100, 3), np.float32))
  with pytest.raises(ValueError, match="outputs"):
    predictor(big, outputs=("nope",))


def test_pure_function_and_export_round_trip(predictor, tmp_path):
  images = _images(1)
  direct = np.asarray(predictor.fn(predictor.variables, images))
  np.testing.assert_allclose(direct, predictor(images), rtol=1e-5, atol=1e-5)
  path = predictor.export(tmp_path / "model.jaxexport")  # for the CPU, CUDA and TPU
  lowered = jax.export.deserialize(bytearray(path.read_bytes()))
  assert lowered.platforms == ("cpu", "cuda", "tpu")
  assert "stablehlo.case" in lowered.mlir_module()  # the CPU's kernels and the others'
  exported = inference.load_predictor(path)
  assert isinstance(exported, inference.Predictor) and exported.fixed_batch == 1
  # Weights become constants of the exported program, so XLA fuses differently: float noise.
  np.testing.assert_allclose(exported(images), direct, rtol=1e-4, atol=1e-4)
  # The same resizing and batching as the workdir's predictor: any size, any count.
  big = _images(3, 128)
  np.testing.assert_allclose(exported(big), predictor(big), rtol=1e-4, atol=1e-4)
  with pytest.raises(ValueError, match=r"outputs: \['coarse'\] not available"):
    exported(images, outputs=("depth", "coarse"))
  with pytest.raises(ValueError, match="batches of 1 only"):
    exported(big, batch_size=2)
  (tmp_path / "cut.jaxexport").write_bytes(path.read_bytes()[:100])
  with pytest.raises(ValueError, match="cut.jaxexport: not a model written by Predictor.export"):
    inference.load_exported(tmp_path / "cut.jaxexport")


def test_predictor_holds_the_model_alone_and_imports_no_training_code(predictor):
  paths = [
    jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(predictor.variables)[0]
  ]
  assert paths and not any("opt_state" in p or "step" in p.split(".")[0] for p in paths)
  n_model = len(jax.tree.leaves(inference.abstract_model(predictor.config.model)[1]))
  assert len(paths) == n_model
  probe = (
    "import sys, panojax.inference; "
    "print(sorted(m for m in sys.modules if m.startswith('panojax.training')))"
  )
  out = subprocess.run(
    [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=300
  )
  assert out.stdout.strip() == "[]", out.stdout


def test_missing_checkpoint_is_a_clear_error(tmp_path):
  with pytest.raises(FileNotFoundError, match="not a panojax workdir"):
    inference.load_predictor(tmp_path)


def test_checkpoint_step_choices_are_checked(workdir, predictor):
  assert predictor.step == 2  # the latest
  for bad, match in (
    ("abc", "expected 'latest', 'best' or a step number, got 'abc'"),
    (999, r"999 is not among the checkpoints \[2\]"),
    ("999", r"999 is not among the checkpoints \[2\]"),
    (1.5, "got 1.5"),
  ):
    with pytest.raises(ValueError, match=match):
      inference.load_model(workdir, bad)
  # The whole train state (what train.init_from warm-starts from): the same model variables.
  _, _, state, step = state_lib.load_state(workdir, "2")
  assert step == 2
  for a, b in zip(jax.tree.leaves(state[0]), jax.tree.leaves(predictor.variables), strict=True):
    np.testing.assert_array_equal(a, b)


def test_evaluate_cli_rejects_bad_data_overrides_before_loading(workdir):
  for data, msg in (
    ("{bad", "argument --data: not valid JSON"),
    ("[1]", "argument --data: need a JSON object"),
  ):
    res = subprocess.run(
      [sys.executable, "bin/evaluate.py", str(workdir), "--data", data],
      capture_output=True,
      text=True,
      timeout=60,
    )
    assert res.returncode == 2 and msg in res.stderr, res.stderr[-2000:]
  for args, code, msg in (
    (["--config.data.nmae", "x"], 2, "no such field"),
    (["--config.train.num_steps=3"], 2, "takes --config.data.FIELD overrides only"),
    (["--config.data.num_test=-"], 2, "expected an integer"),
  ):
    res = subprocess.run(
      [sys.executable, "bin/evaluate.py", str(workdir), *args],
      capture_output=True,
      text=True,
      timeout=60,
    )
    assert res.returncode == code and msg in res.stderr, res.stderr[-2000:]


def test_evaluate_cli_takes_config_data_overrides(workdir, tmp_path):
  res = subprocess.run(
    [
      sys.executable,
      "bin/evaluate.py",
      str(workdir),
      "--split",
      "test",
      "--out",
      str(tmp_path),
      "--config.data.num_test",
      "2",
      "--max-images",
      "2",
    ],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert res.returncode == 0, res.stderr[-2000:]
  assert json.loads((tmp_path / "eval_test.json").read_text())["num_images"] == 2


def test_ply_and_depth_file_round_trips(tmp_path):
  rng = np.random.default_rng(1)
  pts = rng.normal(size=(50, 3)).astype(np.float32)
  cols = rng.integers(0, 256, (50, 3)).astype(np.uint8)
  io.write_ply(tmp_path / "a.ply", pts, cols)
  p2, c2 = read_ply(tmp_path / "a.ply")
  np.testing.assert_array_equal(p2, pts)
  np.testing.assert_array_equal(c2, cols)
  d = rng.uniform(0.3, 9, (8, 16)).astype(np.float32)
  np.save(tmp_path / "d.npy", d)
  np.testing.assert_array_equal(io.read_depth(tmp_path / "d.npy"), d)
  io.write_exr_depth(tmp_path / "d.exr", d)
  np.testing.assert_array_equal(io.read_depth(tmp_path / "d.exr"), d)
  io.write_depth_png(tmp_path / "d.png", d)
  np.testing.assert_allclose(io.read_depth(tmp_path / "d.png"), d, atol=5e-4)


def test_predict_files_with_the_default_formats(predictor, tmp_path):
  # Depth alone (npy + color, the CLI's default): the predictor returns the map itself, not a
  # dict; this crashed with an IndexError on every image.
  io.write_image(tmp_path / "pano.png", _images(1)[0])
  report = predict.predict_files(
    predictor, [tmp_path / "pano.png"], tmp_path / "out", predict.Options(), progress=False
  )
  assert report["failed"] == [] and len(report["written"]) == 2
  np.testing.assert_allclose(
    np.load(tmp_path / "out" / "pano_depth.npy"),
    predictor(io.read_image(tmp_path / "pano.png")),
    rtol=1e-5,
    atol=1e-5,
  )
  assert (tmp_path / "out" / "pano_depth_color.png").is_file()
  # A format added later is written; the existing files are kept (the image was skipped).
  before = (tmp_path / "out" / "pano_depth.npy").stat().st_mtime_ns
  report = predict.predict_files(
    predictor,
    [tmp_path / "pano.png"],
    tmp_path / "out",
    predict.Options(formats=("npy", "color", "ply")),
    progress=False,
  )
  assert report["written"] == [str(tmp_path / "out" / "pano.ply")]
  assert report["skipped_existing"] == [] and report["failed"] == []
  assert (tmp_path / "out" / "pano_depth.npy").stat().st_mtime_ns == before
  # A folder or a glob that gives no image is a failure, not a silent "0 failed".
  (tmp_path / "empty").mkdir()
  report = predict.predict_files(
    predictor,
    [tmp_path / "empty", str(tmp_path / "*.jpeg")],
    tmp_path / "out",
    predict.Options(),
    progress=False,
  )
  assert report["written"] == [] and [r for _, r in report["failed"]] == [
    "a folder with no images (.png, .jpg, .jpeg, .bmp, .tif, .tiff, .webp)",
    "no files match this pattern",
  ]


def test_predict_mirrors_the_input_tree_so_outputs_never_collide(predictor, tmp_path):
  # By file stem alone, a/x.png and b/x.jpg collided: the second was skipped and only counted.
  images = _images(3)
  for name, im in zip(("a/x.png", "b/x.jpg", "b/x.png"), images, strict=True):
    io.write_image(tmp_path / "in" / name, im)
  out = tmp_path / "in" / "depth"  # inside the input folder: not read back as input
  io.write_image(out / "old_color.png", images[0])
  io.write_image(tmp_path / "in" / ".cache" / "y.png", images[0])  # hidden: left alone
  report = predict.predict_files(
    predictor, [tmp_path / "in"], out, predict.Options(formats=("npy",)), progress=False
  )
  assert report["failed"] == [] and report["skipped_existing"] == []
  assert sorted(report["written"]) == [
    str(out / "a" / "x_depth.npy"),
    str(out / "b" / "x_jpg_depth.npy"),
    str(out / "b" / "x_png_depth.npy"),
  ]
  for src, dst in (("a/x.png", "a/x"), ("b/x.jpg", "b/x_jpg"), ("b/x.png", "b/x_png")):
    np.testing.assert_allclose(
      np.load(out / f"{dst}_depth.npy"),
      predictor(io.read_image(tmp_path / "in" / src)),
      rtol=1e-5,
      atol=1e-5,
    )
  assert not list(out.rglob(".*partial*"))


def test_odd_inputs_are_predicted_or_refused_by_name(predictor, tmp_path):
  """Inputs a user's folders hold: a 1x2 image, 16-bit, grayscale and RGBA PNGs are predicted;
  an empty folder, a folder of non-images and an undecodable file are refused by name."""
  import cv2

  good = tmp_path / "good"
  good.mkdir()
  rng = np.random.default_rng(3)
  cv2.imwrite(str(good / "tiny.png"), rng.integers(0, 255, (1, 2, 3), dtype=np.uint8))
  cv2.imwrite(str(good / "deep.png"), rng.integers(0, 65535, (64, 128, 3), dtype=np.uint16))
  cv2.imwrite(str(good / "gray.png"), rng.integers(0, 255, (32, 64), dtype=np.uint8))
  cv2.imwrite(str(good / "rgba.png"), rng.integers(0, 255, (64, 128, 4), dtype=np.uint8))
  (tmp_path / "empty").mkdir()
  (tmp_path / "notes").mkdir()
  (tmp_path / "notes" / "readme.txt").write_text("not an image")
  (tmp_path / "broken.png").write_bytes(b"\x89PNG cut")
  report = predict.predict_files(
    predictor,
    [good, tmp_path / "empty", tmp_path / "notes", tmp_path / "broken.png"],
    tmp_path / "out",
    predict.Options(formats=("npy",)),
    progress=False,
  )
  failed = dict(report["failed"])
  assert sorted(failed) == sorted(
    str(p) for p in (tmp_path / "empty", tmp_path / "notes", tmp_path / "broken.png")
  )
  assert "a folder with no images" in failed[str(tmp_path / "notes")]
  assert "cannot decode image" in failed[str(tmp_path / "broken.png")]
  for name, shape in (
    ("tiny", (1, 2)),
    ("deep", (64, 128)),
    ("gray", (32, 64)),
    ("rgba", (64, 128)),
  ):
    depth = np.load(tmp_path / "out" / "good" / f"{name}_depth.npy")
    assert depth.shape == shape and np.all(np.isfinite(depth)) and np.all(depth > 0), name


def test_writes_are_atomic(tmp_path, monkeypatch):
  target = tmp_path / "d" / "x.png"
  io.write_image(target, np.zeros((4, 8, 3)))
  before = target.read_bytes()
  monkeypatch.setattr(io.cv2, "imwrite", lambda path, a: False)  # e.g. a full disk
  with pytest.raises(OSError, match="could not write image"):
    io.write_image(target, np.ones((4, 8, 3)))
  assert target.read_bytes() == before and sorted(p.name for p in target.parent.iterdir()) == [
    "x.png"
  ]

  def cut(*args, **kwargs):
    raise OSError(28, "No space left on device")

  monkeypatch.setattr(io.np, "save", cut)
  with pytest.raises(OSError, match="No space left"):
    io.write_npy(tmp_path / "d" / "x.npy", np.zeros(3))
  assert sorted(p.name for p in target.parent.iterdir()) == ["x.png"]


def test_predict_options_are_checked_before_the_checkpoint_is_loaded(tmp_path):
  for bad, match in (
    ({"formats": ("npy", "jpg")}, r"formats: unknown \['jpg'\]"),
    ({"formats": ()}, "formats: none given"),
    ({"ply_stride": 0}, "ply_stride: need >= 1"),
    ({"ply_max_depth": -1.0}, "ply_max_depth: need > 0"),
    ({"cmap": "rainbow"}, "cmap: expected one of"),
    ({"png16_scale": 100}, r"png16_scale: expected one of \(1000, 512, 4000\)"),
    ({"batch_size": 0}, "batch_size: need >= 1"),
  ):
    with pytest.raises(ValueError, match=match):
      predict.Options(**bad)
  # The CLI reports it as a usage error (exit 2), before it looks for the checkpoint.
  res = subprocess.run(
    [
      sys.executable,
      "bin/predict.py",
      "x.png",
      "--checkpoint",
      str(tmp_path / "no_run"),
      "--out",
      str(tmp_path),
      "--formats",
      "jpg",
    ],
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert res.returncode == 2 and "formats: unknown ['jpg']" in res.stderr, res.stderr[-2000:]
  # A model that cannot be loaded is one line naming the file, not a traceback.
  (tmp_path / "bad.safetensors").write_bytes(b"not a model")
  res = subprocess.run(
    [
      sys.executable,
      "bin/predict.py",
      "x.png",
      "--checkpoint",
      str(tmp_path / "bad.safetensors"),
      "--out",
      str(tmp_path / "o"),
    ],
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr[-2000:]
  (line,) = res.stderr.strip().splitlines()
  assert line.startswith(
    f"predict.py: cannot load the model: {tmp_path / 'bad.safetensors'}: not a safetensors "
    "model file, or a damaged one (a header of"
  ), line


def test_predict_cli_end_to_end(workdir, tmp_path):
  inp = tmp_path / "in"
  inp.mkdir()
  for i, im in enumerate(_images(2)):
    io.write_image(inp / f"good{i}.png", im)
  io.write_image(inp / "square.png", np.zeros((64, 64, 3)))
  (inp / "corrupt.png").write_bytes(b"\x89PNG broken")
  out = tmp_path / "out"
  cmd = [
    sys.executable,
    "bin/predict.py",
    str(inp),
    "--checkpoint",
    str(workdir),
    "--out",
    str(out),
    "--formats",
    "npy",
    "png16",
    "exr",
    "color",
    "ply",
    "views",
    "panel",
    "--no-progress",
    "--batch-size",
    "2",
    "--png16-scale",
    "512",
    "--cmap",
    "viridis",
  ]
  res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
  assert res.returncode == 1, res.stderr[-2000:]
  assert "square.png: image: equirectangular maps need W == 2H, got H=64, W=64" in res.stderr
  assert "corrupt.png" in res.stderr and "2 failed" in res.stdout
  for suffix in (
    "_depth.npy",
    "_depth.png",
    "_depth.exr",
    "_depth_color.png",
    ".ply",
    "_view0.png",
    "_panel.png",
  ):
    assert (out / f"good0{suffix}").exists(), suffix
  depth = np.load(out / "good0_depth.npy")
  assert depth.shape == (64, 128)
  # png16 in Stanford2D3D's units (1/512 m), named by its sidecar.
  png = io.read_depth_png(out / "good0_depth.png", scale=512)
  np.testing.assert_allclose(png, depth, atol=0.5 / 512 + 1e-6)
  assert json.loads((out / "good0_depth.json").read_text())["depth_png_scale"] == 512
  pts, cols = read_ply(out / "good0.ply")
  assert len(pts) > 0 and cols.shape == pts.shape
  # A second run keeps existing outputs; --allow-resize pads the square image.
  before = (out / "good0_depth.npy").stat().st_mtime_ns
  res = subprocess.run(cmd + ["--allow-resize"], capture_output=True, text=True, timeout=600)
  assert (out / "good0_depth.npy").stat().st_mtime_ns == before
  assert (out / "square_depth.npy").exists() and "1 failed" in res.stdout


@pytest.mark.slow
def test_evaluate_cli_end_to_end(workdir, tmp_path):
  res = subprocess.run(
    [
      sys.executable,
      "bin/evaluate.py",
      str(workdir),
      "--step",
      "2",
      "--max-images",
      "2",
      "--baseline",
      "constant",
      "--out",
      str(tmp_path),
    ],
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert res.returncode == 0, res.stderr[-2000:]
  assert "synthetic val, step 2, 2 images" in res.stdout and "constant" in res.stdout
  saved = json.loads((tmp_path / "eval_val.json").read_text())
  assert saved["num_images"] == 2 and saved["step"] == 2
  assert f"{saved['metric/abs_rel']:.4f}" in res.stdout
  res = subprocess.run(
    [sys.executable, "bin/evaluate.py", str(workdir), "--step", "7"],
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert res.returncode == 1 and "step: 7 is not among the checkpoints [2]" in res.stderr


@pytest.mark.slow
def test_render_cli_and_example_script(workdir, tmp_path):
  img = tmp_path / "p.png"
  io.write_image(img, _images(1)[0])
  np.save(tmp_path / "d.npy", np.full((64, 128), 2.0, np.float32))

  def render(dy):
    cmd = [sys.executable, "bin/render.py", str(img), "--depth", str(tmp_path / "d.npy")]
    cmd += ["--translation", "0", str(dy), "0", "--out", str(tmp_path / "m.png")]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)

  res = render(0.1)
  assert res.returncode == 0, res.stderr[-2000:]
  assert io.read_image(tmp_path / "m.png").shape == (64, 128, 3)
  before = (tmp_path / "m.png").read_bytes()  # an existing output is not replaced
  res = render(0.2)
  assert res.returncode == 2 and "m.png exists; --overwrite replaces it" in res.stderr
  assert (tmp_path / "m.png").read_bytes() == before
  res = subprocess.run(
    [sys.executable, "examples/quickstart.py"],
    env={**os.environ, "PANOJAX_WORKDIR": str(workdir)},
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert res.returncode == 0, res.stderr[-2000:]
  assert "AbsRel" in res.stdout and "novel view" in res.stdout
  assert (
    "same depth: True" in res.stdout
    and "from a file and an array: [(64, 128), (64, 128)]" in res.stdout
  )


def test_an_image_the_model_refuses_fails_alone_in_its_batch(predictor, tmp_path):
  # A float TIFF in 0-3 (an HDR export) passes the file checks; the model refuses its range.
  inp = tmp_path / "in"
  inp.mkdir()
  io.write_image(inp / "a.png", _images(1)[0])
  cv2.imwrite(str(inp / "b.tif"), np.full((64, 128, 3), 3.0, np.float32))
  io.write_image(inp / "c.png", _images(1)[0])
  opts = predict.Options(formats=("npy",), batch_size=3)
  report = predict.predict_files(predictor, [inp], tmp_path / "out", opts, progress=False)
  assert [pathlib.Path(p).name for p, _ in report["failed"]] == ["b.tif"]
  assert "float values in [3, 3]" in report["failed"][0][1]
  assert sorted(pathlib.Path(p).name for p in report["written"]) == [
    "a_depth.npy",
    "c_depth.npy",
  ]


def test_paths_lists_and_batches(predictor, tmp_path):
  sizes = [(64, 128), (128, 256), (32, 64)]
  rng = np.random.default_rng(1)
  arrays = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in sizes]
  paths = [tmp_path / f"{i}.png" for i in range(3)]
  for path, a in zip(paths, arrays, strict=True):
    io.write_image(path, a)
  one = predictor(str(paths[1]))
  assert one.shape == (128, 256)
  np.testing.assert_allclose(one, predictor(arrays[1]), rtol=1e-5, atol=1e-5)
  traces = predictor.fn._cache_size()
  mixed = predictor([paths[0], arrays[1], str(paths[2])], batch_size=2)  # 2 + 1, padded
  assert [d.shape for d in mixed] == sizes
  assert predictor.fn._cache_size() <= traces + 1  # both calls in one batch shape
  for d, a in zip(mixed, arrays, strict=True):
    np.testing.assert_allclose(d, predictor(a), rtol=1e-4, atol=1e-4)
  batch = _images(3)
  np.testing.assert_allclose(predictor(batch, batch_size=2), predictor(batch), rtol=1e-4, atol=1e-4)
  dicts = predictor(paths[:2], outputs=("depth", "confidence"))
  assert [sorted(d) for d in dicts] == [["confidence", "depth"]] * 2
  assert dicts[1]["confidence"].shape == (128, 256)
  io.write_image(tmp_path / "wide.png", np.zeros((32, 100, 3), np.uint8))
  with pytest.raises(ValueError, match=r"wide.png: .*W == 2H"):
    predictor([paths[0], tmp_path / "wide.png"])
  with pytest.raises(FileNotFoundError, match="nope.png"):
    predictor(tmp_path / "nope.png")
  with pytest.raises(ValueError, match="an empty list"):
    predictor([])


def test_a_model_file_is_as_readable_as_any_file_the_user_writes(tmp_path):
  """safetensors' save_file makes its files owner-only; a model file is meant to be shared."""
  from panojax import model_file

  previous = os.umask(0o022)
  try:
    out = model_file.write_safetensors(tmp_path / "m.safetensors", {"w": np.ones(3)}, {"a": "b"})
    (tmp_path / "plain").write_bytes(b"")
  finally:
    os.umask(previous)
  assert out.stat().st_mode & 0o777 == (tmp_path / "plain").stat().st_mode & 0o777 == 0o644


def test_model_file_round_trip_and_refusals(workdir, predictor, tmp_path):
  import safetensors.numpy

  from panojax import model_file
  from panojax.cli import export

  out = tmp_path / "model.safetensors"
  assert export.main([str(workdir), "--out", str(out)]) == 0
  loaded = inference.load_predictor(out)
  assert loaded.step == predictor.step and loaded.height == predictor.height
  assert loaded.metrics == predictor.metrics and "metric/abs_rel" in loaded.metrics
  images = _images(2)
  np.testing.assert_array_equal(loaded(images), predictor(images))
  # The reference reader sees the same arrays, named by their place in the model.
  tensors = safetensors.numpy.load_file(out)
  flat = jax.tree_util.tree_flatten_with_path(predictor.variables)[0]
  assert sorted(tensors) == sorted(model_file.variable_name(p) for p, _ in flat)
  for path, value in flat:
    np.testing.assert_array_equal(tensors[model_file.variable_name(path)], np.asarray(value))
  with pytest.raises(SystemExit):  # an existing file is kept
    export.main([str(workdir), "--out", str(out)])

  tensors, meta = model_file.read_safetensors(out)
  assert meta["format_version"] == str(model_file.FORMAT_VERSION)
  # A file of an older panojax (from before the format had a version) loads as it was.
  old = {k: v for k, v in meta.items() if k != "format_version"} | {"panojax_version": "0.0.1"}
  model_file.write_safetensors(tmp_path / "old.safetensors", tensors, old)
  np.testing.assert_array_equal(
    inference.load_predictor(tmp_path / "old.safetensors")(images), predictor(images)
  )
  newer = meta | {"format_version": str(model_file.FORMAT_VERSION + 1)}
  model_file.write_safetensors(tmp_path / "newer.safetensors", tensors, newer)
  with pytest.raises(
    model_file.ModelFileError, match=r"newer.safetensors: model file format '2'.*upgrade"
  ):
    inference.load_predictor(tmp_path / "newer.safetensors")
  safetensors.numpy.save_file(tensors, tmp_path / "foreign.safetensors")
  with pytest.raises(model_file.ModelFileError, match="not a panojax model"):
    inference.load_predictor(tmp_path / "foreign.safetensors")
  raw = out.read_bytes()
  for name, data in {"cut": raw[: len(raw) // 2], "junk": b"\x10" * 64, "empty": b""}.items():
    (tmp_path / f"{name}.safetensors").write_bytes(data)
    with pytest.raises(model_file.ModelFileError, match=f"{name}.safetensors: not a safetensors"):
      inference.load_predictor(tmp_path / f"{name}.safetensors")
  with pytest.raises(FileNotFoundError, match="no model file at .*gone.safetensors"):
    inference.load_predictor(tmp_path / "gone.safetensors")
  del tensors[next(iter(tensors))]
  model_file.write_safetensors(tmp_path / "short.safetensors", tensors, meta)
  with pytest.raises(model_file.ModelFileError, match="do not match the model"):
    inference.load_predictor(tmp_path / "short.safetensors")
