"""Self-supervised adaptation of a trained footprint model to a view without dot captures.

Issue "self-supervised adaptation": a view that was captured without the dot grid has no
footprint targets, but its PSP frames (and any relight captures) are relit images of known
patterns. :func:`run_adapt` restores a trained run, fine-tunes it on such a session with the
relit-image loss alone (:mod:`sssjax.relit_loss`; the six HF PSP frames plus the relight
captures not held out), and reports the relit PSNR of the held-out relight patterns before and
after: ``OUT/adapt.json`` (and ``OUT/params.msgpack``, the adapted parameters).

Relit metrics (:func:`view_relit_metrics`, also used by ``experiments/relit_loss.py``): the whole view
relit from the predicted footprints (:func:`sssjax.relit_loss.relight_full`), in camera units
(the model's target units divided by ``target_scale``), colour corrected by the global 3x3
matrix fitted by least squares to the session's R/G/B calibration frames relit the same way
(paper, "white balance colour correction"), compared with the captures minus the black frame
inside the decoded object mask: MSE and PSNR (peak 1, the sensor range).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import ml_collections
import numpy as np
import optax

from sssjax import color, relit_loss as rl
from sssjax.jobs import relit_views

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


def load_run_config(run_dir: str | os.PathLike) -> tuple[ml_collections.ConfigDict, dict[str, Any]]:
    """A run folder's resolved config and its dataset's ``dataset.json``."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path}: missing; {run_dir} is not a training run folder")
    config = ml_collections.ConfigDict(json.loads(cfg_path.read_text()))
    from sssjax.jobs.relight import find_dataset

    config.data.dataset = str(find_dataset(run_dir, config.data.dataset))
    return config, json.loads((Path(config.data.dataset) / "dataset.json").read_text())


def adapt_params(
    params: Any,
    predict,
    views: Sequence[rl.RelitView],
    *,
    k: int,
    steps: int,
    lr: float,
    crop: int,
    patterns_per_step: int | None = None,
    seed: int = 0,
    log_every: int = 10,
    progress: bool = True,
) -> tuple[Any, list[dict[str, float]]]:
    """Fine-tune ``params`` with Adam on the relit-image loss of ``views`` for ``steps`` steps.

    Returns the adapted params and the logged losses ``[{"step", "loss"}]``. Stops with a
    FloatingPointError on a non-finite loss.
    """
    from tqdm import tqdm

    term = rl.make_relit_term(views, k=k, crop=crop, patterns_per_step=patterns_per_step)
    opt = optax.adam(lr)

    @jax.jit
    def step(params, opt_state, key):
        loss, grads = jax.value_and_grad(lambda p: term(p, predict, None, key))(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    opt_state = opt.init(params)
    key = jax.random.key(seed)
    log: list[dict[str, float]] = []
    for i in tqdm(range(steps), desc="adapt", unit="step", disable=not progress):
        params, opt_state, loss = step(params, opt_state, jax.random.fold_in(key, i))
        if (i + 1) % max(1, log_every) == 0 or i + 1 == steps or i == 0:
            v = float(loss)
            if not math.isfinite(v):
                raise FloatingPointError(f"adaptation: non-finite relit loss at step {i + 1}")
            log.append({"step": i + 1, "loss": v})
    return params, log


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
    progress: bool = True,
) -> dict[str, Any]:
    """Adapt a trained run to ``session_dir`` with the relit-image loss and report held-out relit PSNR.

    Args:
      run_dir: a training run folder (``config.json``, checkpoints; its dataset for K and scale).
      session_dir: the new view's session: PSP frames, calibration frames, relight captures
        (dots, if any, are not used).
      out: folder for ``adapt.json`` and ``params.msgpack``.
      steps, lr: Adam steps and learning rate of the fine-tuning.
      holdout: relight pattern names kept out of the loss and evaluated.
      crop: relit-loss crop size (default the run's ``loss.relit.crop`` or 16, at most the image).
      patterns_per_step: optional random subset of patterns per step.

    Returns the report written to ``OUT/adapt.json``.
    """
    import flax.serialization

    from sssjax.io.session import RawPipeline, Session
    from sssjax.jobs.decode import decode_session
    from sssjax.train import is_dense, make_predict, restore_params, run_basis

    if steps < 0:
        raise ValueError(f"steps: expected >= 0 adaptation steps, got {steps}")
    if not lr > 0:
        raise ValueError(f"lr: expected a positive learning rate, got {lr}")
    t0 = time.time()
    run_dir, out = Path(run_dir), Path(out)
    config, meta = load_run_config(run_dir)
    k, cin, scale = int(meta["k"]), int(meta["in_channels"]), float(meta["target_scale"])
    session = Session(session_dir, pipeline=RawPipeline(**meta.get("raw_pipeline", {})))
    holdout = list(holdout)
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
    params, model, param, ckpt_step = restore_params(run_dir, config, k=k, in_channels=cin)
    basis = run_basis(run_dir) if is_dense(config) else None  # a dense model, read at each tile's centre
    predict = make_predict(model, param, max_log2=float(config.model.get("max_log2", 1.0)), basis=basis)
    dec = decode_session(session)
    view = relit_views.load_relit_view(session, target_scale=scale, sequences=seqs, decoded=dec)
    train_names = [n for n in names if n.startswith("psp_") or (n in relight and n not in holdout)]
    train_view = rl.take_patterns(view, [names.index(n) for n in train_names])
    h, w = session.camera_shape
    relit_cfg = config.loss.get("relit", {}) or {}
    crop = int(crop or relit_cfg.get("crop", 16) or 16)
    crop = min(crop, h, w)

    before = view_relit_metrics(params, predict, view, names, k=k, target_scale=scale, evaluate=relight)
    new_params, log = adapt_params(
        params,
        predict,
        [train_view],
        k=k,
        steps=steps,
        lr=lr,
        crop=crop,
        patterns_per_step=patterns_per_step,
        seed=seed,
        progress=progress,
    )
    after = view_relit_metrics(new_params, predict, view, names, k=k, target_scale=scale, evaluate=relight)

    def mean_of(res, which):
        v = [res["patterns"][n]["psnr"] for n in which]
        return float(np.mean(v)) if v else float("nan")

    seen = [n for n in relight if n not in holdout]
    report = {
        "run": str(run_dir),
        "checkpoint_step": int(ckpt_step),
        "session": str(session_dir),
        "session_has_dots": bool(session.select("dots")),
        "object_pixels": int(np.asarray(view.mask).sum()),
        "steps": int(steps),
        "lr": float(lr),
        "crop": crop,
        "patterns_per_step": patterns_per_step,
        "seed": seed,
        "holdout": holdout,
        "train_patterns": train_names,
        "k": k,
        "target_scale": scale,
        "before": before,
        "after": after,
        "heldout_psnr_before": mean_of(before, holdout),
        "heldout_psnr_after": mean_of(after, holdout),
        "seen_psnr_before": mean_of(before, seen),
        "seen_psnr_after": mean_of(after, seen),
        "loss": log,
        "seconds": time.time() - t0,
    }
    report["heldout_improved"] = bool(report["heldout_psnr_after"] > report["heldout_psnr_before"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "params.msgpack").write_bytes(flax.serialization.to_bytes(new_params))
    (out / "adapt.json").write_text(json.dumps(report, indent=2) + "\n")
    print(format_report(report))
    print(f"adaptation report -> {out / 'adapt.json'}")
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
