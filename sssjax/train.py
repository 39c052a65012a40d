"""Training of footprint models (paper, Method "Learning Footprint Prediction").

``train_and_evaluate(config, workdir)`` trains the configured model on a footprint dataset:
optax (Adam, lr 1e-4 by default), a pure jitted ``train_step(state, batch, key) -> (state,
metrics)`` with the state donated, data parallel over all local devices (a ``jax.sharding.Mesh``
with one ``batch`` axis: batches are sharded, the state replicated), orbax checkpoints with
automatic resume from the newest one in ``workdir``, TensorBoard (tensorboardX) plus a JSONL
copy of every logged metric, a progress bar, periodic evaluation on the test split (footprint
MSE, PSNR, SSIM), and a loud stop on a non-finite loss.

Losses are a dict of weighted terms (``config.loss.weights``); a term is computed only when its
weight is > 0 (docs/design.md). ``footprint`` is the configured footprint loss; ``relit`` (the
relit-image loss, :func:`config_terms`) is built from the config and the dataset, so the CLI, the
demo and every sweep train the same loss for the same config.

Batches are a pure function of ``(config.train.seed, epoch)`` and the step key is
``fold_in(key, step)``, so a resumed run continues the same loss curve as an uninterrupted one.

The loop (:func:`fit`), the state (:func:`create_state`), the step (:func:`make_train_step`), the
optimiser (:func:`make_optimizer`), the loss terms (:func:`config_terms`) and the checkpoints
(:func:`checkpoint_manager`) are also how a trained run is adapted to a new view
(:mod:`sssjax.jobs.adapt`): one way through the code to a run folder.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax.training import train_state
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from sssjax import losses, metrics
from sssjax.io.dataset import TEST, TRAIN, FootprintDataset, SplitConfig
from sssjax.io.outputs import claim_outputs, json_has
from sssjax.io.session import refuse_output_in_session
from sssjax.models import DENSE_MODELS, dense as dense_lib, footprint as fp_param, get_model

BATCH_KEYS = ("inputs", "targets", "light")


class TrainState(train_state.TrainState):
    """Flax TrainState (step, params, opt_state); the model is applied through ``apply_fn``."""


class NonFiniteLoss(FloatingPointError):
    """The loss became NaN or infinite; training stops instead of writing garbage."""


# The parameterisations of dense models (sssjax.models.dense): basis coefficients, or coefficients
# per unit of the measured light (config.model.parameterisation "raw" / "energy_*").
DENSE, DENSE_ENERGY = "dense", "dense_energy"


def is_dense(config: ml_collections.ConfigDict) -> bool:
    """The config trains a dense predictor (``model.name`` in :data:`sssjax.models.DENSE_MODELS`)."""
    model = config.get("model", None) or {}
    return model.get("name", "attention_unet") in DENSE_MODELS


def build_model(model_cfg: Mapping[str, Any], *, basis_size: int | None = None):
    """The network of ``config.model`` and its parameterisation. Dense models' ``R' C`` output
    channels are coefficients in a basis of ``basis_size`` functions: ``"dense"`` (absolute, for
    ``parameterisation = "raw"``) or ``"dense_energy"`` (per unit of the measured light, for the
    energy parameterisations)."""
    cfg = dict(model_cfg)
    name = cfg.pop("name", "attention_unet")
    parameterisation = fp_param.check(cfg.pop("parameterisation", "raw"))
    cfg.pop("max_log2", None)
    channels = cfg.pop("channels", 3)
    if "features" in cfg:
        cfg["features"] = tuple(cfg["features"])
    if name in DENSE_MODELS:
        if not basis_size:
            raise ValueError(f"model.name={name!r} predicts basis coefficients: it needs the dataset's basis size")
        if cfg.get("norm", "group") in ("group", "batch"):
            raise ValueError(
                f"model.norm={cfg.get('norm', 'group')!r} with model.name={name!r}: its statistics span the whole "
                "image, so a pixel's coefficients would depend on the crop or view around it; use a per-pixel "
                "norm, model.norm='layer' (or 'none')"
            )
        cfg["out_channels"] = int(basis_size) * channels
        cfg["output_activation"] = "none"  # coefficients take either sign
        return get_model(name, **cfg), DENSE if parameterisation == "raw" else DENSE_ENERGY
    cfg["out_channels"] = fp_param.network_channels(parameterisation, channels)
    cfg["output_activation"] = fp_param.network_activation(parameterisation, cfg.get("output_activation", "softplus"))
    return get_model(name, **cfg), parameterisation


def make_predict(model, parameterisation: str, *, max_log2: float = 1.0, basis: np.ndarray | None = None) -> Callable:
    """``predict(params, inputs (B,K,K,Cin), energy (B,C)) -> footprints (B,K,K,C)`` in target units
    (a dense model read at each tile's centre, :func:`sssjax.models.dense.tile_predict`)."""
    if parameterisation in (DENSE, DENSE_ENERGY):
        return dense_lib.tile_predict(model, basis, relative=parameterisation == DENSE_ENERGY)

    def predict(params, inputs, energy):
        out = model.apply({"params": params}, inputs)
        return fp_param.to_footprint(out, energy, parameterisation=parameterisation, max_log2=max_log2)

    return predict


def make_optimizer(optim_cfg: Mapping[str, Any]) -> optax.GradientTransformation:
    """optax optimiser by name (``adam``, ``adamw``, ``sgd``) with an optional grad-norm clip."""
    name = optim_cfg.get("name", "adam")
    lr = float(optim_cfg.get("lr", 1e-4))
    if not hasattr(optax, name):
        raise ValueError(f"optim.name {name!r} is not an optax optimiser")
    opt = getattr(optax, name)(lr)
    clip = optim_cfg.get("clip_norm", 0.0)
    return optax.chain(optax.clip_by_global_norm(clip), opt) if clip else opt


def create_state(
    key: jax.Array | None, model, optimizer, *, k: int, in_channels: int, params: Any | None = None
) -> TrainState:
    """A fresh :class:`TrainState` (step 0, the optimiser's initial state) of ``model``: its params
    initialised from ``key`` for ``(1, k, k, in_channels)`` inputs, or ``params`` as given (a trained
    model fine-tuned: :mod:`sssjax.jobs.adapt`; ``key`` is then unused)."""
    if params is None:
        # One compiled init instead of hundreds of op-by-op dispatches (seconds under load).
        params = jax.jit(model.init)(key, jnp.zeros((1, k, k, in_channels), jnp.float32))["params"]
    return TrainState.create(apply_fn=model.apply, params=params, tx=optimizer)


def make_train_step(
    predict: Callable,
    loss_cfg: Mapping[str, Any],
    extra_terms: Mapping[str, Callable] | None = None,
    *,
    footprint_term: Callable | None = None,
) -> Callable:
    """Pure ``train_step(state, batch, key) -> (state, metrics)``.

    ``extra_terms[name](params, predict, batch, key) -> scalar`` adds named loss terms (e.g. the
    relit-image loss); each is computed only when its weight is > 0. ``footprint_term(params,
    batch) -> scalar`` replaces the configured footprint loss on tiles (the dense predictor's
    :func:`sssjax.models.dense.dense_loss` on crops). With the footprint weight 0 the batch may be
    empty (``{}``: adaptation's relit term reads its view, :mod:`sssjax.jobs.adapt`).
    """
    weights = dict(loss_cfg.get("weights", {"footprint": 1.0}))
    name = loss_cfg.get("name", "mse")
    kwargs = dict(loss_cfg.get("kwargs", {}))
    extra_terms = dict(extra_terms or {})
    for term, w in weights.items():
        if w > 0 and term != "footprint" and term not in extra_terms:
            raise ValueError(
                f"loss.weights names term {term!r} with weight {w}, but no such term is available "
                f"(available: {['footprint', *extra_terms]})"
            )

    def loss_fn(params, batch, key):
        terms = {}
        if weights.get("footprint", 0) > 0 and footprint_term is not None:
            terms["footprint"] = footprint_term(params, batch)
        elif weights.get("footprint", 0) > 0:
            pred = predict(params, batch["inputs"], batch["energy"])
            terms["footprint"] = losses.footprint_loss(pred, batch["targets"], name=name, **kwargs)
        for i, (term, fn) in enumerate(extra_terms.items()):
            if weights.get(term, 0) > 0:
                terms[term] = fn(params, predict, batch, jax.random.fold_in(key, i))
        total, logged = losses.combine(terms, {t: weights[t] for t in terms})
        return total, logged

    def train_step(state: TrainState, batch: Mapping[str, jax.Array], key: jax.Array):
        step_key = jax.random.fold_in(key, state.step)
        (total, logged), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, step_key)
        new_state = state.apply_gradients(grads=grads)
        updates = jax.tree.map(lambda a, b: a - b, new_state.params, state.params)
        out = dict(logged)
        out["loss"] = total
        out["grad_norm"] = optax.global_norm(grads)
        out["update_norm"] = optax.global_norm(updates)
        return new_state, out

    return train_step


def make_eval_step(predict: Callable) -> Callable:
    def eval_step(params, batch):
        return metrics.footprint_metrics(predict(params, batch["inputs"], batch["energy"]), batch["targets"])

    return eval_step


def data_parallel_count(n_devices: int, batch_size: int) -> int:
    """The most of ``n_devices`` that split ``batch_size`` evenly: the largest divisor of the
    batch that is at most the device count (e.g. 4 of 6 devices for a batch of 64)."""
    if n_devices < 1 or batch_size < 1:
        raise ValueError(f"need at least one device and one sample, got {n_devices} devices, batch {batch_size}")
    return max(d for d in range(1, min(n_devices, batch_size) + 1) if batch_size % d == 0)


def device_mesh(batch_size: int | None = None) -> Mesh:
    """A 1-D mesh over the local devices, axis ``batch`` (data parallel): all of them, or with
    ``batch_size`` the most that divide it evenly (:func:`data_parallel_count`)."""
    devices = jax.local_devices()
    n = len(devices) if batch_size is None else data_parallel_count(len(devices), batch_size)
    return Mesh(np.array(devices[:n]), ("batch",))


def prepare_batch(batch: Mapping[str, np.ndarray], scale: float, sharding: NamedSharding | None) -> dict:
    """Host batch -> device arrays; ``energy`` is the measured light in target units."""
    out = {
        "inputs": batch["inputs"],
        "targets": batch["targets"],
        "energy": np.asarray(batch["light"], np.float32) * np.float32(scale),
    }
    out = {k: np.asarray(v, np.float32) for k, v in out.items()}
    return jax.device_put(out, sharding) if sharding is not None else out


def evaluate_split(
    eval_step, params, ds: FootprintDataset, indices: np.ndarray, *, batch_size: int, sharding, max_samples: int = 0
) -> dict[str, float]:
    """Mean footprint metrics over (a deterministic subset of) ``indices``."""
    idx = _eval_indices(indices, max_samples)
    n_dev = sharding.mesh.size if sharding is not None else 1
    bs = max(n_dev, (batch_size // n_dev) * n_dev)
    sums: dict[str, list[float]] = {}
    for s in range(0, len(idx) - len(idx) % bs, bs):
        batch = prepare_batch(ds.take(idx[s : s + bs], BATCH_KEYS), ds.meta["target_scale"], sharding)
        _add_finite(sums, jax.device_get(eval_step(params, batch)))
    return _means(sums)


def _eval_indices(indices: np.ndarray, max_samples: int) -> np.ndarray:
    """``indices`` sorted, thinned evenly to at most ``max_samples`` (0: all): the same evaluation
    samples at every step."""
    idx = np.sort(indices)
    if max_samples and len(idx) > max_samples:
        idx = idx[np.linspace(0, len(idx) - 1, max_samples).astype(int)]
    return idx


def _add_finite(sums: dict[str, list[float]], per_tile: Mapping[str, np.ndarray]) -> None:
    """Accumulate per-tile metrics, skipping non-finite values: the relative errors are undefined
    (inf / NaN) for a target with no energy or no tail, which a mean would otherwise swallow whole."""
    for key, v in per_tile.items():
        v = np.asarray(v, np.float64).ravel()
        ok = np.isfinite(v)
        acc = sums.setdefault(key, [0.0, 0.0])
        acc[0] += float(v[ok].sum())
        acc[1] += float(ok.sum())


def _means(sums: dict[str, list[float]]) -> dict[str, float]:
    return {k: (s / n if n else float("nan")) for k, (s, n) in sums.items()}


class MetricLog:
    """TensorBoard (tensorboardX) and a JSONL copy of every logged scalar."""

    def __init__(self, workdir: Path, *, resume_step: int | None = None):
        from tensorboardX import SummaryWriter

        self.tb = SummaryWriter(str(workdir / "tb"))
        self.path = workdir / "metrics.jsonl"
        if resume_step is not None:
            self.drop_after(resume_step)

    def drop_after(self, step: int) -> None:
        """Remove the JSONL rows of steps after ``step``: a run resumed from its checkpoint at
        ``step`` replays those steps and logs them again (an interrupt left them behind)."""
        if not self.path.is_file():
            return
        lines = [l for l in self.path.read_text().splitlines() if l.strip()]
        keep = [l for l in lines if json.loads(l).get("step", 0) <= step]
        if len(keep) != len(lines):
            tmp = self.path.with_name("metrics.partial.jsonl")
            tmp.write_text("".join(l + "\n" for l in keep))
            tmp.replace(self.path)

    def write(self, step: int, prefix: str, values: Mapping[str, float]) -> None:
        rec = {"step": int(step), "split": prefix}
        for k, v in values.items():
            self.tb.add_scalar(f"{prefix}/{k}", float(v), int(step))
            rec[k] = float(v)
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def close(self) -> None:
        self.tb.flush()
        self.tb.close()


def read_metrics(workdir: str | os.PathLike) -> list[dict[str, Any]]:
    path = Path(workdir) / "metrics.jsonl"
    return [json.loads(l) for l in path.read_text().splitlines() if l.strip()] if path.exists() else []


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


def fit(
    state: TrainState,
    train_step: Callable,
    key: jax.Array,
    batch_at: Callable[[int], Any],
    *,
    steps: int,
    workdir: Path,
    mngr,
    log_every: int,
    eval_every: int = 0,
    evaluate: Callable[[Any], Mapping[str, Mapping[str, float]]] | None = None,
    log_first: bool = False,
    progress: bool = True,
    desc: str = "train",
    fingerprint: str | None = None,
) -> tuple[TrainState, dict[str, Any]]:
    """The training loop of a run folder (training and adaptation alike).

    ``fingerprint`` (:func:`config_fingerprint`) is recorded beside every checkpoint it saves
    (``checkpoints/provenance.json``), so a resume can prove what the steps were trained with.

    Steps ``state, metrics = train_step(state, batch_at(step), key)`` from ``state.step`` up to
    ``steps`` (:func:`make_train_step`; the state may be donated). Every ``log_every`` steps and at
    the last (and at step 1 with ``log_first``) the metrics go to ``workdir/metrics.jsonl`` and
    TensorBoard (:class:`MetricLog`); a non-finite one stops the run with :class:`NonFiniteLoss`.
    With ``evaluate(params) -> {split: metrics}`` it evaluates every ``eval_every`` steps, at the
    last step, and once if there is nothing left to train. Checkpoints go through ``mngr``
    (:func:`checkpoint_manager`) at its interval and always at the last step.

    Returns the final state and the latest non-empty evaluation of each split.
    """
    import orbax.checkpoint as ocp
    from tqdm import tqdm

    from sssjax.io.space import check_space

    start = int(state.step)
    ckpt_bytes = sum(int(getattr(x, "nbytes", 0)) for x in jax.tree.leaves(state))
    ckpt_dir = workdir / "checkpoints"

    def check_ckpt_space():  # before each save: a full disk stops the run here, by name
        check_space(ckpt_dir, 2 * ckpt_bytes, what="a checkpoint", largest_file=ckpt_bytes)

    if start < steps:
        check_ckpt_space()
    log = MetricLog(workdir, resume_step=start)
    bar = tqdm(total=steps, initial=min(start, steps), desc=desc, unit="step", disable=not progress)
    results: dict[str, Any] = {}
    try:
        for step in range(start, steps):
            state, m = train_step(state, batch_at(step), key)
            done = step + 1
            if done % int(log_every) == 0 or done == steps or (log_first and done == 1):
                m = {k: float(v) for k, v in jax.device_get(m).items()}
                if not all(math.isfinite(v) for v in m.values()):
                    raise NonFiniteLoss(
                        f"non-finite training metrics at step {done}: {m}; stopping "
                        f"(last good checkpoint in {workdir / 'checkpoints'})"
                    )
                log.write(done, "train", m)
                bar.set_postfix(loss=f"{m['loss']:.3g}")
            if evaluate is not None and ((eval_every and done % int(eval_every) == 0) or done == steps):
                for name, res in evaluate(state.params).items():
                    if res:
                        log.write(done, name, res)
                        results[name] = res
            # The last step is always saved, whatever the interval: relight/evaluate use the newest
            # checkpoint and final_metrics.json describes the last step.
            if done == steps or mngr.should_save(done):
                check_ckpt_space()
                if fingerprint is not None:
                    record_provenance(ckpt_dir, done, fingerprint)
            mngr.save(done, args=ocp.args.StandardSave(state), force=done == steps)
            bar.update(1)
        if evaluate is not None and start >= steps:  # nothing to train: still report the evaluation
            results.update(evaluate(state.params))
    finally:
        bar.close()
        mngr.wait_until_finished()
        log.close()
    return state, results


def clear_partial_checkpoints(workdir: Path) -> list[str]:
    """Remove the temporary folders (``N.orbax-checkpoint-tmp*``) a save cut short by an interrupt
    leaves in ``workdir/checkpoints``, before a run resumes there; returns their names."""
    import shutil

    gone = []
    for p in sorted((Path(workdir) / "checkpoints").glob("*.orbax-checkpoint-tmp*")):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        gone.append(p.name)
    return gone


def checkpoint_manager(workdir: Path, every: int):
    import orbax.checkpoint as ocp

    # Synchronous saves: a failed write (a full disk) is one error in the training loop, not a
    # storm of tracebacks from orbax's writer threads after the loop has gone on.
    options = ocp.CheckpointManagerOptions(
        max_to_keep=2, save_interval_steps=max(1, every), create=True, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager((workdir / "checkpoints").absolute(), options=options)


def restore_params(workdir: str | os.PathLike, config: ml_collections.ConfigDict, *, k: int, in_channels: int):
    """The newest checkpoint's params of a run folder (for relighting and evaluation)."""
    import orbax.checkpoint as ocp

    workdir = Path(workdir)
    mngr = checkpoint_manager(workdir, 1)
    step = mngr.latest_step()
    if step is None:
        raise FileNotFoundError(
            f"{workdir / 'checkpoints'}: no checkpoint; train the run first "
            f"(`sssjax train --config ... --workdir {workdir}`)"
        )
    basis = run_basis(workdir) if is_dense(config) else None
    model, parameterisation = build_model(config.model, basis_size=None if basis is None else len(basis))
    state = create_state(jax.random.key(0), model, make_optimizer(config.optim), k=k, in_channels=in_channels)
    state = mngr.restore(step, args=ocp.args.StandardRestore(state))
    return state.params, model, parameterisation, step


def run_basis(workdir: str | os.PathLike) -> np.ndarray:
    """The footprint basis ``(R', K, K, C)`` a dense run predicts coefficients in, and a tile run's
    footprints are relit through (``RUN/basis.npy``, copied from the dataset when training starts;
    a tile run on a dataset without a basis has none)."""
    path = Path(workdir) / "basis.npy"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; a dense run stores its dataset's basis there when it trains")
    return np.load(path)


# Fields a resumed run may change: how long it trains and how often it logs, evaluates, saves.
RESUMABLE_FIELDS = (
    "train.steps",
    "train.epochs",
    "train.log_every",
    "train.eval_every",
    "train.ckpt_every",
    "eval.max_samples",
)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def validate_config(config: ml_collections.ConfigDict) -> None:
    """Out-of-range training settings are errors naming the key (before anything is written)."""

    def get(path: str):
        node = config
        for part in path.split("."):
            if not isinstance(node, ml_collections.ConfigDict) or part not in node:
                return None
            node = node[part]
        return node

    checks = [
        ("train.steps", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1 (a run of no steps trains nothing)"),
        ("train.log_every", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1"),
        ("train.eval_every", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1"),
        ("train.ckpt_every", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1"),
        ("data.batch_size", lambda v: isinstance(v, int) and v >= 1, "an integer >= 1"),
        ("optim.lr", lambda v: isinstance(v, (int, float)) and math.isfinite(v) and v > 0, "a number > 0"),
        ("data.split.test_fraction", lambda v: isinstance(v, (int, float)) and 0 <= v < 1, "in [0, 1)"),
    ]
    for path, ok, what in checks:
        v = get(path)
        if v is not None and (isinstance(v, bool) or not ok(v)):
            raise ValueError(f"config {path}={v!r}: expected {what}")
    epochs = get("train.epochs")
    if epochs is not None and epochs != 0 and not (isinstance(epochs, int) and epochs >= 1):
        raise ValueError(f"config train.epochs={epochs!r}: expected an integer >= 1 (or unset)")


def _resolved_flat(config: ml_collections.ConfigDict | dict) -> dict[str, Any]:
    """The flattened config as JSON values, the dataset path resolved (one dataset however spelled)."""
    d = json.loads(config.to_json_best_effort()) if isinstance(config, ml_collections.ConfigDict) else config
    flat = _flatten(d)
    if isinstance(flat.get("data.dataset"), str) and flat["data.dataset"]:
        flat["data.dataset"] = str(Path(flat["data.dataset"]).resolve())
    return flat


def config_fingerprint(config: ml_collections.ConfigDict) -> str:
    """SHA-256 of the config's fields that a resume may not change (all but :data:`RESUMABLE_FIELDS`)."""
    import hashlib

    flat = {k: v for k, v in _resolved_flat(config).items() if k not in RESUMABLE_FIELDS}
    return hashlib.sha256(json.dumps(flat, sort_keys=True, default=str).encode()).hexdigest()[:16]


def record_provenance(ckpt_dir: Path, step: int, fingerprint: str) -> None:
    """Record that checkpoint ``step`` was trained with the config ``fingerprint``
    (``ckpt_dir/provenance.json``: ``{step: fingerprint}``, written before the checkpoint)."""
    path = ckpt_dir / "provenance.json"
    try:
        rec = json.loads(path.read_text()) if path.is_file() else {}
    except ValueError:
        rec = {}
    rec[str(int(step))] = fingerprint
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    tmp = ckpt_dir / "provenance.partial.json"
    tmp.write_text(json.dumps(rec, indent=1, sort_keys=True) + "\n")
    tmp.replace(path)


def _check_provenance(workdir: Path, config: ml_collections.ConfigDict) -> None:
    """The newest checkpoint's recorded fingerprint must be the config's: config.json can be edited,
    the record beside the checkpoints is what they were trained with."""
    ckpt = workdir / "checkpoints"
    steps = [int(p.name) for p in ckpt.iterdir() if p.is_dir() and p.name.isdigit()]
    path = ckpt / "provenance.json"
    if not steps or not path.is_file():
        return
    try:
        rec = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path}: unreadable ({e}); the run's checkpoints cannot be resumed") from e
    latest = max(steps)
    have, want = rec.get(str(latest)), config_fingerprint(config)
    if have is not None and have != want:
        raise ValueError(
            f"{workdir}: checkpoint {latest} was trained with another config (fingerprint {have}, recorded in "
            f"{path}) than this one ({want}), although config.json agrees with it: was config.json edited? "
            "Resume with the config the run was trained with, or use a new --workdir"
        )


RUN_FILES = ("config.json", "basis.npy", "checkpoints", "metrics.jsonl", "final_metrics.json", "tb")


def claim_run_outputs(
    workdir: str | os.PathLike, verb: str, flag: str, extra: Sequence[str] = (), *, record: bool = True
) -> Path:
    """Claim a run folder's :data:`RUN_FILES` (and ``extra``) for ``sssjax verb``
    (:func:`sssjax.io.outputs.claim_outputs`): a folder holding a ``config.json`` or
    ``checkpoints`` that no earlier run of the verb wrote is refused, not overwritten."""
    return claim_outputs(
        workdir,
        RUN_FILES + tuple(extra),
        verb=verb,
        flag=flag,
        legacy=lambda d: json_has(d / "config.json", "data", "model"),
        record=record,
    )


def check_resume(workdir: Path, config: ml_collections.ConfigDict) -> None:
    """Refuse to resume a run folder whose checkpoints were trained with another config: a clear
    error naming the fields that differ (those in :data:`RESUMABLE_FIELDS` may change), and one
    when the config agrees with an edited config.json but not with the fingerprint recorded beside
    the newest checkpoint (:func:`record_provenance`)."""
    path = workdir / "config.json"
    if not path.is_file() or not (workdir / "checkpoints").is_dir() or not any((workdir / "checkpoints").iterdir()):
        return
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable ({e}); the run folder's checkpoints cannot be resumed") from e
    old, new = _resolved_flat(old), _resolved_flat(config)  # a dataset is the same however spelled
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k) and k not in RESUMABLE_FIELDS)
    if diff:
        shown = "; ".join(f"{k}: trained with {old.get(k)!r}, now given {new.get(k)!r}" for k in diff[:8])
        raise ValueError(
            f"{workdir}: holds checkpoints trained with another config ({shown}"
            f"{', ...' if len(diff) > 8 else ''}); resume with the same config "
            "(only the step count and logging intervals may change) or use a new --workdir"
        )
    _check_provenance(workdir, config)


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
    idx = _eval_indices(indices, max_samples)
    if not len(idx):
        return {}
    d = ds.take(idx, ("targets", "coords", "view_id"))
    sums: dict[str, list[float]] = {}
    for vi in np.unique(d["view_id"]):
        sel = d["view_id"] == vi
        pred = dense_lib.footprints_at(view_map(int(vi)), jnp.asarray(d["coords"][sel], jnp.int32), jnp.asarray(basis))
        _add_finite(sums, jax.device_get(metrics.footprint_metrics(pred, jnp.asarray(d["targets"][sel]))))
    return _means(sums)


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
        from sssjax import relit_loss

        relit_cfg = config.loss.get("relit", None)
        crop = int(relit_cfg.get("crop", 16)) if relit_cfg is not None else 16
        pps = int(relit_cfg.get("patterns_per_step", 0) or 0) if relit_cfg is not None else 0
        if relit_views is None:
            from sssjax.io.session import RawPipeline, Session
            from sssjax.jobs import relit_views as rv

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
        if is_dense(config):
            from sssjax.io.dataset import FootprintDataset

            basis = FootprintDataset(config.data.dataset).basis()
            model, parameterisation = build_model(config.model, basis_size=len(basis))
            halo = int(relit_cfg.get("halo", 8)) if relit_cfg is not None else 8
            if halo < 0:
                raise ValueError(f"loss.relit.halo={halo}: expected pixels of context >= 0")
            dense = relit_loss.DenseRelit(
                model, jnp.asarray(basis, jnp.float32), relative=parameterisation == DENSE_ENERGY, halo=halo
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


def train_and_evaluate(
    config: ml_collections.ConfigDict,
    workdir: str | os.PathLike,
    *,
    extra_terms: Mapping[str, Callable] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train per ``config`` into ``workdir`` (resuming if it holds checkpoints); returns the final
    evaluation metrics per split. The loss terms are :func:`config_terms` unless ``extra_terms``
    gives them (experiments that build a term of their own)."""
    import orbax.checkpoint as ocp

    validate_config(config)
    refuse_output_in_session(workdir, "--workdir")
    workdir = claim_run_outputs(workdir, "train", "--workdir")  # never a file another program wrote
    check_resume(workdir, config)  # before config.json is rewritten: a refused resume leaves the run as it was
    ds = FootprintDataset(config.data.dataset)
    check_dataset_agrees(config, ds)
    split_cfg = SplitConfig(
        **{k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in config.data.split.to_dict().items()}
    )
    labels = ds.split(split_cfg)
    train_idx = np.flatnonzero(labels == TRAIN)
    eval_splits = {
        name: np.flatnonzero(labels == code)
        for name, code in (("test", TEST), ("heldout_view", 2), ("heldout_object", 3))
    }
    eval_splits = {k: v for k, v in eval_splits.items() if len(v)}

    bs = int(config.data.batch_size)
    if bs < 1:
        raise ValueError(f"data.batch_size={bs}: expected a positive batch size")
    mesh = device_mesh(bs)
    n_dev = mesh.size
    if n_dev < jax.local_device_count():
        print(
            f"sssjax train: data.batch_size={bs} splits evenly over {n_dev} of the "
            f"{jax.local_device_count()} local devices; training on {n_dev}",
            file=sys.stderr,
        )
    batch_sharding = NamedSharding(mesh, P("batch"))
    replicated = NamedSharding(mesh, P())

    dense = is_dense(config)
    if dense:
        ds.dense()  # its maps exist (a clear error for crop-target datasets) before anything is written
    basis = ds.basis() if dense else None
    if dense:
        bs = int(config.data.get("dense", {}).get("batch", 16))
        mesh = device_mesh(bs)
        batch_sharding = NamedSharding(mesh, P("batch"))
        replicated = NamedSharding(mesh, P())
    # A dense run predicts coefficients in the dataset's basis; a tile run's footprints are
    # relit through the same basis (sssjax.relight.tile_coefficient_map). relight/evaluate read it.
    run_basis_arr = basis if dense else (ds.basis() if ds.has_basis() else None)
    if run_basis_arr is not None:
        tmp = workdir / "basis.partial.npy"
        np.save(tmp, run_basis_arr)
        tmp.replace(workdir / "basis.npy")
    model, parameterisation = build_model(config.model, basis_size=None if basis is None else len(basis))
    predict = make_predict(model, parameterisation, max_log2=float(config.model.get("max_log2", 1.0)), basis=basis)
    optimizer = make_optimizer(config.optim)
    key = jax.random.key(int(config.train.seed))
    init_key, train_key = jax.random.split(key)
    state = create_state(init_key, model, optimizer, k=ds.k, in_channels=int(ds.meta["in_channels"]))
    if dense:
        dense_cfg = config.data.get("dense", {})
        dense_data = DenseData(
            ds,
            labels,
            split_cfg,
            crop=int(dense_cfg.get("crop", 32)),
            margin=int(dense_cfg.get("margin", 0)),
            seed=int(config.train.seed),
        )
        # Start from the training pixels' mean coefficients everywhere: the head's bias, with its
        # kernel zero (a random head adds O(1) noise to coefficients of order 0.01-0.1).
        params = dict(state.params)
        mean = dense_data.mean_coeffs(relative=parameterisation == DENSE_ENERGY)
        params["head"] = dict(
            params["head"],
            bias=jnp.asarray(mean.reshape(-1), jnp.float32),
            kernel=jnp.zeros_like(params["head"]["kernel"]),
        )
        state = state.replace(params=params)
    tmp = workdir / "config.partial.json"
    tmp.write_text(config.to_json_best_effort(indent=2) + "\n")
    tmp.replace(workdir / "config.json")
    clear_partial_checkpoints(workdir)
    mngr = checkpoint_manager(workdir, int(config.train.ckpt_every))
    start = mngr.latest_step()
    if start is not None:
        state = mngr.restore(start, args=ocp.args.StandardRestore(state))
    state = jax.device_put(state, replicated)
    start_step = int(state.step)

    if extra_terms is None:
        extra_terms = config_terms(config, ds.meta)
    footprint_term = None
    if dense:
        r, tile_values = len(basis), ds.k * ds.k * int(ds.meta["channels"])

        relative = parameterisation == DENSE_ENERGY

        def footprint_term(params, batch):
            light = batch["light"] if relative else None
            pred = dense_lib.apply_dense(model, params, batch["inputs"], basis_size=r, light=light)
            return dense_lib.dense_loss(pred, batch["coeffs"], batch["weight"], tile_values=tile_values)

        apply_view = jax.jit(
            lambda p, x, light: dense_lib.apply_dense(model, p, x, basis_size=r, light=light if relative else None)
        )
    train_step = jax.jit(
        make_train_step(predict, config.loss, extra_terms, footprint_term=footprint_term), donate_argnums=0
    )
    eval_step = jax.jit(make_eval_step(predict))
    steps = int(config.train.steps)
    if config.train.get("epochs"):
        steps = int(config.train.epochs) * max(1, len(train_idx) // bs)
    scale = float(ds.meta["target_scale"])
    batches = None if dense else _train_batches(ds, train_idx, bs, int(config.train.seed), start_step)

    def evaluate_all(params) -> dict[str, Any]:
        if dense:
            maps: dict[int, jax.Array] = {}  # each view predicted once per evaluation, for every split

            def view_map(vi: int) -> jax.Array:
                if vi not in maps:
                    x, e = dense_data.inputs[vi : vi + 1], dense_data.light[vi : vi + 1]
                    maps[vi] = apply_view(params, jnp.asarray(x), jnp.asarray(e))[0]
                return maps[vi]

            return {
                name: evaluate_dense(view_map, ds, idx, basis=basis, max_samples=int(config.eval.max_samples))
                for name, idx in eval_splits.items()
            }
        return {
            name: evaluate_split(
                eval_step,
                params,
                ds,
                idx,
                batch_size=bs,
                sharding=batch_sharding,
                max_samples=int(config.eval.max_samples),
            )
            for name, idx in eval_splits.items()
        }

    if dense:

        def batch_at(step: int) -> dict:
            return jax.device_put(dense_data.batch(step, bs), batch_sharding)

    else:

        def batch_at(step: int) -> dict:  # the batches follow one another: step is start_step, +1, ...
            return prepare_batch(next(batches), scale, batch_sharding)

    state, results = fit(
        state,
        train_step,
        train_key,
        batch_at,
        steps=steps,
        workdir=workdir,
        mngr=mngr,
        log_every=int(config.train.log_every),
        eval_every=int(config.train.eval_every),
        evaluate=evaluate_all,
        progress=progress,
        desc=f"train {workdir.name}",
        fingerprint=config_fingerprint(config),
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
