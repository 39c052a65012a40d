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
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax.training import train_state
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from sssjax import losses, metrics
from sssjax.io.dataset import TEST, TRAIN, FootprintDataset, SplitConfig
from sssjax.models import footprint as fp_param, get_model

BATCH_KEYS = ("inputs", "targets", "light")


class TrainState(train_state.TrainState):
    """Flax TrainState (step, params, opt_state); the model is applied through ``apply_fn``."""


class NonFiniteLoss(FloatingPointError):
    """The loss became NaN or infinite; training stops instead of writing garbage."""


def build_model(model_cfg: Mapping[str, Any]):
    """The network of ``config.model`` and its parameterisation."""
    cfg = dict(model_cfg)
    name = cfg.pop("name", "attention_unet")
    param = fp_param.check(cfg.pop("parameterisation", "raw"))
    cfg.pop("max_log2", None)
    channels = cfg.pop("channels", 3)
    cfg["out_channels"] = fp_param.network_channels(param, channels)
    cfg["output_activation"] = fp_param.network_activation(param, cfg.get("output_activation", "softplus"))
    if "features" in cfg:
        cfg["features"] = tuple(cfg["features"])
    return get_model(name, **cfg), param


def make_predict(model, parameterisation: str, *, max_log2: float = 1.0) -> Callable:
    """``predict(params, inputs (B,K,K,Cin), energy (B,C)) -> footprints (B,K,K,C)`` in target units."""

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


def create_state(key: jax.Array, model, optimizer, *, k: int, in_channels: int) -> TrainState:
    # One compiled init instead of hundreds of op-by-op dispatches (seconds under load).
    params = jax.jit(model.init)(key, jnp.zeros((1, k, k, in_channels), jnp.float32))["params"]
    return TrainState.create(apply_fn=model.apply, params=params, tx=optimizer)


def make_train_step(
    predict: Callable, loss_cfg: Mapping[str, Any], extra_terms: Mapping[str, Callable] | None = None
) -> Callable:
    """Pure ``train_step(state, batch, key) -> (state, metrics)``.

    ``extra_terms[name](params, predict, batch, key) -> scalar`` adds named loss terms (e.g. the
    relit-image loss); each is computed only when its weight is > 0.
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
        if weights.get("footprint", 0) > 0:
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
    idx = np.sort(indices)
    if max_samples and len(idx) > max_samples:
        idx = idx[np.linspace(0, len(idx) - 1, max_samples).astype(int)]
    n_dev = sharding.mesh.size if sharding is not None else 1
    bs = max(n_dev, (batch_size // n_dev) * n_dev)
    sums: dict[str, float] = {}
    count = 0
    for s in range(0, len(idx) - len(idx) % bs, bs):
        batch = prepare_batch(ds.take(idx[s : s + bs], BATCH_KEYS), ds.meta["target_scale"], sharding)
        m = jax.device_get(eval_step(params, batch))
        for key, v in m.items():
            sums[key] = sums.get(key, 0.0) + float(np.sum(v))
        count += bs
    return {k: v / count for k, v in sums.items()} if count else {}


class MetricLog:
    """TensorBoard (tensorboardX) and a JSONL copy of every logged scalar."""

    def __init__(self, workdir: Path):
        from tensorboardX import SummaryWriter

        self.tb = SummaryWriter(str(workdir / "tb"))
        self.path = workdir / "metrics.jsonl"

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


def checkpoint_manager(workdir: Path, every: int):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=2, save_interval_steps=max(1, every), create=True)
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
    model, param = build_model(config.model)
    state = create_state(jax.random.key(0), model, make_optimizer(config.optim), k=k, in_channels=in_channels)
    state = mngr.restore(step, args=ocp.args.StandardRestore(state))
    return state.params, model, param, step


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
        ("train.steps", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0"),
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


def check_resume(workdir: Path, config: ml_collections.ConfigDict) -> None:
    """Refuse to resume a run folder whose checkpoints were trained with another config: a clear
    error naming the fields that differ (those in :data:`RESUMABLE_FIELDS` may change)."""
    path = workdir / "config.json"
    if not path.is_file() or not (workdir / "checkpoints").is_dir() or not any((workdir / "checkpoints").iterdir()):
        return
    try:
        old = _flatten(json.loads(path.read_text()))
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable ({e}); the run folder's checkpoints cannot be resumed") from e
    new = _flatten(json.loads(config.to_json_best_effort()))
    for flat in (old, new):  # a dataset path is the same dataset however it was spelled
        if isinstance(flat.get("data.dataset"), str) and flat["data.dataset"]:
            flat["data.dataset"] = str(Path(flat["data.dataset"]).resolve())
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k) and k not in RESUMABLE_FIELDS)
    if diff:
        shown = ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in diff[:8])
        raise ValueError(
            f"{workdir}: holds checkpoints trained with another config ({shown}"
            f"{', ...' if len(diff) > 8 else ''}); resume with the same config "
            "(only the step count and logging intervals may change) or use a new --workdir"
        )


def config_terms(config: ml_collections.ConfigDict, meta: Mapping[str, Any]) -> dict[str, Callable]:
    """The loss terms beside ``footprint`` that ``config.loss.weights`` switches on, built from the
    config and the dataset's metadata: ``relit`` (the relit-image loss on the dataset's training
    views, over the captures ``config.loss.relit_sequences``; ``"dots"`` trains on the dot frames),
    crop ``config.loss.relit.crop`` (default 16)."""
    terms: dict[str, Callable] = {}
    if float(config.loss.weights.get("relit", 0.0)) > 0:
        from sssjax import relit_loss
        from sssjax.jobs import relit_views

        held = set(config.data.split.heldout_views) | set(config.data.split.heldout_objects)
        seqs = tuple(config.loss.get("relit_sequences", ("psp_hf", "relight")))
        relit_cfg = config.loss.get("relit", None)
        crop = int(relit_cfg.get("crop", 16)) if relit_cfg is not None else 16
        views = [
            relit_views.load_relit_view(v["session"], target_scale=meta["target_scale"], sequences=seqs)
            for v in meta["views"]
            if v["name"] not in held and v["object"] not in held
        ]
        if not views:
            raise ValueError("loss.weights.relit > 0 but every view of the dataset is held out")
        terms["relit"] = relit_loss.make_relit_term(views, k=int(meta["k"]), crop=crop)
    return terms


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
    from tqdm import tqdm

    validate_config(config)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    check_resume(workdir, config)  # before config.json is rewritten: a refused resume leaves the run as it was
    ds = FootprintDataset(config.data.dataset)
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

    model, param = build_model(config.model)
    predict = make_predict(model, param, max_log2=float(config.model.get("max_log2", 1.0)))
    optimizer = make_optimizer(config.optim)
    key = jax.random.key(int(config.train.seed))
    init_key, train_key = jax.random.split(key)
    state = create_state(init_key, model, optimizer, k=ds.k, in_channels=int(ds.meta["in_channels"]))
    tmp = workdir / "config.partial.json"
    tmp.write_text(config.to_json_best_effort(indent=2) + "\n")
    tmp.replace(workdir / "config.json")
    mngr = checkpoint_manager(workdir, int(config.train.ckpt_every))
    start = mngr.latest_step()
    if start is not None:
        state = mngr.restore(start, args=ocp.args.StandardRestore(state))
    state = jax.device_put(state, replicated)
    start_step = int(state.step)

    if extra_terms is None:
        extra_terms = config_terms(config, ds.meta)
    train_step = jax.jit(make_train_step(predict, config.loss, extra_terms), donate_argnums=0)
    eval_step = jax.jit(make_eval_step(predict))
    steps = int(config.train.steps)
    if config.train.get("epochs"):
        steps = int(config.train.epochs) * max(1, len(train_idx) // bs)
    log = MetricLog(workdir)
    scale = float(ds.meta["target_scale"])
    batches = _train_batches(ds, train_idx, bs, int(config.train.seed), start_step)
    bar = tqdm(total=steps, initial=start_step, desc=f"train {workdir.name}", unit="step", disable=not progress)
    results: dict[str, Any] = {}

    def evaluate_all(params) -> dict[str, Any]:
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

    try:
        for step in range(start_step, steps):
            batch = prepare_batch(next(batches), scale, batch_sharding)
            state, m = train_step(state, batch, train_key)
            done = step + 1
            if done % int(config.train.log_every) == 0 or done == steps:
                m = {k: float(v) for k, v in jax.device_get(m).items()}
                if not all(math.isfinite(v) for v in m.values()):
                    raise NonFiniteLoss(
                        f"non-finite training metrics at step {done}: {m}; stopping "
                        f"(last good checkpoint in {workdir / 'checkpoints'})"
                    )
                log.write(done, "train", m)
                bar.set_postfix(loss=f"{m['loss']:.3g}")
            if done % int(config.train.eval_every) == 0 or done == steps:
                for name, res in evaluate_all(state.params).items():
                    if res:
                        log.write(done, name, res)
                        results[name] = res
            # The last step is always saved, whatever ckpt_every: relight/evaluate use the newest
            # checkpoint and final_metrics.json describes the last step.
            mngr.save(done, args=ocp.args.StandardSave(state), force=done == steps)
            bar.update(1)
        if start_step >= steps:  # nothing to train: still report the evaluation
            results.update(evaluate_all(state.params))
    finally:
        bar.close()
        mngr.wait_until_finished()
        log.close()
    results["train_samples"] = int(len(train_idx))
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
