"""panojax-demo: the session's answers, the page over HTTP (gradio_client), and the page in
a real browser (Playwright driving Debian's chromium, headless).

The browser test needs the `chromium` package (`apt-get install -y chromium`); without it the
test is skipped, unless PANOJAX_REQUIRE_BROWSER=1 (as .ci/run sets), where it fails.
PANOJAX_DEMO_MODEL=model.safetensors runs the server tests on that model instead of a tiny
untrained one, and PANOJAX_DEMO_SCREENSHOT=docs/demo.png keeps the browser's screenshot there
(the README's is taken so, with the quickstart model).
"""

import contextlib
import os
import pathlib
import re
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from panojax import io

ROOT = pathlib.Path(__file__).resolve().parents[1]


def tiny_model_file(path, mode="two_stage"):
  from flax import nnx

  from panojax import model_file
  from panojax.configs import tiny
  from panojax.models import panodepth

  c = tiny.get_config(mode)
  model = panodepth.PanoDepth.from_config(c.model, rngs=nnx.Rngs(0))
  return model_file.write(path, c, nnx.state(model), step=0)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
  given = os.environ.get("PANOJAX_DEMO_MODEL")
  if given:
    return pathlib.Path(given).resolve()
  return tiny_model_file(tmp_path_factory.mktemp("demo_model") / "tiny.safetensors")


@pytest.fixture(scope="module")
def session(model_path, tmp_path_factory):
  from panojax import demo, inference

  tmp = tmp_path_factory.mktemp("demo_session")
  examples = demo.make_examples(tmp / "examples", count=2, height=64)
  return demo.DemoSession(
    inference.load_predictor(model_path), examples, tmp / "answers", view_height=64
  )


def test_importing_panojax_imports_no_extra():
  code = (
    "import sys, panojax, panojax.inference, panojax.predict, panojax.demo, panojax.cli.demo, "
    "panojax.cli.predict; print(sorted({'gradio', 'trimesh', 'tensorboardX', 'matplotlib', "
    "'playwright'} & set(sys.modules)))"
  )
  res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
  assert res.stdout.strip() == "[]"


def test_upload_limits_are_read_as_sizes():
  from panojax import demo

  assert demo.upload_bytes("25mb") == 25 << 20 and demo.upload_bytes(" 1 GB ") == 1 << 30
  assert demo.upload_bytes("4096b") == 4096
  with pytest.raises(ValueError, match="expected a size such as 25mb"):
    demo.upload_bytes("0mb")


@pytest.mark.slow  # the default run's 10 minutes from an empty cache
def test_the_command_refuses_bad_options_before_loading_anything(tmp_path):
  from panojax.cli import demo as cli_demo

  for bad in (["--view-height", "0"], ["--max-upload", "huge"], ["--max-upload", "100"]):
    with pytest.raises(SystemExit) as e:
      cli_demo.main(["--checkpoint", str(tmp_path / "none"), *bad])
    assert e.value.code == 2, bad
  assert cli_demo.main(["--checkpoint", str(tmp_path / "none")]) == 1  # the model: one line


@pytest.mark.slow
def test_the_answer_is_the_predictors_with_its_files_mesh_and_error(session, tmp_path):
  import trimesh

  example = next(iter(session.examples.values()))
  answer = session.predict(example.path)
  expected = session.predictor(io.read_image(example.path))
  np.testing.assert_allclose(answer.depth, expected, rtol=1e-5, atol=1e-5)
  files = {p.name: p for p in answer.files}
  assert sorted(files) == [
    "scene_0.ply",
    "scene_0_depth.json",
    "scene_0_depth.npy",
    "scene_0_depth.png",
    "scene_0_mesh.glb",
  ]
  np.testing.assert_array_equal(np.load(files["scene_0_depth.npy"]), answer.depth)
  assert '"depth_png_scale": 1000' in files["scene_0_depth.json"].read_text()
  np.testing.assert_allclose(
    io.read_depth_png(files["scene_0_depth.png"], scale=1000), answer.depth, atol=6e-4
  )
  assert len(trimesh.load(answer.mesh, force="mesh").vertices) == 32 * 64  # stride 2
  assert answer.depth_image.shape == (64, 128 + 64, 3)  # the colour bar in metres
  assert answer.error_image is not None and "Abs Rel" in answer.summary
  assert answer.confidence_image is not None  # a two-stage model's
  # The moved camera: holes are transparent, and a camera that stays put has next to none.
  view, holes = session.moved_view(answer.view_input, (0.0, 0.0, 0.0))
  assert view.shape == (64, 128, 4) and holes < 0.01
  view, holes = session.moved_view(answer.view_input, (0.0, 0.4, 0.0))
  assert holes > 0.01 and np.all(view[view[..., 3] == 0, :3] == 0)
  with pytest.raises(ValueError, match="within"):
    session.moved_view(answer.view_input, (0.0, 2.0, 0.0))
  # A file that is not one of the examples shows no error; nor does an upload of another size.
  io.write_image(tmp_path / "mine.png", np.full((32, 64, 3), 90, np.uint8))
  mine = session.predict(tmp_path / "mine.png")
  assert mine.error_image is None and "Abs Rel" not in mine.summary
  assert mine.depth.shape == (32, 64)


@pytest.mark.slow
def test_bad_uploads_are_refused_by_name(session, tmp_path):
  (tmp_path / "notes.png").write_text("not an image")
  io.write_image(tmp_path / "square.png", np.zeros((32, 32, 3), np.uint8))
  io.write_image(tmp_path / "huge.png", np.zeros((64, 128, 3), np.uint8))
  with pytest.raises(OSError, match="cannot decode image"):
    session.predict(tmp_path / "notes.png")
  with pytest.raises(ValueError, match="W == 2H"):
    session.predict(tmp_path / "square.png")
  small = type(session)(session.predictor, {}, tmp_path / "answers", max_pixels=1000)
  with pytest.raises(OSError, match="above the limit of 1000"):
    small.predict(tmp_path / "huge.png")


def free_port():
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(model_path, tmp_path_factory):
  """A panojax-demo process on a free loopback port: (url, its log file)."""
  log = tmp_path_factory.mktemp("demo_server") / "log.txt"
  port = free_port()
  argv = [sys.executable, "-m", "panojax.cli.demo", "--checkpoint", str(model_path)]
  argv += ["--port", str(port), "--max-upload", "1mb", "--example-height", "128"]
  env = dict(os.environ, GRADIO_ANALYTICS_ENABLED="False")
  with open(log, "w") as out:
    proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env)
  try:
    url, deadline = None, time.monotonic() + 600
    while url is None and time.monotonic() < deadline and proc.poll() is None:
      time.sleep(0.5)
      match = re.search(r"Running on local URL:\s+(\S+)", log.read_text())
      url = match and match[1]
    assert url, log.read_text()[-3000:]
    assert url.rstrip("/") == f"http://127.0.0.1:{port}"  # loopback unless --host
    yield url, log
  finally:
    proc.terminate()
    with contextlib.suppress(subprocess.TimeoutExpired):
      proc.wait(timeout=30)
    if proc.poll() is None:
      proc.kill()


@pytest.mark.slow
def test_the_api_gives_the_predictors_depth_and_refuses_bad_uploads(server, model_path, tmp_path):
  import httpx
  from gradio_client import Client, handle_file
  from gradio_client.exceptions import AppError

  from panojax import inference

  url, log = server
  client = Client(url, verbose=False)
  image = np.random.default_rng(0).uniform(size=(64, 128, 3))
  io.write_image(tmp_path / "pano.png", image)

  def predict(path):
    return client.predict(handle_file(str(path)), 0.0, 0.15, 0.0, api_name="/predict")

  result = predict(tmp_path / "pano.png")
  npy = next(p for p in result[-1] if p.endswith("_depth.npy"))
  expected = inference.load_predictor(model_path)(io.read_image(tmp_path / "pano.png"))
  np.testing.assert_allclose(np.load(npy), expected, rtol=1e-5, atol=1e-5)

  (tmp_path / "notes.png").write_text("not an image")
  with pytest.raises(AppError, match="cannot decode image: notes.png"):
    predict(tmp_path / "notes.png")
  (tmp_path / "big.png").write_bytes(np.random.default_rng(1).bytes(2 << 20))
  with pytest.raises(ValueError, match="exceeds the maximum file size"):
    predict(tmp_path / "big.png")  # the client reads the page's limit
  with open(tmp_path / "big.png", "rb") as f:  # and the server holds it too
    refused = httpx.post(f"{url.rstrip('/')}/gradio_api/upload", files={"files": f})
  assert refused.status_code == 413 and "maximum allowed size" in refused.text
  again = predict(tmp_path / "pano.png")  # still serving, and the same answer
  np.testing.assert_array_equal(
    np.load(next(p for p in again[-1] if p.endswith(".npy"))), np.load(npy)
  )
  assert "Traceback" not in str(again)


def chromium():
  path = os.environ.get("PANOJAX_CHROMIUM") or shutil.which("chromium")
  if path is None:
    message = "no chromium: apt-get install -y chromium (or PANOJAX_CHROMIUM=path)"
    if os.environ.get("PANOJAX_REQUIRE_BROWSER") == "1":
      pytest.fail(message)
    pytest.skip(message)
  return path


@pytest.mark.slow
def test_the_page_in_a_real_browser(server, model_path, tmp_path):
  from playwright.sync_api import expect, sync_playwright

  from panojax import demo, inference

  url, log = server
  shot = pathlib.Path(os.environ.get("PANOJAX_DEMO_SCREENSHOT") or tmp_path / "demo.png")
  data = inference.load_predictor(model_path).config.data  # the server's examples, made again
  world = data.get("world", "basic")
  (example,) = [
    e.path for e in demo.make_examples(tmp_path, count=1, height=128, world=world).values()
  ]
  with sync_playwright() as p:
    browser = p.chromium.launch(executable_path=chromium(), headless=True, args=["--no-sandbox"])
    try:
      page = browser.new_page(viewport={"width": 1280, "height": 1100})
      page.goto(url)
      expect(page.get_by_role("button", name="scene_1.png")).to_be_visible()  # the examples
      page.set_input_files("input[type=file]", str(example))  # upload the first one
      expect(page.get_by_role("row", name=re.compile("scene_0.png"))).to_be_visible()
      page.get_by_role("button", name="Predict depth").click()
      depth = page.locator("#depth img")
      expect(depth).to_be_visible(timeout=120_000)
      expect(page.locator("#summary")).to_contain_text("Abs Rel", timeout=30_000)
      expect(page.locator("#view img")).to_be_visible()
      expect(page.locator("#mesh canvas")).to_be_visible()
      # The moved camera follows its slider.
      first = page.locator("#view img").get_attribute("src")
      slider = page.get_by_role("spinbutton", name="number input for camera x, right (m)")
      slider.fill("0.3")
      slider.press("Enter")
      slider.blur()
      page.wait_for_function(
        "src => document.querySelector('#view img').src !== src", arg=first, timeout=60_000
      )
      assert depth.evaluate("img => img.naturalWidth") == 256 + 64  # with its colour bar
      assert "Traceback" not in page.content()
      page.wait_for_timeout(1500)  # the mesh viewer draws
      shot.parent.mkdir(parents=True, exist_ok=True)
      page.screenshot(path=str(shot), full_page=True)
    finally:
      browser.close()
  picture = io.read_image(shot)
  assert picture.shape[1] == 1280 and picture.std() > 0.05
