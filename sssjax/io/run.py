"""A training run's folder (docs/design.md, "Footprint dataset and runs"): ``config.json`` (the
resolved config), ``basis.npy`` (the dataset's footprint basis, for dense runs and tile runs
relit through it), ``checkpoints/`` (orbax, with ``provenance.json``: the config fingerprint each
checkpoint was trained with), ``metrics.jsonl`` (and TensorBoard's ``tb/``), ``final_metrics.json``.

Train, adapt, relight and evaluate share it: :class:`Checkpoints` and :class:`MetricLog` are what
the pure loop (:func:`sssjax.train.fit`) writes through, :func:`check_resume` refuses a resume with
another config, :func:`restore_params` restores a checkpoint's params (a run's predictor:
:func:`restore_run`). A folder a verb writes into is
claimed first (:func:`claim_run_outputs`, :mod:`sssjax.io.outputs`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import ml_collections
import numpy as np

from sssjax.base_config import complete_config
from sssjax.io.dataset import FootprintDataset
from sssjax.io.outputs import claim_outputs, json_has
from sssjax.predictors import Predictor, predictor_class
from sssjax.train import create_state, make_optimizer
from sssjax.io.space import check_space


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


class MetricLog:
    """TensorBoard (tensorboardX) and a JSONL copy of every logged scalar."""

    def __init__(self, workdir: Path, *, resume_step: int | None = None):
        self.workdir = Path(workdir)
        self.tb = None  # opened at the first write: a run stopped before its first step writes nothing
        self.path = self.workdir / "metrics.jsonl"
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
        if self.tb is None:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(self.workdir / "tb"))
        rec = {"step": int(step), "split": prefix}
        for k, v in values.items():
            self.tb.add_scalar(f"{prefix}/{k}", float(v), int(step))
            rec[k] = float(v)
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def close(self) -> None:
        if self.tb is not None:
            self.tb.flush()
            self.tb.close()


def read_metrics(workdir: str | os.PathLike) -> list[dict[str, Any]]:
    path = Path(workdir) / "metrics.jsonl"
    return [json.loads(l) for l in path.read_text().splitlines() if l.strip()] if path.exists() else []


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


def latest_checkpoint(workdir: str | os.PathLike, mngr=None) -> int:
    """The newest checkpoint's step of a run folder; an error naming the folder where it has none."""
    workdir = Path(workdir)
    step = (mngr or checkpoint_manager(workdir, 1)).latest_step() if (workdir / "checkpoints").is_dir() else None
    if step is None:
        raise FileNotFoundError(
            f"{workdir / 'checkpoints'}: no checkpoint; train the run first "
            f"(`sssjax train --config ... --workdir {workdir}`)"
        )
    return step


def restore_params(
    workdir: str | os.PathLike, model, optim_cfg: Mapping[str, Any], *, k: int, in_channels: int
) -> tuple[Any, int]:
    """``(params, step)`` of a run folder's newest checkpoint of ``model`` (trained with the
    optimiser of ``optim_cfg``, whose state the checkpoint holds beside the params); the
    predictor a run restores is :func:`restore_run`."""
    import orbax.checkpoint as ocp

    workdir = Path(workdir)
    mngr = checkpoint_manager(workdir, 1)
    step = latest_checkpoint(workdir, mngr)
    # The checkpoint's structure, shapes and dtypes only: traced, never compiled or run (compiling
    # the model's init costs seconds per process, and its values would be overwritten anyway).
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    # (a schedule's length is not part of the optimiser's state, so any valid one gives its structure)
    optimizer = make_optimizer(optim_cfg, int(optim_cfg.get("warmup_steps", 0)) + 1)
    template = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
        jax.eval_shape(lambda: create_state(jax.random.key(0), model, optimizer, k=k, in_channels=in_channels)),
    )
    state = mngr.restore(step, args=ocp.args.StandardRestore(template))
    return state.params, step


def run_basis(workdir: str | os.PathLike) -> np.ndarray:
    """The footprint basis ``(R', K, K, C)`` a dense run predicts coefficients in, and a tile run's
    footprints are relit through (``RUN/basis.npy``, copied from the dataset when training starts;
    a tile run on a dataset without a basis has none)."""
    path = Path(workdir) / "basis.npy"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; a dense run stores its dataset's basis there when it trains")
    return np.load(path)


# Fields a resumed run may change: how long it trains and how often it logs, evaluates, saves,
# and every setting the training never reads (how the run's views are relit and evaluated after
# it: ``relight.*``, ``eval.relight_train``, ``eval.workers``), so a run trained before a change
# of those defaults still resumes under the new base config.
RESUMABLE_FIELDS = (
    "train.steps",
    "train.epochs",
    "train.log_every",
    "train.eval_every",
    "train.ckpt_every",
    "eval.max_samples",
    "eval.relight_train",
    "eval.workers",
)
RESUMABLE_PREFIXES = ("relight.",)
# What the fingerprints recorded before the inference settings became resumable left out.
_LEGACY_RESUMABLE_FIELDS = RESUMABLE_FIELDS[:6]


def resumable(key: str) -> bool:
    """Whether a resumed run may change the flattened config field ``key`` (e.g. ``"relight.iterations"``)."""
    return key in RESUMABLE_FIELDS or key.startswith(RESUMABLE_PREFIXES)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def _resolved_flat(config: ml_collections.ConfigDict | dict) -> dict[str, Any]:
    """The flattened config as JSON values, the dataset path resolved (one dataset however spelled)."""
    d = json.loads(config.to_json_best_effort()) if isinstance(config, ml_collections.ConfigDict) else config
    flat = _flatten(d)
    if isinstance(flat.get("data.dataset"), str) and flat["data.dataset"]:
        flat["data.dataset"] = str(Path(flat["data.dataset"]).resolve())
    return flat


def _fingerprint(flat: dict[str, Any]) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(flat, sort_keys=True, default=str).encode()).hexdigest()[:16]


def config_fingerprint(config: ml_collections.ConfigDict) -> str:
    """SHA-256 of the config's fields that a resume may not change (all but :func:`resumable`)."""
    return _fingerprint({k: v for k, v in _resolved_flat(config).items() if not resumable(k)})


def _legacy_fingerprint(config: ml_collections.ConfigDict, trained: dict[str, Any]) -> str:
    """The fingerprint as recorded before the inference settings became resumable: every field but
    :data:`_LEGACY_RESUMABLE_FIELDS`, the now-resumable ones taken from ``trained`` (the run's
    flattened config.json, which :func:`check_resume` found equal to ``config`` in every field
    the training reads)."""
    flat = _resolved_flat(config)
    flat = {k: v for k, v in flat.items() if not resumable(k)}
    flat.update({k: v for k, v in trained.items() if resumable(k)})
    return _fingerprint({k: v for k, v in flat.items() if k not in _LEGACY_RESUMABLE_FIELDS})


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


def _check_provenance(workdir: Path, config: ml_collections.ConfigDict, trained: dict[str, Any]) -> None:
    """The newest checkpoint's recorded fingerprint must be the config's: config.json can be edited,
    the record beside the checkpoints is what they were trained with. A record written before the
    inference settings became resumable is checked by the fingerprint of that time
    (:func:`_legacy_fingerprint`)."""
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
    if have is not None and have != want and have != _legacy_fingerprint(config, trained):
        raise ValueError(
            f"{workdir}: checkpoint {latest} was trained with another config (fingerprint {have}, recorded in "
            f"{path}) than this one ({want}), although config.json agrees with it: was config.json edited? "
            "Resume with the config the run was trained with, or use a new --workdir"
        )


def check_resume(workdir: Path, config: ml_collections.ConfigDict) -> None:
    """Refuse to resume a run folder whose checkpoints were trained with another config: a clear
    error naming the fields that differ (those :func:`resumable` names may change), and one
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
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k) and not resumable(k))
    if diff:
        shown = "; ".join(f"{k}: trained with {old.get(k)!r}, now given {new.get(k)!r}" for k in diff[:8])
        raise ValueError(
            f"{workdir}: holds checkpoints trained with another config ({shown}"
            f"{', ...' if len(diff) > 8 else ''}); resume with the same config "
            "(only the step count, the logging intervals and the relight/evaluation settings may change) "
            "or use a new --workdir"
        )
    _check_provenance(workdir, config, old)


def find_dataset(run_dir: Path, recorded: str) -> Path:
    """The dataset of a run: the recorded path (absolute, or relative to the run folder for runs
    recorded so), else a folder of the same name beside the run (a run moved with its dataset,
    e.g. ``runs/demo/{run,dataset}`` copied elsewhere); errors name every place looked at."""
    rec = Path(recorded)
    cands = [rec] if rec.is_absolute() else [run_dir / rec, rec]
    cands.append(run_dir.parent / rec.name)
    for c in cands:
        if (c / "dataset.json").is_file():
            return c
    raise FileNotFoundError(
        f"{run_dir / 'config.json'}: the run's dataset {recorded} was not found "
        f"(looked in: {', '.join(str(c) for c in cands)})"
    )


def load_run_meta(run_dir: str | os.PathLike) -> tuple[ml_collections.ConfigDict, dict[str, Any]]:
    """A run folder's config and its dataset's metadata: what checks a verb's inputs, before the
    checkpoint is restored (:func:`restore_run`)."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path}: missing; {run_dir} is not a training run folder")
    try:
        stored = json.loads(cfg_path.read_text())
    except ValueError as e:
        raise ValueError(f"{cfg_path}: not a JSON config ({e})") from e
    if not isinstance(stored, dict) or not isinstance(stored.get("data"), dict):
        raise ValueError(f"{cfg_path}: expected a run's config (a JSON object with a 'data' section)")
    config = complete_config(stored)  # keys added after the run was trained read their one default
    config.data.dataset = str(find_dataset(run_dir, config.data.dataset))
    return config, FootprintDataset(config.data.dataset).meta


def for_run(run_dir: str | os.PathLike, config: ml_collections.ConfigDict) -> Predictor:
    """The predictor of a run folder (:mod:`sssjax.predictors`), in the basis it stored
    (``RUN/basis.npy``: every dense run has one, a tile run where its dataset had one)."""
    path = Path(run_dir) / "basis.npy"
    cls = predictor_class(config.model)
    if not path.is_file() and cls.needs_basis:
        raise FileNotFoundError(f"{path}: missing; a {cls.kind} run stores its dataset's basis there when it trains")
    return cls(config, np.load(path) if path.is_file() else None)


def restore_run(run_dir: str | os.PathLike, config: ml_collections.ConfigDict, meta: Mapping[str, Any]):
    """``(params, predictor, step)`` of a run folder's newest checkpoint (a run without one is an
    error saying so before anything else of the run is read)."""
    latest_checkpoint(run_dir)
    predictor = for_run(run_dir, config)
    params, step = restore_params(
        run_dir, predictor.model, config.optim, k=int(meta["k"]), in_channels=int(meta["in_channels"])
    )
    return params, predictor, step


def load_run(run_dir: str | os.PathLike):
    """``(config, meta, params, predictor, step)``: a run folder's config, its dataset's metadata
    and its predictor restored from the newest checkpoint (:func:`restore_run`)."""
    config, meta = load_run_meta(run_dir)
    return (config, meta) + restore_run(run_dir, config, meta)


class Checkpoints:
    """A run folder's orbax checkpoints as :func:`sssjax.train.fit` saves them: at ``every`` steps
    and always at the last; before each save the disk is checked for room (a full disk stops the
    run there, by name) and the config ``fingerprint`` is recorded beside the checkpoint
    (:func:`record_provenance`)."""

    def __init__(self, workdir: str | os.PathLike, every: int, *, fingerprint: str | None = None):
        self.path = Path(workdir) / "checkpoints"
        self.mngr = checkpoint_manager(Path(workdir), every)
        self.fingerprint = fingerprint

    def latest_step(self) -> int | None:
        return self.mngr.latest_step()

    def restore(self, step: int, like: Any) -> Any:
        import orbax.checkpoint as ocp

        return self.mngr.restore(step, args=ocp.args.StandardRestore(like))

    def check_space(self, state: Any) -> None:

        nbytes = sum(int(getattr(x, "nbytes", 0)) for x in jax.tree.leaves(state))
        check_space(self.path, 2 * nbytes, what="a checkpoint", largest_file=nbytes)

    def save(self, step: int, state: Any, *, last: bool) -> None:
        import orbax.checkpoint as ocp

        if last or self.mngr.should_save(step):
            self.check_space(state)
            if self.fingerprint is not None:
                record_provenance(self.path, step, self.fingerprint)
            # Handed over as host arrays: orbax slices device arrays into replica slices one eager
            # op at a time, each parameter shape its own small compile (docs/measurements.md).
            state = jax.device_get(state)
        self.mngr.save(step, args=ocp.args.StandardSave(state), force=last)

    def close(self) -> None:
        self.mngr.wait_until_finished()


def write_config(workdir: Path, config: ml_collections.ConfigDict) -> None:
    """``workdir/config.json``, replaced whole (a partial file never stands in for it)."""
    tmp = workdir / "config.partial.json"
    tmp.write_text(config.to_json_best_effort(indent=2) + "\n")
    tmp.replace(workdir / "config.json")


def write_basis(workdir: Path, basis: np.ndarray) -> None:
    """``workdir/basis.npy``, replaced whole."""
    tmp = workdir / "basis.partial.npy"
    np.save(tmp, basis)
    tmp.replace(workdir / "basis.npy")


class RunFolder:
    """One run folder, the module's functions bound to its path: what train, adapt, relight and
    evaluate read and write there."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def claim(self, verb: str, flag: str, extra: Sequence[str] = (), *, record: bool = True) -> "RunFolder":
        """:func:`claim_run_outputs`: refuse a folder holding files ``verb`` did not write."""
        claim_run_outputs(self.path, verb, flag, extra, record=record)
        return self

    def meta(self) -> tuple[ml_collections.ConfigDict, dict[str, Any]]:
        """The run's config and its dataset's metadata (:func:`load_run_meta`)."""
        return load_run_meta(self.path)

    def basis(self) -> np.ndarray:
        return run_basis(self.path)

    def metrics(self) -> list[dict[str, Any]]:
        return read_metrics(self.path)

    def checkpoints(self, every: int, *, fingerprint: str | None = None) -> Checkpoints:
        return Checkpoints(self.path, every, fingerprint=fingerprint)

    def metric_log(self, *, resume_step: int | None = None) -> "MetricLog":
        return MetricLog(self.path, resume_step=resume_step)

    def check_resume(self, config: ml_collections.ConfigDict) -> None:
        check_resume(self.path, config)

    def write_config(self, config: ml_collections.ConfigDict) -> None:
        write_config(self.path, config)

    def write_basis(self, basis: np.ndarray) -> None:
        write_basis(self.path, basis)
