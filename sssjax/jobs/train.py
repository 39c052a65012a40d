"""The train verb: a run folder trained from a config (docs/design.md, "Footprint dataset and runs").

:func:`train_and_evaluate` opens the footprint dataset, splits it (:class:`sssjax.io.dataset.SplitConfig`),
builds the model and its loss terms (``config.loss.weights``: the footprint loss and, with a
weight, the relit-image loss of :func:`config_terms`), and runs the pure loop
(:func:`sssjax.train.fit`) through the run folder's checkpoints and metric log
(:mod:`sssjax.io.run`): orbax checkpoints with automatic resume, TensorBoard plus a JSONL copy of
every logged metric, periodic evaluation on the held-out splits (footprint MSE, PSNR, SSIM), and
a loud stop on a non-finite loss. The CLI, the demo and every sweep train through it, so one
config trains one way.
"""

from __future__ import annotations

import json
import os
import sys
from typing import Any, Callable, Mapping, Sequence

import jax
import ml_collections
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from sssjax import metrics, predictors, relit_loss, train as tr
from sssjax.io.dataset import TEST, TRAIN, FootprintDataset, SplitConfig
from sssjax.io.run import RunFolder, clear_partial_checkpoints, config_fingerprint
from sssjax.io.session import RawPipeline, Session, refuse_output_in_session
from sssjax.jobs import relit_views as rv


def config_terms(
    config: ml_collections.ConfigDict,
    meta: Mapping[str, Any],
    predictor: predictors.Predictor,
    *,
    relit_views: Sequence[Any] | None = None,
) -> dict[str, Callable]:
    """The loss terms beside ``footprint`` that ``config.loss.weights`` switches on, built from the
    config and the dataset's metadata: ``relit`` (the relit-image loss,
    :func:`sssjax.relit_loss.make_relit_term`, K ``meta["k"]``) on crops of
    ``config.loss.relit.crop`` pixels, over ``config.loss.relit.patterns_per_step`` random patterns
    per step (0: all), the crops rendered as ``predictor`` renders them
    (:meth:`sssjax.predictors.base.Predictor.relit_renderer`, with ``config.loss.relit.halo``
    pixels of context: a dense model's region is predicted in one pass and relit by FFT
    convolutions in its basis, as ``sssjax relight`` renders a view).

    Its views are ``relit_views`` (:class:`sssjax.relit_loss.RelitView`, e.g. adaptation's view
    without dot captures, :mod:`sssjax.jobs.adapt`), or by default the dataset's training views
    over the captures ``config.loss.relit_sequences`` (``"dots"`` trains on the dot frames)."""
    terms: dict[str, Callable] = {}
    if float(config.loss.weights.relit) > 0:
        relit_cfg = config.loss.relit
        if relit_views is None:
            pipeline = RawPipeline.from_meta(meta, f"{config.data.dataset}/dataset.json")
            split = config.data.split
            held = set(split.heldout_views) | set(split.validation_views) | set(split.heldout_objects)
            relit_views = [
                rv.load_relit_view(
                    Session(v["session"], pipeline=pipeline),
                    target_scale=meta["target_scale"],
                    sequences=tuple(config.loss.relit_sequences),
                )
                for v in meta["views"]
                if v["name"] not in held and v["object"] not in held
            ]
            if not relit_views:
                raise ValueError("loss.weights.relit > 0 but every view of the dataset is held out")
        terms["relit"] = relit_loss.make_relit_term(
            list(relit_views),
            k=int(meta["k"]),
            crop=int(relit_cfg.crop),
            patterns_per_step=int(relit_cfg.patterns_per_step) or None,
            dense=predictor.relit_renderer(int(relit_cfg.halo)),
        )
    return terms


def check_dataset_agrees(config: ml_collections.ConfigDict, ds: FootprintDataset) -> None:
    """An error naming both where a config key that the dataset fixes disagrees with it: a run must
    not record a tile size it did not train at. (``data.targets`` only tells the pipeline what to
    extract; the dataset's own kind is what the report reads.)"""
    fixed = {"k": ds.k}
    for key, have in fixed.items():
        want = config.data[key]
        if want != have:
            raise ValueError(
                f"config data.{key}={want!r} but the dataset {ds.root} was extracted with {key}={have!r}; "
                f"set --config.data.{key}={have!r} or extract a dataset with {key}={want!r}"
            )


def _splits(config: ml_collections.ConfigDict, ds: FootprintDataset):
    """The split config, each sample's label, the training indices and the evaluated splits."""
    split_cfg = SplitConfig(
        **{k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in config.data.split.to_dict().items()}
    )
    labels = ds.split(split_cfg)
    eval_splits = {
        name: np.flatnonzero(labels == code)
        for name, code in (("test", TEST), ("heldout_view", 2), ("heldout_object", 3))
    }
    return split_cfg, labels, np.flatnonzero(labels == TRAIN), {k: v for k, v in eval_splits.items() if len(v)}


def _shardings(bs: int, *, quiet: bool = False) -> tuple[NamedSharding, NamedSharding]:
    """Batch and replicated shardings over the devices ``bs`` splits evenly over (said when fewer
    than all of them)."""
    mesh = tr.device_mesh(bs)
    if not quiet and mesh.size < jax.local_device_count():
        print(
            f"sssjax train: data.batch_size={bs} splits evenly over {mesh.size} of the "
            f"{jax.local_device_count()} local devices; training on {mesh.size}",
            file=sys.stderr,
        )
    return NamedSharding(mesh, P("batch")), NamedSharding(mesh, P())


def train_and_evaluate(
    config: ml_collections.ConfigDict,
    workdir: str | os.PathLike,
    *,
    extra_terms: Mapping[str, Callable] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train per ``config`` into the run folder ``workdir`` (:mod:`sssjax.io.run`; resuming from
    its newest checkpoint); returns the final evaluation metrics per split. The predictor
    (:mod:`sssjax.predictors`, by the model's name) gives the batches, the start and the footprint
    loss; the other loss terms are :func:`config_terms` unless ``extra_terms`` gives them
    (experiments that build a term of their own). Batches are a pure function of the seed and the
    step, so a resumed run sees the same data as an uninterrupted one."""
    tr.validate_config(config)
    refuse_output_in_session(workdir, "--workdir")
    run = RunFolder(workdir).claim("train", "--workdir")  # never a file another program wrote
    run.check_resume(config)  # before config.json is rewritten: a refused resume leaves the run as it was
    workdir = run.path
    ds = FootprintDataset(config.data.dataset)
    check_dataset_agrees(config, ds)
    split_cfg, labels, train_idx, eval_splits = _splits(config, ds)
    if int(config.data.batch_size) < 1:
        raise ValueError(f"data.batch_size={int(config.data.batch_size)}: expected a positive batch size")
    predictor = predictors.for_dataset(config, ds)
    training = predictor.training(config, ds, labels, split_cfg, train_idx)  # its data exist before anything is written
    batch_sharding, replicated = _shardings(training.batch_size)
    steps = int(config.train.steps)
    if config.train.epochs:
        steps = int(config.train.epochs) * max(1, len(train_idx) // training.batch_size)
    optimizer = tr.make_optimizer(config.optim, steps)  # a schedule longer than the run fails here, before any write
    if predictor.basis is not None:  # relight and evaluate read it (a tile run's footprints are relit through it)
        run.write_basis(predictor.basis)
    init_key, train_key = jax.random.split(jax.random.key(int(config.train.seed)))
    state = tr.create_state(init_key, predictor.model, optimizer, k=ds.k, in_channels=int(ds.meta["in_channels"]))
    state = training.start(state)
    run.write_config(config)
    clear_partial_checkpoints(workdir)
    ckpts = run.checkpoints(int(config.train.ckpt_every), fingerprint=config_fingerprint(config))
    start = ckpts.latest_step()
    if start is not None:
        state = ckpts.restore(start, state)
    state = jax.device_put(state, replicated)
    start_step = int(state.step)

    if extra_terms is None:
        extra_terms = config_terms(config, ds.meta, predictor)
    step_fn = tr.make_train_step(predictor, config.loss, extra_terms, footprint_term=training.footprint_term)
    train_step = jax.jit(step_fn, donate_argnums=0)
    evaluate = training.evaluator(
        eval_splits, jax.jit(tr.make_eval_step(predictor)), batch_sharding, int(config.eval.max_samples)
    )
    state, results = tr.fit(
        state,
        train_step,
        train_key,
        training.batch_source(start_step, batch_sharding),
        steps=steps,
        log=run.metric_log(resume_step=start_step),
        checkpoints=ckpts,
        log_every=int(config.train.log_every),
        eval_every=int(config.train.eval_every),
        evaluate=evaluate,
        progress=progress,
        desc=f"train {workdir.name}",
    )
    results["train_samples"] = training.samples
    (workdir / "final_metrics.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


def mean_footprint_baseline(ds: FootprintDataset, train_idx: np.ndarray, test_idx: np.ndarray) -> dict[str, float]:
    """Footprint metrics of predicting the training mean tile everywhere (a baseline)."""
    mean = np.zeros((ds.k, ds.k, ds.meta["channels"]), np.float64)
    for s in range(0, len(train_idx), 4096):
        mean += ds.take(train_idx[s : s + 4096], ("targets",))["targets"].sum(0)
    mean = (mean / max(len(train_idx), 1)).astype(np.float32)
    t = ds.take(test_idx, ("targets",))["targets"]
    pred = np.broadcast_to(mean, t.shape)
    return {
        "mse": float(np.mean((pred - t) ** 2)),
        "psnr": float(np.mean(metrics.psnr(pred, t))),
        "loss_mse": float(np.mean((pred - t) ** 2)),
    }
