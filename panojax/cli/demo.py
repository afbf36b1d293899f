"""panojax-demo: a page to try a model on your own panoramas (Gradio; the `demo` extra).

  panojax-demo --checkpoint runs/quickstart            # http://127.0.0.1:7860
  panojax-demo --checkpoint model.safetensors --host 0.0.0.0 --port 8080

The page predicts depth for an uploaded panorama or one of the examples (test scenes of the
embedded world, with their true depth and so the error), and shows the colour-mapped depth with
a scale bar in metres, the confidence, the scene as a mesh, a view from a moved camera (DIBR;
sliders for the translation) and the downloads (npy, 16-bit PNG with its scale, PLY, GLB). It
binds to 127.0.0.1 unless --host says otherwise and never opens a public share link; uploads
above --max-upload or --max-pixels are refused with a message on the page; one request runs
at a time; the model compiles before the server starts.
"""

import argparse
import sys

from panojax import cli, cpu_setup


def main(argv: list[str] | None = None) -> int:
  cpu_setup.apply()  # XLA:CPU's process settings, before jax starts (nothing on GPU/TPU)
  from panojax import demo

  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument(
    "--checkpoint",
    help="a named model (default: the default one), a panojax-train workdir, a panojax-export "
    ".safetensors or .jaxexport file",
  )
  p.add_argument("--step", default=None, help="latest (default), best, or a step number")
  p.add_argument("--host", default="127.0.0.1", help="the address to bind (default: loopback)")
  p.add_argument("--port", type=int, default=7860)
  p.add_argument("--max-upload", default=demo.MAX_UPLOAD, help="largest upload, e.g. 25mb")
  p.add_argument("--max-pixels", type=int, default=demo.MAX_PIXELS, help="largest image decoded")
  p.add_argument("--examples", type=int, default=3, help="example scenes on the page")
  p.add_argument("--example-height", type=int, default=256, help="the examples' height")
  p.add_argument("--view-height", type=int, default=256, help="the moved view's height")
  p.add_argument("--mesh-stride", type=int, default=2, help="a mesh vertex every N pixels")
  args = p.parse_args(argv)
  for name in ("examples", "example_height", "view_height", "mesh_stride", "max_pixels"):
    if getattr(args, name) < (0 if name == "examples" else 1):
      p.error(f"--{name.replace('_', '-')}: {getattr(args, name)} is too small")
  try:
    max_upload = demo.upload_bytes(args.max_upload)
  except ValueError as e:
    p.error(str(e))
  try:
    import gradio  # noqa: F401
  except ImportError:
    print(f"{p.prog}: the page needs gradio: pip install 'panojax[demo]'", file=sys.stderr)
    return 1

  import tempfile

  from panojax import inference

  try:
    predictor = inference.load_predictor(cli.model_source(args.checkpoint, p.prog), step=args.step)
  except cli.load_errors() as e:
    print(f"{p.prog}: cannot load the model: {e}", file=sys.stderr)
    return 1
  with tempfile.TemporaryDirectory(prefix="panojax-demo-") as tmp:
    data = predictor.config.data if predictor.config is not None else {}
    world = data.get("world", "basic") if data.get("name") == "synthetic" else "basic"
    examples = demo.make_examples(tmp, count=args.examples, height=args.example_height, world=world)
    session = demo.DemoSession(
      predictor,
      examples,
      f"{tmp}/answers",
      view_height=args.view_height,
      max_pixels=args.max_pixels,
      mesh_stride=args.mesh_stride,
    )
    print(f"compiling: {session.describe()}", flush=True)
    session.warm_up()
    app = demo.build_app(session)
    try:
      app.launch(
        server_name=args.host,
        server_port=args.port,
        share=False,
        max_file_size=max_upload,
        ssr_mode=False,
        show_error=False,
        theme=demo.theme(),
      )
    except OSError as e:  # the port taken, or the host not this machine's
      print(f"{p.prog}: cannot serve on {args.host}:{args.port}: {e}", file=sys.stderr)
      return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
