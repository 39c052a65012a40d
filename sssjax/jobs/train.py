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
from typing import Any, Callable, Iterator, Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from sssjax import metrics, relit_loss, train as tr
from sssjax.io.dataset import TEST, TRAIN, FootprintDataset, SplitConfig
from sssjax.io.run import RunFolder, clear_partial_checkpoints, config_fingerprint
from sssjax.io.session import RawPipeline, Session, refuse_output_in_session
from sssjax.jobs import relit_views as rv
from sssjax.models import dense as dense_lib

BATCH_KEYS = tr.BATCH_KEYS


def _train_batches(ds: FootprintDataset, idx: np.ndarray, bs: int, seed: int, start_step: int) -> Iterator:
    spe = len(idx) // bs
    if spe == 0:
        raise ValueError(f"the training split has {len(idx)} samples, fewer than one batch of {bs}")
    step = start_step
    while True:
        epoch, skip = divmod(step, spe)
        it = ds.batches(idx, bs, seed=seed, epoch=epoch, names=BATCH_KEYS)
        for i, b in enumerate(it):
            if i < skip:
                continue
            yield b
            step += 1


def evaluate_split(
    eval_step, params, ds: FootprintDataset, indices: np.ndarray, *, batch_size: int, sharding, max_samples: int = 0
) -> dict[str, float]:
    """Mean footprint metrics over (a deterministic subset of) ``indices``."""
    idx = tr._eval_indices(indices, max_samples)
    n_dev = sharding.mesh.size if sharding is not None else 1
    bs = max(n_dev, (batch_size // n_dev) * n_dev)
    sums: dict[str, list[float]] = {}
    for s in range(0, len(idx) - len(idx) % bs, bs):
        batch = tr.prepare_batch(ds.take(idx[s : s + bs], BATCH_KEYS), ds.meta["target_scale"], sharding)
        tr._add_finite(sums, jax.device_get(eval_step(params, batch)))
    return tr._means(sums)


class DenseData:
    """The dense predictor's training data: crops of the training views' HF images and
    coefficient maps (:meth:`sssjax.io.dataset.FootprintDataset.dense`), with a weight of 1 on
    every fitted pixel outside the test blocks (the split of the tile samples, carried over: a
    block holding a test sample is left out whole) and 0 elsewhere; held-out views take no part.

    ``batch(step)`` is a pure function of ``(seed, step)``: a resumed run sees the same crops.
    """

    def __init__(
        self, ds: FootprintDataset, labels: np.ndarray, split: SplitConfig, *, crop: int, seed: int, margin: int = 0
    ):
        dense = ds.dense()
        self.inputs = np.asarray(dense["dense_inputs"], np.float32)
        self.coeffs = np.asarray(dense["dense_coeffs"], np.float32)
        self.light = np.asarray(dense["dense_light"], np.float32)
        weight = np.asarray(dense["dense_mask"], bool).copy()
        v, h, w = weight.shape
        if not 1 <= crop <= min(h, w):
            raise ValueError(f"config data.dense.crop={crop}: expected 1 to the views' {min(h, w)} pixels")
        coords = np.asarray(ds.arrays["coords"], np.int64)
        view_id = np.asarray(ds.arrays["view_id"], np.int64)
        block = split.block or 2 * ds.k
        for vi in range(v):
            mine = view_id == vi
            if np.any(labels[mine] > TEST):  # a held-out view or object
                weight[vi] = False
                continue
            test = coords[mine & (labels == TEST)]
            if split.kind == "blocked":
                for by, bx in {(int(y) // block, int(x) // block) for y, x in test}:
                    weight[vi, by * block : (by + 1) * block, bx * block : (bx + 1) * block] = False
            else:
                weight[vi, test[:, 0], test[:, 1]] = False
        self.weight = weight.astype(np.float32)
        self.pixels = np.argwhere(weight)  # (N, 3) [view, y, x]
        if len(self.pixels) == 0:
            raise ValueError("the dense predictor has no training pixel (every view held out or in the test split)")
        if not 0 <= margin < (crop + 1) // 2:
            raise ValueError(f"config data.dense.margin={margin}: expected 0 to less than half the crop ({crop})")
        self.crop, self.seed, self.margin = int(crop), int(seed), int(margin)

    def mean_coeffs(self, *, relative: bool = False) -> np.ndarray:
        """``(R', C)`` mean coefficients of the training pixels (``relative``: per unit of the
        measured light, over pixels that received light)."""
        v, y, x = self.pixels.T
        a = self.coeffs[v, y, x]
        if not relative:
            return a.mean(axis=0)
        light = self.light[v, y, x][:, None, :]  # (N, 1, C)
        lit = light > 1e-3 * max(float(light.max()), 1e-30)
        return np.where(lit, a / np.where(lit, light, 1.0), 0.0).sum(0) / np.maximum(lit.sum(0), 1)

    def batch(self, step: int, size: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng([self.seed, step])
        _, h, w = self.weight.shape
        s = self.crop
        m = self.margin
        pick = self.pixels[rng.integers(0, len(self.pixels), size)]
        off = rng.integers(m, s - m, (size, 2))
        y0 = np.clip(pick[:, 1] - off[:, 0], 0, h - s)
        x0 = np.clip(pick[:, 2] - off[:, 1], 0, w - s)
        iy = y0[:, None] + np.arange(s)  # (B, S)
        ix = x0[:, None] + np.arange(s)
        v = pick[:, 0, None, None]
        yy, xx = iy[:, :, None], ix[:, None, :]
        weight = self.weight[v, yy, xx]
        if m:
            # Pixels within `margin` of a crop edge that cuts the image saw less context than they
            # will in a whole view: not supervised (at the image's own edges the context is the same).
            r = np.arange(s)
            cut_y = ((r[None] < m) & (y0[:, None] > 0)) | ((r[None] >= s - m) & (y0[:, None] + s < h))
            cut_x = ((r[None] < m) & (x0[:, None] > 0)) | ((r[None] >= s - m) & (x0[:, None] + s < w))
            weight = weight * ~(cut_y[:, :, None] | cut_x[:, None, :])
        return {
            "inputs": self.inputs[v, yy, xx],
            "coeffs": self.coeffs[v, yy, xx],
            "weight": weight,
            "light": self.light[v, yy, xx],
        }


def evaluate_dense(
    view_map: Callable[[int], jax.Array],
    ds: FootprintDataset,
    indices: np.ndarray,
    *,
    basis: np.ndarray,
    max_samples: int = 0,
) -> dict[str, float]:
    """Mean footprint metrics of a dense model over (a deterministic subset of) ``indices``, read
    at the samples' pixels of their views' coefficient maps ``view_map(view_id) -> (H, W, R', C)``
    (each predicted in one pass)."""
    idx = tr._eval_indices(indices, max_samples)
    if not len(idx):
        return {}
    d = ds.take(idx, ("targets", "coords", "view_id"))
    sums: dict[str, list[float]] = {}
    for vi in np.unique(d["view_id"]):
        sel = d["view_id"] == vi
        pred = dense_lib.footprints_at(view_map(int(vi)), jnp.asarray(d["coords"][sel], jnp.int32), jnp.asarray(basis))
        tr._add_finite(sums, jax.device_get(metrics.footprint_metrics(pred, jnp.asarray(d["targets"][sel]))))
    return tr._means(sums)


def config_terms(
    config: ml_collections.ConfigDict, meta: Mapping[str, Any], *, relit_views: Sequence[Any] | None = None
) -> dict[str, Callable]:
    """The loss terms beside ``footprint`` that ``config.loss.weights`` switches on, built from the
    config and the dataset's metadata: ``relit`` (the relit-image loss,
    :func:`sssjax.relit_loss.make_relit_term`, K ``meta["k"]``) on crops of
    ``config.loss.relit.crop`` pixels (default 16), over ``config.loss.relit.patterns_per_step``
    random patterns per step (0 or unset: all).

    Its views are ``relit_views`` (:class:`sssjax.relit_loss.RelitView`, e.g. adaptation's view
    without dot captures, :mod:`sssjax.jobs.adapt`), or by default the dataset's training views
    over the captures ``config.loss.relit_sequences`` (``"dots"`` trains on the dot frames).

    A dense model (:func:`is_dense`) is rendered as ``sssjax relight`` renders it: the crop's
    region predicted in one pass with ``config.loss.relit.halo`` pixels of context (default 8) and
    relit by FFT convolutions in the dataset's basis (:class:`sssjax.relit_loss.DenseRelit`)."""
    terms: dict[str, Callable] = {}
    if float(config.loss.weights.get("relit", 0.0)) > 0:
        relit_cfg = config.loss.get("relit", None)
        crop = int(relit_cfg.get("crop", 16)) if relit_cfg is not None else 16
        pps = int(relit_cfg.get("patterns_per_step", 0) or 0) if relit_cfg is not None else 0
        if relit_views is None:
            pipeline = RawPipeline.from_meta(meta, f"{config.data.dataset}/dataset.json")
            split = config.data.split
            held = set(split.heldout_views) | set(split.get("validation_views", [])) | set(split.heldout_objects)
            seqs = tuple(config.loss.get("relit_sequences", ("psp_hf", "relight")))
            relit_views = [
                rv.load_relit_view(
                    Session(v["session"], pipeline=pipeline),
                    target_scale=meta["target_scale"],
                    sequences=seqs,
                )
                for v in meta["views"]
                if v["name"] not in held and v["object"] not in held
            ]
            if not relit_views:
                raise ValueError("loss.weights.relit > 0 but every view of the dataset is held out")
        dense = None
        if tr.is_dense(config):
            basis = FootprintDataset(config.data.dataset).basis()
            model, parameterisation = tr.build_model(config.model, basis_size=len(basis))
            halo = int(relit_cfg.get("halo", 8)) if relit_cfg is not None else 8
            if halo < 0:
                raise ValueError(f"loss.relit.halo={halo}: expected pixels of context >= 0")
            dense = relit_loss.DenseRelit(
                model, jnp.asarray(basis, jnp.float32), relative=parameterisation == tr.DENSE_ENERGY, halo=halo
            )
        terms["relit"] = relit_loss.make_relit_term(
            list(relit_views), k=int(meta["k"]), crop=crop, patterns_per_step=pps or None, dense=dense
        )
    return terms


def check_dataset_agrees(config: ml_collections.ConfigDict, ds: FootprintDataset) -> None:
    """An error naming both where a config key that the dataset fixes disagrees with it: a run must
    not record a tile size it did not train at. (``data.targets`` only tells the pipeline what to
    extract; the dataset's own kind is what the report reads.)"""
    fixed = {"k": ds.k}
    for key, have in fixed.items():
        want = config.data.get(key)
        if want is not None and want != have:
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


def _dense_start(state, dense_data: DenseData, parameterisation: str):
    """Start a dense model from the training pixels' mean coefficients everywhere: the head's bias,
    with its kernel zero (a random head adds O(1) noise to coefficients of order 0.01-0.1)."""
    params = dict(state.params)
    mean = dense_data.mean_coeffs(relative=parameterisation == tr.DENSE_ENERGY)
    params["head"] = dict(
        params["head"],
        bias=jnp.asarray(mean.reshape(-1), jnp.float32),
        kernel=jnp.zeros_like(params["head"]["kernel"]),
    )
    return state.replace(params=params)


def _dense_parts(model, parameterisation: str, basis: np.ndarray, ds: FootprintDataset):
    """A dense model's footprint loss term (coefficient maps against the targets' maps) and its
    jitted whole-view prediction ``apply_view(params, inputs, light)``."""
    r, tile_values = len(basis), ds.k * ds.k * int(ds.meta["channels"])
    relative = parameterisation == tr.DENSE_ENERGY

    def footprint_term(params, batch):
        light = batch["light"] if relative else None
        pred = dense_lib.apply_dense(model, params, batch["inputs"], basis_size=r, light=light)
        return dense_lib.dense_loss(pred, batch["coeffs"], batch["weight"], tile_values=tile_values)

    apply_view = jax.jit(
        lambda p, x, light: dense_lib.apply_dense(model, p, x, basis_size=r, light=light if relative else None)
    )
    return footprint_term, apply_view


def _evaluator(config, ds, eval_splits, *, eval_step, bs, sharding, dense_data=None, apply_view=None, basis=None):
    """``evaluate(params) -> {split: footprint metrics}`` over the evaluated splits (a dense model
    read at the samples' pixels of its one-pass view maps)."""
    max_samples = int(config.eval.max_samples)

    def evaluate_all(params) -> dict[str, Any]:
        if dense_data is not None:
            maps: dict[int, jax.Array] = {}  # each view predicted once per evaluation, for every split

            def view_map(vi: int) -> jax.Array:
                if vi not in maps:
                    x, e = dense_data.inputs[vi : vi + 1], dense_data.light[vi : vi + 1]
                    maps[vi] = apply_view(params, jnp.asarray(x), jnp.asarray(e))[0]
                return maps[vi]

            return {
                name: evaluate_dense(view_map, ds, idx, basis=basis, max_samples=max_samples)
                for name, idx in eval_splits.items()
            }
        return {
            name: evaluate_split(eval_step, params, ds, idx, batch_size=bs, sharding=sharding, max_samples=max_samples)
            for name, idx in eval_splits.items()
        }

    return evaluate_all


def _initial_state(config, ds: FootprintDataset, basis, labels: np.ndarray, split_cfg: SplitConfig):
    """The model, its parameterisation, the initial train state, the step key and (a dense model)
    its training data, whose mean coefficients start the head."""
    model, parameterisation = tr.build_model(config.model, basis_size=None if basis is None else len(basis))
    init_key, train_key = jax.random.split(jax.random.key(int(config.train.seed)))
    state = tr.create_state(
        init_key, model, tr.make_optimizer(config.optim), k=ds.k, in_channels=int(ds.meta["in_channels"])
    )
    dense_data = None
    if basis is not None and tr.is_dense(config):
        dc = config.data.dense
        seed = int(config.train.seed)
        dense_data = DenseData(ds, labels, split_cfg, crop=int(dc.crop), margin=int(dc.margin), seed=seed)
        state = _dense_start(state, dense_data, parameterisation)
    return model, parameterisation, state, train_key, dense_data


def _batch_source(ds, train_idx, dense_data, *, bs: int, seed: int, start_step: int, sharding) -> Callable:
    """``batch_at(step)``: a dense model's crops of ``(seed, step)``, or the tile batches of
    ``(seed, epoch)`` in order from ``start_step`` (called with ``start_step``, +1, ...)."""
    if dense_data is not None:
        return lambda step: jax.device_put(dense_data.batch(step, bs), sharding)
    batches = _train_batches(ds, train_idx, bs, seed, start_step)
    scale = float(ds.meta["target_scale"])
    return lambda step: tr.prepare_batch(next(batches), scale, sharding)


def train_and_evaluate(
    config: ml_collections.ConfigDict,
    workdir: str | os.PathLike,
    *,
    extra_terms: Mapping[str, Callable] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train per ``config`` into the run folder ``workdir`` (:mod:`sssjax.io.run`; resuming from
    its newest checkpoint); returns the final evaluation metrics per split. The loss terms are
    :func:`config_terms` unless ``extra_terms`` gives them (experiments that build a term of their
    own). Batches are a pure function of ``(config.train.seed, epoch)`` (a dense model's crops of
    ``(seed, step)``), so a resumed run sees the same data as an uninterrupted one."""
    tr.validate_config(config)
    refuse_output_in_session(workdir, "--workdir")
    run = RunFolder(workdir).claim("train", "--workdir")  # never a file another program wrote
    run.check_resume(config)  # before config.json is rewritten: a refused resume leaves the run as it was
    workdir = run.path
    ds = FootprintDataset(config.data.dataset)
    check_dataset_agrees(config, ds)
    split_cfg, labels, train_idx, eval_splits = _splits(config, ds)
    bs = int(config.data.batch_size)
    if bs < 1:
        raise ValueError(f"data.batch_size={bs}: expected a positive batch size")
    dense = tr.is_dense(config)
    batch_sharding, replicated = _shardings(bs)
    if dense:
        ds.dense()  # its maps exist (a clear error for crop-target datasets) before anything is written
        bs = int(config.data.dense.batch)
        batch_sharding, replicated = _shardings(bs, quiet=True)
    basis = ds.basis() if dense else None
    # A dense run predicts coefficients in the dataset's basis; a tile run's footprints are
    # relit through the same basis (sssjax.relight.tile_coefficient_map). relight/evaluate read it.
    run_basis_arr = basis if dense else (ds.basis() if ds.has_basis() else None)
    if run_basis_arr is not None:
        run.write_basis(run_basis_arr)
    model, parameterisation, state, train_key, dense_data = _initial_state(config, ds, basis, labels, split_cfg)
    predict = tr.make_predict(model, parameterisation, max_log2=float(config.model.max_log2), basis=basis)
    run.write_config(config)
    clear_partial_checkpoints(workdir)
    ckpts = run.checkpoints(int(config.train.ckpt_every), fingerprint=config_fingerprint(config))
    start = ckpts.latest_step()
    if start is not None:
        state = ckpts.restore(start, state)
    state = jax.device_put(state, replicated)
    start_step = int(state.step)

    if extra_terms is None:
        extra_terms = config_terms(config, ds.meta)
    footprint_term, apply_view = _dense_parts(model, parameterisation, basis, ds) if dense else (None, None)
    train_step = jax.jit(
        tr.make_train_step(predict, config.loss, extra_terms, footprint_term=footprint_term), donate_argnums=0
    )
    eval_step = jax.jit(tr.make_eval_step(predict))
    steps = int(config.train.steps)
    if config.train.epochs:
        steps = int(config.train.epochs) * max(1, len(train_idx) // bs)
    evaluate_all = _evaluator(
        config, ds, eval_splits, eval_step=eval_step, bs=bs, sharding=batch_sharding,
        dense_data=dense_data, apply_view=apply_view, basis=basis,
    )  # fmt: skip
    batch_at = _batch_source(ds, train_idx, dense_data, bs=bs, seed=int(config.train.seed), start_step=start_step,
                             sharding=batch_sharding)  # fmt: skip
    state, results = tr.fit(
        state,
        train_step,
        train_key,
        batch_at,
        steps=steps,
        log=run.metric_log(resume_step=start_step),
        checkpoints=ckpts,
        log_every=int(config.train.log_every),
        eval_every=int(config.train.eval_every),
        evaluate=evaluate_all,
        progress=progress,
        desc=f"train {workdir.name}",
    )
    results["train_samples"] = int(len(dense_data.pixels) if dense else len(train_idx))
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
