"""Self-supervised adaptation of a trained footprint model to a view without dot captures.

Issue "self-supervised adaptation": a view that was captured without the dot grid has no
footprint targets, but its PSP frames (and any relight captures) are relit images of known
patterns. :func:`run_adapt` restores a trained run, fine-tunes it on such a session with the
relit-image loss alone (:mod:`sssjax.relit_loss`; the six HF PSP frames plus the relight
captures not held out), and reports the relit PSNR of the held-out relight patterns before and
after in ``OUT/adapt.json``.

Adaptation is training, through the trainer's own parts (:mod:`sssjax.train`): the adapted run's
config (:func:`adapt_config`: the source run's model and dataset, ``loss.weights`` footprint 0 and
relit 1, Adam at the given learning rate) builds the relit term (:func:`sssjax.jobs.train.config_terms`
on the new view), the optimiser (``make_optimizer``), a ``TrainState`` holding the source's
params (``create_state``), the donated ``make_train_step`` and the loop :func:`sssjax.train.fit`
(``metrics.jsonl``, TensorBoard, orbax checkpoints). ``OUT`` is therefore a run folder
(``config.json``, ``checkpoints/``, ``basis.npy`` where the source has one) that ``sssjax.io.run.restore_run``,
``sssjax relight --run OUT`` and ``sssjax evaluate --run OUT`` load like any trained run. Rerunning
into ``OUT`` resumes from its newest checkpoint when the adaptation's settings are the same (only
the step count and the log/checkpoint intervals may change) and refuses otherwise; ``OUT`` may not
be the source run folder.

Relit metrics (:func:`view_relit_metrics`, also used by ``experiments/relit_loss.py``): the whole view
relit from the predicted footprints (:func:`sssjax.relit_loss.relight_full`), in camera units
(the model's target units divided by ``target_scale``), colour corrected by the global 3x3
matrix fitted by least squares to the session's R/G/B calibration frames relit the same way
(paper, "white balance colour correction"), compared with the captures minus the black frame
inside the decoded object mask: MSE and PSNR (peak 1, the sensor range).
"""

from __future__ import annotations

import functools
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import ml_collections
import numpy as np

from sssjax import color, relit_loss as rl, train as tr
from sssjax.io import run as run_folder
from sssjax.io.session import RawPipeline, Session, refuse_output_in_session
from sssjax.jobs import relit_views, train as jobs_train
from sssjax.jobs.decode import decode_session

CALIB = ("calib_red", "calib_green", "calib_blue")


def view_relit_metrics(
    params: Any,
    predict,
    view: rl.RelitView,
    names: Sequence[str],
    *,
    k: int,
    target_scale: float,
    evaluate: Sequence[str] | None = None,
    chunk: int = 1024,
) -> dict[str, Any]:
    """Relit MSE/PSNR per pattern (module docstring) of the patterns ``evaluate`` (default: all
    but the calibration frames). ``view`` must hold the ``calib_red/green/blue`` patterns
    (``names`` lists the view's patterns in order)."""
    names = list(names)
    missing = [c for c in CALIB if c not in names]
    if missing:
        raise ValueError(f"view: relit metrics need the R/G/B calibration frames for the colour fit; missing {missing}")
    evaluate = [n for n in names if not n.startswith("calib_")] if evaluate is None else list(evaluate)
    relit = np.asarray(rl.relight_full(params, predict, view, k=k, chunk=chunk)) / target_scale
    captured = np.asarray(view.captured) / target_scale
    mask = np.asarray(view.mask)
    cal = [names.index(c) for c in CALIB]
    x = color.fit_color_matrix(
        np.concatenate([relit[i][mask] for i in cal]), np.concatenate([captured[i][mask] for i in cal])
    )
    out: dict[str, Any] = {"color_matrix": np.asarray(x).tolist(), "patterns": {}}
    for n in evaluate:
        i = names.index(n)
        corrected = color.apply_color_matrix(relit[i], x)
        mse = float(np.mean((corrected[mask] - captured[i][mask]) ** 2))
        raw = float(np.mean((relit[i][mask] - captured[i][mask]) ** 2))
        out["patterns"][n] = {
            "mse": mse,
            "psnr": -10.0 * math.log10(max(mse, 1e-30)),
            "psnr_no_color": -10.0 * math.log10(max(raw, 1e-30)),
        }
    ps = [v["psnr"] for v in out["patterns"].values()]
    out["mean_psnr"] = float(np.mean(ps)) if ps else float("nan")
    return out


def adapt_config(
    config: ml_collections.ConfigDict,
    *,
    run: str | os.PathLike,
    checkpoint_step: int,
    session: str | os.PathLike,
    steps: int,
    lr: float,
    holdout: Sequence[str],
    train_patterns: Sequence[str],
    crop: int,
    patterns_per_step: int | None,
    seed: int,
    log_every: int,
    ckpt_every: int,
) -> ml_collections.ConfigDict:
    """The adapted run's config (``OUT/config.json``) from the source run's ``config``.

    The model, dataset (its K, units and basis) and split stay the source's; the loss is the
    relit term alone (``loss.weights``: footprint 0, the view has no footprint targets; relit 1)
    on ``crop`` pixel crops over ``patterns_per_step`` patterns per step (None: all); the
    optimiser is Adam at ``lr`` without clipping; ``train`` holds ``steps``, ``seed`` and the
    log/checkpoint intervals; a new ``adapt`` section names the source (``run`` resolved,
    ``checkpoint_step``), the ``session`` (resolved), ``holdout`` and ``train_patterns``, so a
    rerun into the same folder resumes only the same adaptation (:func:`sssjax.io.run.check_resume`).
    """
    c = config.copy_and_resolve_references()
    c.loss.weights = ml_collections.ConfigDict({"footprint": 0.0, "relit": 1.0})
    c.loss.relit.crop = int(crop)
    c.loss.relit.patterns_per_step = int(patterns_per_step or 0)
    c.optim = ml_collections.ConfigDict({"name": "adam", "lr": float(lr), "clip_norm": 0.0})
    c.train.steps = int(steps)
    c.train.seed = int(seed)
    c.train.log_every = int(log_every)
    c.train.ckpt_every = int(ckpt_every)
    c.adapt = ml_collections.ConfigDict(
        {
            "run": str(Path(run).resolve()),
            "checkpoint_step": int(checkpoint_step),
            "session": str(Path(session).resolve()),
            "holdout": list(holdout),
            "train_patterns": list(train_patterns),
        }
    )
    return c


def run_adapt(
    run_dir: str | os.PathLike,
    session_dir: str | os.PathLike,
    out: str | os.PathLike,
    *,
    steps: int,
    lr: float,
    holdout: Sequence[str] = ("gradient",),
    crop: int | None = None,
    patterns_per_step: int | None = None,
    seed: int = 0,
    log_every: int = 10,
    ckpt_every: int = 50,
    progress: bool = True,
) -> dict[str, Any]:
    """Adapt a trained run to ``session_dir`` with the relit-image loss and report held-out relit PSNR.

    Args:
      run_dir: a training run folder (``config.json``, checkpoints; its dataset for K and scale).
      session_dir: the new view's session: PSP frames, calibration frames, relight captures
        (dots, if any, are not used).
      out: the adapted run folder (module docstring): ``adapt.json``, ``config.json``,
        ``checkpoints/``, ``metrics.jsonl``, ``tb/`` (and ``basis.npy`` where the source has one); an
        existing adaptation of the same settings there is resumed.
      steps, lr: Adam steps and learning rate of the fine-tuning.
      holdout: relight pattern names kept out of the loss and evaluated.
      crop: relit-loss crop size (default the run's ``loss.relit.crop``; at most the image).
      patterns_per_step: optional random subset of patterns per step (None or 0: all).
      seed: the training key's seed (crops and pattern subsets).
      log_every, ckpt_every: steps between logged losses and between checkpoints (the first and
        last steps are always logged, the last always saved).

    Returns the report written to ``OUT/adapt.json``; its ``loss`` is the logged relit loss
    ``[{"step", "loss"}]``. Stops with :class:`sssjax.train.NonFiniteLoss` on a non-finite loss.
    """
    _check_numbers(steps=steps, lr=lr, log_every=log_every, ckpt_every=ckpt_every)
    t0 = time.time()
    run_dir, out = Path(run_dir), Path(out)
    refuse_output_in_session(out, "--out")
    if out.resolve() == run_dir.resolve():
        raise ValueError(
            f"--out {out}: is the source run folder; adapt into another folder (the source's config "
            "and checkpoints would be overwritten)"
        )
    run_folder.claim_run_outputs(out, "adapt", "--out", extra=("adapt.json",), record=False)  # before any work
    config, meta = run_folder.load_run_meta(run_dir)
    k, scale = int(meta["k"]), float(meta["target_scale"])
    session = Session(session_dir, pipeline=RawPipeline.from_meta(meta, f"{config.data.dataset}/dataset.json"))
    holdout = list(holdout)
    seqs, names, relight, train_names = _adapt_patterns(session, holdout)
    crop = min(int(crop or config.loss.relit.crop), *session.camera_shape)
    params, predictor, ckpt_step = run_folder.restore_run(run_dir, config, meta)
    settings = dict(steps=int(steps), lr=float(lr), holdout=holdout, train_patterns=train_names, crop=crop,
                    patterns_per_step=patterns_per_step, seed=seed)  # fmt: skip
    acfg = adapt_config(config, run=run_dir, checkpoint_step=ckpt_step, session=session_dir, **settings,
                        log_every=log_every, ckpt_every=ckpt_every)  # fmt: skip
    tr.validate_config(acfg)
    run_folder.claim_run_outputs(out, "adapt", "--out", extra=("adapt.json",))
    run_folder.check_resume(out, acfg)  # before config.json is rewritten: a refused resume leaves OUT as it was

    view = relit_views.load_relit_view(session, target_scale=scale, sequences=seqs, decoded=decode_session(session))
    train_view = rl.take_patterns(view, [names.index(n) for n in train_names])
    # the relit term; a bad crop or pattern subset raises here, before anything is written
    terms = jobs_train.config_terms(acfg, meta, predictor, relit_views=[train_view])
    metrics_of = functools.partial(view_relit_metrics, predict=predictor, view=view, names=names, k=k,
                                   target_scale=scale, evaluate=relight)  # fmt: skip
    before = metrics_of(params)
    if predictor.basis is not None:  # restore_run and relight of OUT read it beside the checkpoints
        run_folder.write_basis(out, predictor.basis)
    run_folder.write_config(out, acfg)
    state, resumed = _fine_tune(acfg, predictor, params, terms, out, k=k, in_channels=int(meta["in_channels"]),
                                progress=progress)  # fmt: skip
    report = dict(
        run=str(run_dir), checkpoint_step=int(ckpt_step), session=str(session_dir),
        session_has_dots=bool(session.select("dots")), object_pixels=int(np.asarray(view.mask).sum()), **settings,
        adapted_step=int(state.step), resumed_from=resumed, k=k, target_scale=scale,
        before=before, after=metrics_of(state.params), loss=_logged_loss(out, int(state.step)),
    )  # fmt: skip
    return _write_report(out, report, relight, t0)


def _check_numbers(*, steps: int, lr: float, log_every: int, ckpt_every: int) -> None:
    """Errors naming a non-integer step count or interval, or a learning rate that is not positive."""
    for name, v, least in (("steps", steps, 0), ("log_every", log_every, 1), ("ckpt_every", ckpt_every, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
            raise ValueError(f"{name}: expected an integer >= {least}, got {v!r}")
    if isinstance(lr, bool) or not (isinstance(lr, (int, float, np.number)) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr: expected a positive learning rate, got {lr}")


def _adapt_patterns(session: Session, holdout: Sequence[str]):
    """``(sequences, names, relight names, training names)`` of a session's relit captures: the
    HF PSP frames, the calibration frames and the relight captures (:func:`sssjax.jobs.relit_views.relit_records`);
    the loss fits the PSP frames and the relight captures not in ``holdout``. An error names a
    held-out name the session did not capture."""
    seqs = ("psp_hf", "relight", "calib") if session.select("relight") else ("psp_hf", "calib")
    records = relit_views.relit_records(session, sequences=seqs)
    names = [n for n, _ in records]
    relight = [n for n, r in records if r.get("sequence") == "relight"]
    unknown = [n for n in holdout if n not in relight]
    if unknown:
        raise ValueError(
            f"{session.root}: holdout names {unknown}, which are not relight captures of this "
            f"session (it has {relight})"
        )
    train_names = [n for n in names if n.startswith("psp_") or (n in relight and n not in holdout)]
    return seqs, names, relight, train_names


def _fine_tune(acfg, predictor, params, terms, out: Path, *, k: int, in_channels: int, progress: bool):
    """The source's params fine-tuned on ``terms`` into ``out`` (resumed from its newest
    checkpoint): ``(state, the step resumed from or None)``."""
    state = tr.create_state(None, predictor.model, tr.make_optimizer(acfg.optim), k=k, in_channels=in_channels,
                            params=params)  # fmt: skip
    run_folder.clear_partial_checkpoints(out)
    ckpts = run_folder.Checkpoints(out, int(acfg.train.ckpt_every))
    resumed = ckpts.latest_step()
    if resumed is not None:
        state = ckpts.restore(resumed, state)
    train_step = jax.jit(tr.make_train_step(predictor, acfg.loss, terms), donate_argnums=0)
    _, train_key = jax.random.split(jax.random.key(int(acfg.train.seed)))  # as train_and_evaluate's

    def no_batch(step: int) -> dict:  # the relit term reads the view, not a batch; no footprint term
        return {}

    state, _ = tr.fit(
        state,
        train_step,
        train_key,
        no_batch,
        steps=int(acfg.train.steps),
        log=run_folder.MetricLog(out, resume_step=int(state.step)),
        checkpoints=ckpts,
        log_every=int(acfg.train.log_every),
        log_first=True,
        progress=progress,
        desc=f"adapt {out.name}",
    )
    if ckpts.latest_step() is None:  # steps == 0: the source's params, still a run folder
        ckpts.save(int(state.step), state, last=True)
        ckpts.close()
    return state, resumed


def _logged_loss(out: Path, adapted_step: int) -> list[dict[str, float]]:
    """The logged training loss by step, the latest record of each (a resumed run may log a step twice)."""
    logged = {
        int(m["step"]): float(m["loss"])
        for m in run_folder.read_metrics(out)
        if m["split"] == "train" and int(m["step"]) <= adapted_step
    }
    return [{"step": s, "loss": v} for s, v in sorted(logged.items())]


def _write_report(out: Path, report: dict[str, Any], relight: Sequence[str], t0: float) -> dict[str, Any]:
    """The held-out and seen means added to ``report``, written to ``OUT/adapt.json`` (atomically) and printed."""

    def mean_of(res, which):
        v = [res["patterns"][n]["psnr"] for n in which]
        return float(np.mean(v)) if v else float("nan")

    holdout = report["holdout"]
    seen = [n for n in relight if n not in holdout]
    for when in ("before", "after"):
        report[f"heldout_psnr_{when}"] = mean_of(report[when], holdout)
        report[f"seen_psnr_{when}"] = mean_of(report[when], seen)
    report["seconds"] = time.time() - t0
    report["heldout_improved"] = bool(report["heldout_psnr_after"] > report["heldout_psnr_before"])
    tmp = out / "adapt.partial.json"
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    tmp.replace(out / "adapt.json")
    print(format_report(report))
    print(f"adaptation report -> {out / 'adapt.json'}; adapted run folder {out} (sssjax relight --run {out})")
    return report


def format_report(report: Mapping[str, Any]) -> str:
    """A markdown table of relit PSNR per relight pattern before and after adaptation."""
    rows = ["| pattern | held out | PSNR before (dB) | PSNR after (dB) |", "|---|---|---|---|"]
    for n, b in report["before"]["patterns"].items():
        a = report["after"]["patterns"][n]
        rows.append(f"| {n} | {'yes' if n in report['holdout'] else 'no'} | {b['psnr']:.2f} | {a['psnr']:.2f} |")
    first, last = (
        report["loss"][0]["loss"] if report["loss"] else float("nan"),
        report["loss"][-1]["loss"] if report["loss"] else float("nan"),
    )
    rows.append(
        f"\nadaptation: {report['steps']} steps, lr {report['lr']:g}, crop {report['crop']}; relit loss "
        f"{first:.4g} -> {last:.4g}; held-out PSNR {report['heldout_psnr_before']:.2f} -> "
        f"{report['heldout_psnr_after']:.2f} dB"
    )
    return "\n".join(rows)
