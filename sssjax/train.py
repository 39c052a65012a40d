"""Training of footprint models, the pure part (paper, Method "Learning Footprint Prediction").

The model (:func:`build_model`), its prediction (:func:`make_predict`), the optimiser (optax Adam,
:func:`make_optimizer`), the state (:func:`create_state`), a pure jitted ``train_step(state,
batch, key) -> (state, metrics)`` with the state donated (:func:`make_train_step`), data parallel
over all local devices (a ``jax.sharding.Mesh`` with one ``batch`` axis, :func:`device_mesh`),
and the loop (:func:`fit`), which hands metrics and checkpoints to the objects it is given and
opens no file. Losses are a dict of weighted terms (``config.loss.weights``); a term is computed
only when its weight is > 0 (docs/design.md).

The step key is ``fold_in(key, step)``, so a resumed run continues the same loss curve as an
uninterrupted one. A run folder (config, basis, checkpoints, metrics) is :mod:`sssjax.io.run`;
training a run from a config is :func:`sssjax.jobs.train.train_and_evaluate`, adapting one to a
new view :mod:`sssjax.jobs.adapt`.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax.training import train_state
from jax.sharding import Mesh, NamedSharding

from sssjax import losses, metrics
from sssjax.models import DENSE_MODELS, UNet, dense as dense_lib, parameterisation as fp_param, get_model

# Output colour channels of a footprint (RGB).
FOOTPRINT_CHANNELS = 3


BATCH_KEYS = ("inputs", "targets", "light")


class TrainState(train_state.TrainState):
    """Flax TrainState (step, params, opt_state); the model is applied through ``apply_fn``."""


class NonFiniteLoss(FloatingPointError):
    """The loss became NaN or infinite; training stops instead of writing garbage."""


# The parameterisations of dense models (sssjax.models.dense): basis coefficients, or coefficients
# per unit of the measured light (config.model.parameterisation "raw" / "energy_*").
DENSE, DENSE_ENERGY = "dense", "dense_energy"


def build_model(model_cfg: Mapping[str, Any], *, basis_size: int | None = None):
    """The network of ``config.model`` and its parameterisation. ``model_cfg`` holds ``name`` and
    ``parameterisation`` (:mod:`sssjax.models.parameterisation`) and any :class:`sssjax.models.UNet`
    fields (the others take the module's defaults; ``max_log2`` is the parameterisation's, read
    by :func:`make_predict`). Dense models' ``R' C`` output channels are coefficients in a basis of
    ``basis_size`` functions: ``"dense"`` (absolute, for ``parameterisation = "raw"``) or
    ``"dense_energy"`` (per unit of the measured light, for the energy parameterisations)."""
    cfg = dict(model_cfg)
    name = cfg.pop("name")
    parameterisation = fp_param.check(cfg.pop("parameterisation"))
    cfg.pop("max_log2", None)
    channels = cfg.pop("channels", FOOTPRINT_CHANNELS)
    if "features" in cfg:
        cfg["features"] = tuple(cfg["features"])
    norm = cfg.setdefault("norm", UNet.norm)
    if name in DENSE_MODELS:
        if not basis_size:
            raise ValueError(f"model.name={name!r} predicts basis coefficients: it needs the dataset's basis size")
        if norm in ("group", "batch"):
            raise ValueError(
                f"model.norm={norm!r} with model.name={name!r}: its statistics span the whole "
                "image, so a pixel's coefficients would depend on the crop or view around it; use a per-pixel "
                "norm, model.norm='layer' (or 'none')"
            )
        cfg["out_channels"] = int(basis_size) * channels
        cfg["output_activation"] = "none"  # coefficients take either sign
        return get_model(name, **cfg), DENSE if parameterisation == "raw" else DENSE_ENERGY
    cfg["out_channels"] = fp_param.network_channels(parameterisation, channels)
    activation = cfg.setdefault("output_activation", UNet.output_activation)
    cfg["output_activation"] = fp_param.network_activation(parameterisation, activation)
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


SCHEDULES = ("constant", "cosine")


def learning_rate(optim_cfg: Mapping[str, Any], steps: int | None = None) -> float | optax.Schedule:
    """The learning rate of ``optim_cfg``: ``lr`` itself (``schedule = "constant"``, the default) or
    (``"cosine"``) a linear warm-up from 0 over ``warmup_steps`` then a cosine decay to
    ``lr * end_fraction`` at ``steps``, the run's length (Loshchilov & Hutter 2017)."""
    lr, schedule = float(optim_cfg["lr"]), str(optim_cfg.get("schedule", "constant"))
    if schedule not in SCHEDULES:
        raise ValueError(f"optim.schedule={schedule!r}: expected one of {', '.join(SCHEDULES)}")
    if schedule == "constant":
        return lr
    warmup = int(optim_cfg.get("warmup_steps", 0))
    if steps is None or steps <= warmup:
        raise ValueError(f"optim.schedule='cosine': the run's {steps} steps must exceed optim.warmup_steps={warmup}")
    end = lr * float(optim_cfg.get("end_fraction", 0.05))
    return optax.warmup_cosine_decay_schedule(0.0, lr, max(warmup, 1), steps, end_value=end)


def make_optimizer(optim_cfg: Mapping[str, Any], steps: int | None = None) -> optax.GradientTransformation:
    """optax optimiser by name (``adam``, ``adamw``, ``sgd``) at :func:`learning_rate` (``steps``:
    the run's length, which a schedule needs) with an optional grad-norm clip."""
    name, clip = optim_cfg["name"], optim_cfg["clip_norm"]
    if not hasattr(optax, name):
        raise ValueError(f"optim.name {name!r} is not an optax optimiser")
    opt = getattr(optax, name)(learning_rate(optim_cfg, steps))
    return optax.chain(optax.clip_by_global_norm(clip), opt) if clip else opt


def create_state(
    key: jax.Array | None, model, optimizer, *, k: int, in_channels: int, params: Any | None = None
) -> TrainState:
    """A fresh :class:`TrainState` (step 0, the optimiser's initial state) of ``model``: its params
    initialised from ``key`` for ``(1, k, k, in_channels)`` inputs, or ``params`` as given (a trained
    model fine-tuned: :mod:`sssjax.jobs.adapt`; ``key`` is then unused)."""
    if params is None:
        x = jnp.zeros((1, k, k, in_channels), jnp.float32)
        params = _compiled_init(model, key, x)(key, x)["params"]
    return TrainState.create(apply_fn=model.apply, params=params, tx=optimizer)


def _compiled_init(model, key: jax.Array, x: jax.Array) -> Callable:
    """``model.init`` compiled once (not hundreds of op-by-op dispatches). On the CPU without
    LLVM's optimizations: the init is its initialisers' threefry random bits, which XLA CPU is
    slow to compile at the default level, for a program that runs once (docs/measurements.md,
    "The model's init without LLVM's optimizations"; a few of the values differ from the default
    level's by a few ulps)."""
    if any(isinstance(v, jax.core.Tracer) for v in (key, x)):  # under a trace (jax.eval_shape): nothing runs
        return model.init
    lowered = jax.jit(model.init).lower(key, x)
    if jax.default_backend() == "cpu":
        return lowered.compile(compiler_options={"xla_backend_optimization_level": 0})
    return lowered.compile()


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
    weights, name, kwargs = dict(loss_cfg["weights"]), loss_cfg["name"], dict(loss_cfg["kwargs"])
    extra_terms = dict(extra_terms or {})
    for term, w in weights.items():
        if w > 0 and term != "footprint" and term not in extra_terms:
            raise ValueError(
                f"loss.weights names term {term!r} with weight {w}, but no such term is available "
                f"(available: {['footprint', *extra_terms]})"
            )

    def loss_fn(params, batch, key):
        terms = {}
        if weights["footprint"] > 0 and footprint_term is not None:
            terms["footprint"] = footprint_term(params, batch)
        elif weights["footprint"] > 0:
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


def fit(
    state: TrainState,
    train_step: Callable,
    key: jax.Array,
    batch_at: Callable[[int], Any],
    *,
    steps: int,
    log: Any,
    checkpoints: Any,
    log_every: int,
    eval_every: int = 0,
    evaluate: Callable[[Any], Mapping[str, Mapping[str, float]]] | None = None,
    log_first: bool = False,
    progress: bool = True,
    desc: str = "train",
) -> tuple[TrainState, dict[str, Any]]:
    """The training loop (training and adaptation alike); it touches no file itself.

    Steps ``state, metrics = train_step(state, batch_at(step), key)`` from ``state.step`` up to
    ``steps`` (:func:`make_train_step`; the state may be donated). Every ``log_every`` steps and at
    the last (and at step 1 with ``log_first``) the metrics go to ``log.write(step, split,
    values)`` (:class:`sssjax.io.run.MetricLog`); a non-finite one stops the run with
    :class:`NonFiniteLoss`. With ``evaluate(params) -> {split: metrics}`` it evaluates every
    ``eval_every`` steps, at the last step, and once if there is nothing left to train.
    ``checkpoints`` (:class:`sssjax.io.run.Checkpoints`) is asked for room before the first step
    (``check_space(state)``) and handed every step (``save(step, state, last=...)``: it saves at
    its interval and always at the last step). ``log`` and ``checkpoints`` are closed at the end.

    Returns the final state and the latest non-empty evaluation of each split.
    """
    from tqdm import tqdm

    start = int(state.step)
    if start < steps:
        checkpoints.check_space(state)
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
                        f"(last good checkpoint in {checkpoints.path})"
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
            checkpoints.save(done, state, last=done == steps)
            bar.update(1)
        if evaluate is not None and start >= steps:  # nothing to train: still report the evaluation
            results.update(evaluate(state.params))
    finally:
        bar.close()
        checkpoints.close()
        log.close()
    return state, results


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
        ("optim.schedule", lambda v: v in SCHEDULES, f"one of {', '.join(SCHEDULES)}"),
        ("optim.warmup_steps", lambda v: isinstance(v, int) and v >= 0, "an integer >= 0"),
        ("optim.end_fraction", lambda v: isinstance(v, (int, float)) and 0 <= v <= 1, "in [0, 1]"),
        ("data.split.test_fraction", lambda v: isinstance(v, (int, float)) and 0 <= v < 1, "in [0, 1)"),
    ]
    for path, ok, what in checks:
        v = get(path)
        if v is not None and (isinstance(v, bool) or not ok(v)):
            raise ValueError(f"config {path}={v!r}: expected {what}")
    epochs = get("train.epochs")
    if epochs is not None and epochs != 0 and not (isinstance(epochs, int) and epochs >= 1):
        raise ValueError(f"config train.epochs={epochs!r}: expected an integer >= 1 (or unset)")
