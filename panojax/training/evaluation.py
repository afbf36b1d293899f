"""Evaluation, one loop for every caller: the training run's periodic evaluation, a workdir's
checkpoint on any split or dataset (`panojax-evaluate`), and the ablation rows.

Metrics are per image, averaged over images (`metrics.Accumulator`), under both protocols
("metric" and "median"), for the final depth and, where the model has one, the coarse depth.
"""

import dataclasses
import functools
import itertools
import pathlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import jax
import ml_collections
import numpy as np

from panojax import inference, io, metrics, parallel, viz
from panojax import workdir as wd
from panojax.data import pipeline, sources
from panojax.training import step as step_lib

MODEL_INPUTS = ("rgb", "depth", "mask", "views")


def model_inputs(batch: dict) -> dict:
  """The arrays of a loader batch that the steps take (the loader adds others, e.g. names)."""
  return {k: v for k, v in batch.items() if k in MODEL_INPUTS}


def pad_batch(batch: dict, size: int) -> tuple[dict, int]:
  """Pads every array of a (last, short) batch to `size` along axis 0; returns (batch, n)."""
  n = len(next(iter(batch.values())))
  if n == size:
    return batch, n
  pad = lambda x: np.concatenate([x, np.zeros((size - n,) + x.shape[1:], x.dtype)])
  return {k: pad(np.asarray(v)) for k, v in batch.items()}, n


def eval_batches(
  eval_step: Callable,
  variables: Any,
  source_ds: Iterable[dict],
  mesh: jax.sharding.Mesh,
  batch_size: int,
  *,
  max_batches: int | None = None,
) -> Iterator[tuple]:
  """Runs `eval_step` over `source_ds`; yields (inputs, outputs, per_image) of each batch:
  the loader's arrays, a function giving the model's outputs, and the per-image metrics, as
  numpy, this process's rows (a short last batch is padded for the step and cut back after
  it). The outputs are maps, copied to the host only by the callers that call for them.

  With several processes each one feeds the whole of `source_ds` as its part of the global
  batch and reads back its own rows: every process evaluates every image (an evaluation is a
  small part of a run) and gets the same metrics, with no gather."""
  for batch in itertools.islice(source_ds, max_batches):
    inputs = model_inputs(batch)
    padded, n = pad_batch(inputs, batch_size)
    out, per_image = eval_step(variables, parallel.shard_batch(padded, mesh))
    rows = functools.partial(jax.tree.map, lambda v, n=n: parallel.process_rows(v)[:n])
    yield inputs, functools.partial(rows, out), rows(per_image)


def evaluate(
  eval_step: Callable,
  variables: Any,
  source_ds: Iterable[dict],
  mesh: jax.sharding.Mesh,
  batch_size: int,
  *,
  max_batches: int | None = None,
  keep_first: bool = False,
) -> tuple[dict, tuple | None]:
  """One pass of `eval_batches`; returns (averaged metrics, (outputs, inputs) of the first
  batch, or None)."""
  acc = metrics.Accumulator()
  first = None
  for inputs, out, per_image in eval_batches(
    eval_step, variables, source_ds, mesh, batch_size, max_batches=max_batches
  ):
    acc.add(per_image)
    if keep_first and first is None:
      first = (out(), inputs)
  return acc.result(), first


def summary_line(res: dict) -> str:
  """One line of an evaluation's results (`evaluate`'s dict with "step"): both protocols."""
  v = lambda k: res.get(k, float("nan"))
  line = (
    f"eval step {res['step']} ({res.get('num_images', 0)} images): Abs Rel "
    f"{v('metric/abs_rel'):.4f} (median protocol {v('median/abs_rel'):.4f}), RMSE "
    f"{v('metric/rmse'):.4f}, δ<1.25 {v('metric/delta1'):.4f}"
  )
  if "coarse/metric/abs_rel" in res:
    line += f"; coarse Abs Rel {res['coarse/metric/abs_rel']:.4f}"
  return line


def constant_prediction(train_source: Sequence[dict], num: int = 64) -> float:
  """The constant-depth baseline: the mean valid GT depth of the first `num` train images."""
  vals = [train_source[i]["depth"] for i in range(min(num, len(train_source)))]
  return float(np.mean([d[d > 0].mean() for d in vals]))


def predictor_metrics(
  predict: Callable[[np.ndarray], np.ndarray],
  source: Sequence[dict],
  ev: ml_collections.ConfigDict,
  max_images: int | None = None,
  batch_size: int = 8,
) -> dict:
  """Both protocols' metrics of any depth predictor over a source's images: `predict` maps
  rgb [B, H, W, 3] to depth [B, H, W] (metres), e.g. an `inference.Predictor` (which resizes to
  its model and back, so models of other resolutions score on the same pixels)."""
  acc = metrics.Accumulator()
  n = len(source) if max_images is None else min(max_images, len(source))
  for first in range(0, n, batch_size):
    examples = [source[i] for i in range(first, min(first + batch_size, n))]
    preds = predict(np.stack([ex["rgb"] for ex in examples]))
    for ex, pred in zip(examples, preds, strict=True):
      for protocol in metrics.PROTOCOLS:
        m = metrics.image_metrics(
          pred, ex["depth"], d_min=ev.d_min, d_max=ev.d_max, mask=ex["mask"], protocol=protocol
        )
        acc.add({f"{protocol}/{k}": v for k, v in m.items()})
  return acc.result()


def constant_metrics(
  source: Sequence[dict],
  value: float,
  ev: ml_collections.ConfigDict,
  max_images: int | None = None,
) -> dict:
  """The metrics of the constant predictor that answers `value` metres everywhere."""
  return predictor_metrics(lambda rgb: np.full(rgb.shape[:3], value), source, ev, max_images)


def _write_predictions(folder, first, inputs, outputs, *, d_max):
  """Each image's depth (.npy) and panel (.png) in `folder`, numbered from `first`."""
  for i in range(len(inputs["rgb"])):
    io.write_npy(folder / f"{first + i:05d}_depth.npy", outputs["depth"][i])
    single_in = {k: v[i : i + 1] for k, v in inputs.items()}
    single_out = {k: v[i : i + 1] for k, v in outputs.items()}
    panel = viz.training_panel(single_in, single_out, d_max=d_max)
    io.write_image(folder / f"{first + i:05d}_panel.png", panel)


@functools.partial(jax.jit, static_argnames=("d_min", "d_max", "protocol"))
def _lat_weighted_metrics(pred, gt, mask, *, d_min, d_max, protocol):
  return metrics.batch_metrics(
    pred, gt, mask, d_min=d_min, d_max=d_max, protocol=protocol, lat_weighted=True
  )


@dataclasses.dataclass
class RunForEval:
  """A run's checkpoint opened for evaluation (`open_for_eval`): its config (read once, with
  any data overrides), the model's variables on `mesh`, the step, and the eval step."""

  config: ml_collections.ConfigDict
  step: int
  variables: object
  eval_step: Callable
  mesh: jax.sharding.Mesh

  def batches(
    self, split: str, *, batch_size: int | None = None, max_images: int | None = None
  ) -> Iterator[tuple]:
    """`eval_batches` over `split` of the run's data (its eval.batch_size by default)."""
    bs = self.config.eval.batch_size if batch_size is None else batch_size
    source = sources.make_source(self.config.data, split)
    ds = pipeline.eval_dataset(source, batch_size=bs, max_images=max_images)
    return eval_batches(self.eval_step, self.variables, ds, self.mesh, bs)


def open_for_eval(
  path: str | pathlib.Path,
  step: int | str | None = None,
  *,
  config: ml_collections.ConfigDict | None = None,
  data_overrides: dict | None = None,
) -> RunForEval:
  """Opens a workdir's checkpoint (`step` as `inference.load_model` takes it) for evaluation.

  config: the run's config as the caller read it (`workdir.load_config`, with overrides of
  config.data only), else read here, once. data_overrides: keys of config.data to change (a
  misspelt key is refused before anything is restored)."""
  workdir = wd.find_workdir(path)
  config = wd.load_config(workdir) if config is None else config
  if data_overrides:
    unknown = sorted(set(data_overrides) - set(config.data.keys()))
    if unknown:  # ConfigDict.update would add them, and a misspelt key would do nothing
      raise ValueError(
        f"data overrides: unknown keys {unknown}; config.data has {sorted(config.data.keys())}"
      )
    config.data.update(data_overrides)
  config, graphdef, variables, step = inference.load_model(workdir, step, config=config)
  mesh = parallel.make_mesh()
  variables = parallel.replicate(variables, mesh)
  eval_step = step_lib.eval_step(graphdef, config)  # the training run's, if in this process
  return RunForEval(config, step, variables, eval_step, mesh)


def evaluate_workdir(
  workdir: str | pathlib.Path,
  *,
  split: str = "val",
  step: int | str | None = None,
  config: ml_collections.ConfigDict | None = None,
  data_overrides: dict | None = None,
  batch_size: int | None = None,
  max_images: int | None = None,
  save_predictions: bool = False,
  lat_weighted: bool = False,
  baseline: str | None = None,
  out: str | pathlib.Path | None = None,
  overwrite: bool = False,
) -> dict:
  """Evaluates a checkpoint of `workdir` on `split` under both protocols (`panojax-evaluate`).

  step: None (latest), "best" or a step number. config, data_overrides: as `open_for_eval`
  takes them (e.g. another dataset's name and root). max_images: the first that many images.
  save_predictions: each image's depth (.npy) and panel (.png) in out/predictions/.
  lat_weighted: also the final depth's metrics with each pixel weighted by cos(latitude), its
  area on the sphere ("lat/..." keys). baseline "constant": also the constant predictor.
  Writes out/eval_{split}.json (out: the workdir by default); returns its dict, with "table"
  (Markdown) and "path". Existing outputs are an error unless `overwrite` (checked first);
  every file is written whole or not at all.
  """
  workdir = wd.find_workdir(workdir)
  out = pathlib.Path(out) if out else workdir
  existing = [
    p
    for p in (out / f"eval_{split}.json", out / "predictions")
    if p.exists() and (save_predictions or p.suffix == ".json")
  ]
  if existing and not overwrite:
    raise FileExistsError(
      f"{existing[0]} exists (from an earlier evaluation); pass "
      "overwrite=True (--overwrite) to replace it, or choose another out"
    )
  run = open_for_eval(workdir, step, config=config, data_overrides=data_overrides)
  config, step = run.config, run.step
  out.mkdir(parents=True, exist_ok=True)
  acc = metrics.Accumulator()
  pred_dir = out / "predictions"
  if save_predictions:
    pred_dir.mkdir(parents=True, exist_ok=True)
  count = 0
  batches = run.batches(split, batch_size=batch_size, max_images=max_images)
  for inputs, outputs, per_image in batches:
    acc.add(per_image)
    n = len(inputs["rgb"])
    if save_predictions or lat_weighted:
      outputs = outputs()
    if lat_weighted:
      for protocol in metrics.PROTOCOLS:
        acc.add(
          _lat_weighted_metrics(
            outputs["depth"],
            inputs["depth"],
            inputs.get("mask"),
            d_min=config.eval.d_min,
            d_max=config.eval.d_max,
            protocol=protocol,
          ),
          prefix=f"lat/{protocol}/",
        )
    if save_predictions:
      _write_predictions(pred_dir, count, inputs, outputs, d_max=config.model.d_max)
    count += n
  res = {"step": step, "split": split, "dataset": config.data.name, **acc.result()}
  num = res["num_images"]
  head = f"{config.data.name} {split}, step {step}, {num} image{'s' * (num != 1)}"
  if res["num_skipped"]:
    head += f" ({res['num_skipped']} without valid depth, not averaged)"
  tables = [head, "", "final depth:", metrics.table(res)]
  if lat_weighted:
    tables += ["", "final depth, latitude-weighted (cos lat):", metrics.table(res, prefix="lat/")]
  if "coarse/metric/abs_rel" in res:
    tables += ["", "coarse depth:", metrics.table(res, prefix="coarse/")]
  if baseline == "constant":
    value = constant_prediction(sources.make_source(config.data, "train"))
    base = constant_metrics(sources.make_source(config.data, split), value, config.eval, max_images)
    res["constant"] = {"value_m": value, **base}
    tables += ["", f"constant {value:.3f} m:", metrics.table(base)]
  res["table"] = "\n".join(tables)
  path = out / f"eval_{split}.json"
  io.write_json(path, res)
  res["path"] = str(path)
  return res
