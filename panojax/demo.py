"""The panojax-demo page: depth, a 3D mesh and a moved camera for an uploaded panorama.

A thin layer over `inference` (the predictor), `predict` (the files and the mesh), `dibr`
(the moved camera) and `metrics` (the error on the examples, which are test scenes of the
embedded world with their true depth). `DemoSession` holds all of it and knows nothing of
Gradio, so the page's answers can be tested without a server; `build_app` lays the page out
and needs the `demo` extra (`pip install "panojax[demo]"`), imported only by it.
"""

import dataclasses
import functools
import hashlib
import os
import pathlib
import re
import shutil
import tempfile
from typing import Any

import jax
import numpy as np

from panojax import dibr, io, metrics, predict, validate, viz
from panojax.data import sources

MAX_PIXELS = 1 << 23  # 4096 x 2048: an upload that declares more is refused undecoded
MAX_UPLOAD = "25mb"
DOWNLOADS = ("npy", "png16", "ply", "glb")
TRANSLATION_RANGE = 0.5  # metres, each axis of the moved camera's sliders
KEPT_ANSWERS = 16  # answers' file folders kept on disk
EXAMPLE_SEED = 7  # the examples' scenes: a data.seed that no packaged config trains on


def upload_bytes(size: str) -> int:
  """The bytes of an upload limit written as `25mb`, `500kb`, `1gb` (or bytes: `4096b`)."""
  match = re.fullmatch(r"\s*(\d+)\s*(b|kb|mb|gb)\s*", str(size).lower())
  if not match or int(match[1]) < 1:
    raise ValueError(f"--max-upload {size!r}: expected a size such as 25mb, 500kb or 1gb")
  return int(match[1]) * 1024 ** ("b", "kb", "mb", "gb").index(match[2])


@dataclasses.dataclass(frozen=True)
class Example:
  """A test scene of the embedded world as a PNG, and its true depth [H, W] metres."""

  path: pathlib.Path
  depth: np.ndarray


def make_examples(
  folder: pathlib.Path, *, count: int, height: int, world: str = "basic"
) -> dict[str, Example]:
  """{sha256 of the PNG: Example} of the first `count` test scenes of the embedded `world` at
  `EXAMPLE_SEED` (the packaged configs train on data.seed 0: no model of theirs has seen
  them), at height x 2 height."""
  from panojax.configs.base import base_config

  data = base_config().data
  data.height, data.width, data.world, data.seed = height, 2 * height, world, EXAMPLE_SEED
  scenes = sources.synthetic_split(data, "test")
  out = {}
  for i in range(min(count, len(scenes))):
    scene = scenes[i]
    path = pathlib.Path(folder) / f"scene_{i}.png"
    io.write_image(path, scene["rgb"])
    depth = np.where(scene["mask"], scene["depth"], 0.0).astype(np.float32)
    out[_digest(path)] = Example(path, depth)
  return out


def _digest(path: pathlib.Path) -> str:
  return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


@dataclasses.dataclass
class Answer:
  """What the page shows for one panorama (images RGB uint8; paths to files)."""

  depth_image: np.ndarray  # colour-mapped, with a colour bar in metres
  confidence_image: np.ndarray | None  # a two-stage model's (bright = high); else None
  error_image: np.ndarray | None  # |pred - gt| / gt on an example; None otherwise
  summary: str  # markdown: the model, the depth range, an example's Abs Rel
  mesh: pathlib.Path  # GLB
  files: list[pathlib.Path]  # the downloads
  depth: np.ndarray  # [H, W] metres, at the input's size
  view_input: tuple[np.ndarray, np.ndarray]  # (image, depth) at the moved view's size


class DemoSession:
  """The page's work for one predictor.

  examples: from `make_examples`; out_dir: where each answer's files go (a folder each);
  view_height: the moved camera's panorama height (every input is resized to it, so the
  renderer compiles once); max_pixels: the largest upload decoded.
  """

  def __init__(
    self,
    predictor: Any,
    examples: dict[str, Example],
    out_dir: str | pathlib.Path,
    *,
    view_height: int = 256,
    max_pixels: int = MAX_PIXELS,
    mesh_stride: int = 2,
    cmap: str = "turbo",
  ):
    self.predictor, self.examples = predictor, examples
    self.out_dir = pathlib.Path(out_dir)
    self.view_height, self.max_pixels = int(view_height), int(max_pixels)
    self.options = predict.Options(
      formats=(*DOWNLOADS, "color"), overwrite=True, mesh_stride=mesh_stride, cmap=cmap
    )
    two_stage = "confidence" in predictor.supported and predictor.config is not None
    two_stage = two_stage and predictor.config.model.mode == "two_stage"
    self.outputs = ("depth", "confidence") if two_stage else ("depth",)
    self._render = jax.jit(functools.partial(dibr.render_view, tau=0.1))
    self._count = 0

  def describe(self) -> str:
    """One line about the model: its kind, step and resolution."""
    p = self.predictor
    kind = p.config.model.mode if p.config is not None else "exported"
    step = f", step {p.step}" if p.step is not None else ""
    return f"{kind} model{step}, {p.height}x{2 * p.height} input"

  def predict(self, path: str | os.PathLike) -> Answer:
    """The answer for an image file. Raises ValueError or OSError, with a message for the
    page, for a file that is not a 2:1 panorama within `max_pixels`."""
    path = pathlib.Path(path)
    image = io.read_image(path, max_pixels=self.max_pixels)
    validate.check_erp_shape(*image.shape[:2], "upload")
    result = self.predictor(image, outputs=self.outputs)
    if self.outputs == ("depth",):
      result = {"depth": result}
    depth = result["depth"]
    self._count += 1
    folder = self.out_dir / f"{self._count:06d}"
    old = self.out_dir / f"{self._count - KEPT_ANSWERS:06d}"
    if old.is_dir():  # the page has copied its files by now: the disk stays bounded
      shutil.rmtree(old, ignore_errors=True)
    stem = pathlib.Path(path.stem)
    written = predict.write_prediction(stem, image, result, folder, self.options)
    files = {p.name: p for p in written}
    outputs = predict.outputs_for(stem, folder, self.options.formats)
    lines = [f"**{self.describe()}**; depth {depth.min():.2f} to {depth.max():.2f} m."]
    error_image = None
    example = self.examples.get(_digest(path))
    if example is not None and example.depth.shape == depth.shape:
      gt = example.depth
      scores = {
        protocol: metrics.image_metrics(
          depth,
          gt,
          d_min=self.predictor_range[0],
          d_max=self.predictor_range[1],
          protocol=protocol,
        )
        for protocol in metrics.PROTOCOLS
      }
      valid = np.asarray(metrics.valid_depth(gt, *self.predictor_range))
      error_image = viz.colorize_error(
        np.abs(depth - gt) / np.where(valid, gt, 1.0), vmax=0.5, mask=valid
      )
      lines.append(
        f"Example scene with true depth: Abs Rel {float(scores['metric']['abs_rel']):.3f} "
        f"(metric), {float(scores['median']['abs_rel']):.3f} (median-scaled)."
      )
    confidence = result.get("confidence")
    if confidence is not None:  # bright = high, over its own range (it is far below 1 often)
      lines.append(
        f"Confidence (the stereo stage's peak plane probability) {confidence.min():.2f} to "
        f"{confidence.max():.2f}."
      )
    view_input = (
      io.resize(image, self.view_height, 2 * self.view_height),
      io.resize(depth, self.view_height, 2 * self.view_height, nearest=True),
    )
    return Answer(
      depth_image=io.read_image(outputs["color"]),
      confidence_image=None if confidence is None else viz.colorize_error(confidence),
      error_image=error_image,
      summary=" ".join(lines),
      mesh=outputs["glb"],
      files=[files[outputs[f].name] for f in DOWNLOADS] + [outputs["png16"].with_suffix(".json")],
      depth=depth,
      view_input=view_input,
    )

  @property
  def predictor_range(self) -> tuple[float, float]:
    p = self.predictor
    if p.config is None:  # an export: the default range of the configs
      return 0.1, 10.0
    return float(p.config.model.d_min), float(p.config.model.d_max)

  def moved_view(
    self, view_input: tuple[np.ndarray, np.ndarray], translation: tuple[float, float, float]
  ) -> tuple[np.ndarray, float]:
    """(RGBA uint8 [h, 2h, 4], hole fraction): the panorama seen from a camera moved by
    `translation` (metres; x right, y up, z forward), by DIBR of the predicted depth. Holes
    (what the first camera did not see) are transparent."""
    image, depth = view_input
    t = np.asarray(translation, np.float32)
    if t.shape != (3,) or not np.all(np.abs(t) <= TRANSLATION_RANGE):
      raise ValueError(f"translation: need 3 values within ±{TRANSLATION_RANGE} m, got {t}")
    view, mask = self._render(np.asarray(image, np.float32), np.asarray(depth, np.float32), t)
    mask = np.asarray(mask)
    rgba = np.concatenate(
      [viz.to_u8(np.asarray(view)), (mask[..., None] * 255).astype(np.uint8)], -1
    )
    return rgba, float(1.0 - mask.mean())

  def warm_up(self) -> None:
    """Compiles the predictor and the renderer on the first example (or a grey panorama), so
    the first request is not a cold compile."""
    with tempfile.TemporaryDirectory() as tmp:
      path = next(iter(self.examples.values())).path if self.examples else None
      if path is None:
        path = pathlib.Path(tmp) / "grey.png"
        h = self.predictor.height
        io.write_image(path, np.full((h, 2 * h, 3), 128, np.uint8))
      answer = self.predict(path)
      self.moved_view(answer.view_input, (0.0, 0.1, 0.0))


def build_app(session: DemoSession, *, title: str = "panojax: depth of a 360° panorama") -> Any:
  """The Gradio page (`gr.Blocks`) over `session`: one queue worker, so requests take turns
  on the model; errors are the session's messages, never a trace."""
  os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")  # no calls home from a lab machine
  import gradio as gr

  def run(path, x, y, z):
    if not path:
      raise gr.Error("Upload an equirectangular panorama (width = 2 x height) or pick an example.")
    try:
      answer = session.predict(path)
      view, holes = session.moved_view(answer.view_input, (x, y, z))
    except (OSError, ValueError) as e:
      raise gr.Error(_for_the_page(e, path)) from None
    return (
      answer.depth_image,
      answer.confidence_image,
      answer.error_image,
      answer.summary,
      str(answer.mesh),
      view,
      _holes_line(holes),
      [str(p) for p in answer.files],
      answer.view_input,
    )

  def move(view_input, x, y, z):
    if view_input is None:
      raise gr.Error("Predict a panorama first.")
    try:
      view, holes = session.moved_view(view_input, (x, y, z))
    except ValueError as e:
      raise gr.Error(str(e)) from None
    return view, _holes_line(holes)

  # Gradio's own copies of the files leave its cache after an hour.
  shown = dict(format="png", height=240, interactive=False)
  with gr.Blocks(title=title, analytics_enabled=False, delete_cache=(600, 3600)) as app:
    gr.Markdown(
      f"# {title}\n{session.describe()}. Upload a panorama (equirectangular, width = 2 x "
      "height) or pick an example: the examples are test scenes of panojax's embedded world, "
      "with their true depth, so the page shows the error too."
    )
    with gr.Row():
      with gr.Column():
        upload = gr.File(label="panorama", file_types=list(predict.IMAGE_SUFFIXES), type="filepath")
        if session.examples:
          gr.Examples([[str(e.path)] for e in session.examples.values()], inputs=[upload])
        sliders = [
          gr.Slider(
            -TRANSLATION_RANGE, TRANSLATION_RANGE, value=v, step=0.01, label=f"camera {axis} (m)"
          )
          for axis, v in (("x, right", 0.0), ("y, up", 0.15), ("z, forward", 0.0))
        ]
        button = gr.Button("Predict depth", variant="primary")
        summary = gr.Markdown(elem_id="summary")
      with gr.Column():
        depth = gr.Image(label="depth (m)", elem_id="depth", **shown)
        confidence = gr.Image(label="confidence", elem_id="confidence", **shown)
        error = gr.Image(label="relative error (examples)", elem_id="error", **shown)
    with gr.Row():
      mesh = gr.Model3D(label="mesh (GLB)", elem_id="mesh")
      with gr.Column():
        view = gr.Image(
          label="moved camera (DIBR; holes are transparent)",
          image_mode="RGBA",
          elem_id="view",
          **shown,
        )
        holes = gr.Markdown()
    files = gr.File(
      label="downloads: depth .npy, 16-bit PNG (+ scale .json), PLY, GLB",
      file_count="multiple",
      interactive=False,
    )
    state = gr.State()
    button.click(
      run,
      [upload, *sliders],
      [depth, confidence, error, summary, mesh, view, holes, files, state],
      api_name="predict",
    )
    for slider in sliders:
      # always_last: while a slider is dragged, only its latest value waits for the worker.
      slider.change(
        move, [state, *sliders], [view, holes], api_name=False, trigger_mode="always_last"
      )
  app.queue(default_concurrency_limit=1, max_size=32)
  return app


def _for_the_page(error: Exception, path: str) -> str:
  """The error's message, naming the upload by its own name rather than the server's path."""
  return str(error).replace(str(path), pathlib.Path(path).name)


def _holes_line(fraction: float) -> str:
  return f"{100 * fraction:.1f}% holes: what the first camera did not see"


def theme() -> Any:
  """Gradio's default theme in the system's fonts: the page loads nothing from the internet."""
  import gradio as gr

  sans = ["ui-sans-serif", "system-ui", "sans-serif"]
  return gr.themes.Default(font=sans, font_mono=["ui-monospace", "monospace"])
