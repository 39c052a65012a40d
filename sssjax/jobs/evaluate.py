"""``sssjax evaluate``: a trained run -> the paper's tables, baselines, figures and a report.

For every view of the run's dataset (training views, held-out views, the unseen object) it
computes

1. footprint metrics of the U-Net and the baselines (:mod:`sssjax.baselines`) against the
   dot-grid targets, per split (paper table 1: object+view, train/test, MSE, PSNR, SSIM, LPIPS;
   plus tail error outside the central 3x3 and per-channel energy error);
2. relit metrics per test pattern (paper tables 2 and 3): every method relights the view's relight
   captures and its R/G/B/W calibration frames; the calibration frames only fit the method's 3x3
   colour matrix and are never scored. Test patterns are scored inside the object mask against
   the black-subtracted capture and, on the virtual rig, the noiseless expected capture, beside
   the capture-noise floor, the ceiling of the true footprints through the true geometry, the
   true footprints through the decoded geometry (``truth_decoded_geometry``, not a ceiling: a
   fit can put back light the decoded mask drops) and the ``oracle`` (footprints in the run's
   basis fitted to the noiseless dot and light frames through the decoded geometry: what the
   method's targets would be without noise), and the ``span`` baseline (the pattern as a
   combination of the light frames the refinement fits) (:func:`evaluate_view`); patterns are
   split into smooth (energy) and fine (shape) kinds. Views play roles: ``train``,
   ``validation`` (where defaults are chosen), ``heldout_view`` and ``heldout_object`` (the test
   views); training views are relit only with ``config.eval.relight_train``;

and writes ``report.md`` (+ ``report.json``) with target/output/error figures, footprint
galleries, correspondence and direct/global maps and training curves.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sssjax import baselines, basis as basis_lib, color, dotfit, metrics, patterns as pattern_lib
from sssjax.io import images
from sssjax.io.ground_truth import has_ground_truth, read_ground_truth, read_noiseless_frames
from sssjax.io.dataset import ORACLE_CACHE, FootprintDataset, SPLIT_NAMES, SplitConfig, TRAIN
from sssjax.io.outputs import claim_outputs, json_has
from sssjax.io.session import RawPipeline, Session, SessionError, refuse_output_in_session
from sssjax.jobs.decode import correspondence_preview, decode_session
from sssjax.jobs.extract import dot_captures, extract_session, session_extent, view_light_captures
from sssjax.jobs.relight import (
    compare_figure,
    gain_captures,
    gain_only_options,
    gain_options,
    gather_relighter,
    local_options,
    local_rows,
    lowrank_relighter,
    refined_coefficients,
    refined_predictor,
    relight_view,
    view_inputs,
)
from sssjax.io.run import load_run
from sssjax.jobs import check_workers, config_workers
from sssjax.predictors import Predictor
from sssjax.predictors.base import coefficient_predictor
from sssjax.inference import relight_unstreamed
from sssjax.io.run import read_metrics

METHODS = (
    "unet",
    "unet_refined",
    "unet_local",
    "span",
    "consistent",
    "crop",
    "light_transport",
    "energy_delta",
    "analytic",
    "constant",
    "direct_only",
)
REFERENCES = ("noise_floor", "ceiling_truth", "oracle", "truth_decoded_geometry")
# The roles of views in a report, in its order: the validation views choose every default, the
# test views (held-out view, unseen objects) are scored once, after the choices.
ROLE_ORDER = ("validation", "heldout_view", "heldout_object", "train")
TARGET_METHODS = ("consistent", "crop")  # the dataset's targets (and the crop targets beside consistent ones)
SPLIT_LABEL = {v: k for k, v in SPLIT_NAMES.items()}


def tile_mosaic(tiles: np.ndarray, per_side: int = 8) -> np.ndarray:
    """``(N, K, K, C)`` tiles -> ``(M, per*K, per*K, C)`` mosaics (zero-padded) for LPIPS."""
    n, k = tiles.shape[:2]
    per = per_side * per_side
    m = max(1, -(-n // per))
    pad = np.zeros((m * per,) + tiles.shape[1:], np.float32)
    pad[:n] = tiles
    pad = pad.reshape(m, per_side, per_side, k, k, -1).transpose(0, 1, 3, 2, 4, 5)
    return pad.reshape(m, per_side * k, per_side * k, -1)


_tile_metrics = jax.jit(metrics.footprint_metrics)


@jax.jit
def _mosaic_lpips(p: jax.Array, t: jax.Array) -> jax.Array:
    return metrics.lpips(p, t)


def footprint_metrics(pred: np.ndarray, target: np.ndarray, *, chunk: int = 256) -> dict[str, float]:
    """MSE, PSNR, SSIM (per tile, peak 1), LPIPS (on 8x8 tile mosaics), tail and energy error.

    Computed on fixed-size chunks (zero-padded, padding dropped) so one compilation serves every
    view and split."""
    n = len(pred)
    if n == 0:
        return {}
    sums: dict[str, float] = {}
    for s in range(0, n, chunk):
        p, t = pred[s : s + chunk], target[s : s + chunk]
        m = len(p)
        if m < chunk:
            pad = ((0, chunk - m),) + ((0, 0),) * (p.ndim - 1)
            p, t = np.pad(p, pad), np.pad(t, pad, constant_values=1.0)  # padding: finite metrics
        res = jax.device_get(_tile_metrics(jnp.asarray(p), jnp.asarray(t)))
        for key, v in res.items():
            sums[key] = sums.get(key, 0.0) + float(np.sum(np.asarray(v)[:m]))
    out = {k: v / n for k, v in sums.items()}
    if pred.shape[1] * 8 >= 32:
        mp, mt = tile_mosaic(np.clip(pred, 0, 1)), tile_mosaic(np.clip(target, 0, 1))
        vals = []
        for s in range(0, len(mp), 4):
            a, b = mp[s : s + 4], mt[s : s + 4]
            m = len(a)
            if m < 4:
                a, b = np.concatenate([a, mp[: 4 - m]]), np.concatenate([b, mt[: 4 - m]])
                a, b = a[:4], b[:4]
                if len(a) < 4:  # fewer than 4 mosaics in all: repeat to the fixed batch
                    a, b = np.resize(a, (4,) + a.shape[1:]), np.resize(b, (4,) + b.shape[1:])
            vals += list(np.asarray(_mosaic_lpips(jnp.asarray(a), jnp.asarray(b)))[:m])
        out["lpips"] = float(np.mean(vals))
    return out


def relit_metrics(output: np.ndarray, target: np.ndarray, mask: np.ndarray, *, lpips: bool = True) -> dict[str, float]:
    """Relit-image metrics inside the object mask (:func:`sssjax.metrics.relit_image_metrics`)."""
    return metrics.relit_image_metrics(output, target, mask, lpips_net="alex" if lpips else None)


def _predict_tiles(fn, inputs: np.ndarray, energy: np.ndarray, centres: np.ndarray, batch: int = 512) -> np.ndarray:
    out = []
    for s in range(0, len(inputs), batch):
        x, e, c = inputs[s : s + batch], energy[s : s + batch], centres[s : s + batch]
        n = len(x)
        if n < batch:  # keep one shape for the jitted model
            x = np.concatenate([x, np.zeros((batch - n,) + x.shape[1:], x.dtype)])
            e = np.concatenate([e, np.zeros((batch - n,) + e.shape[1:], e.dtype)])
            c = np.concatenate([c, -np.ones((batch - n, 2), c.dtype)])
        out.append(np.asarray(fn(x, e, c))[:n])
    return np.concatenate(out) if out else np.zeros((0,))


def view_predictors(
    view: dict[str, np.ndarray],
    session: Session,
    *,
    model_fn,
    k: int,
    scale: float,
    mean_tile: np.ndarray,
    coords: np.ndarray,
    targets: np.ndarray,
    target_kind: str = "crop",
) -> dict[str, Callable]:
    """The U-Net and every baseline as per-pixel predictors for one view; ``targets`` (model units)
    at ``coords`` are the dataset's, of kind ``target_kind``; beside consistent targets the view's
    crop targets are cut too (the paper's ablation)."""
    periods, _ = session.psp_periods("x")
    hf = session.high_frequency_frames()
    cov = baselines.analytic_covariance(
        hf, view["correspondence"], view["mask"], p0=min(periods), black=view["black"], k=k
    )
    preds = {
        "unet": model_fn,
        "direct_only": baselines.direct_only(view["direct"], k=k, scale=scale),
        "energy_delta": baselines.energy_delta(k=k),
        "constant": baselines.constant(mean_tile),
        "analytic": baselines.analytic(cov, k=k),
    }
    if len(coords):
        preds[target_kind] = baselines.measured(coords, targets, view["mask"].shape)
    if target_kind != "crop" and session.select("dots"):
        part = extract_session(session, k=k)
        if len(part["coords"]):
            preds["crop"] = baselines.measured(part["coords"], part["targets"] * scale, view["mask"].shape)
    return preds


def view_image_methods(session: Session, view: dict[str, np.ndarray]) -> dict[str, Callable]:
    """Methods that relight without footprints: the light-transport baseline where the view has
    every dot shift of its grid."""
    dots = session.select("dots")
    if not dots:
        return {}
    m = int(dots[0]["spacing"])
    shifts = np.array([r["shift"] for r in dots], np.int64)
    if len({tuple(v) for v in shifts.tolist()}) != m * m:
        return {}
    frames = np.stack([session.read(r) for r in dots]) - view["black"]
    corr = np.where(view["mask"][..., None], view["correspondence"], np.nan)
    return {"light_transport": lambda pats: baselines.light_transport_relight(frames, shifts, m, corr, pats)}


def _mean_tile(ds: FootprintDataset, idx: np.ndarray) -> np.ndarray:
    acc = np.zeros((ds.k, ds.k, int(ds.meta["channels"])), np.float64)
    for s in range(0, len(idx), 4096):
        acc += ds.take(idx[s : s + 4096], ("targets",))["targets"].sum(0)
    return (acc / max(len(idx), 1)).astype(np.float32)


def pattern_span_residuals(session: Session, names: list[str], pats: np.ndarray) -> dict[str, list[float]]:
    """``{name: residual per channel}`` of each pattern against the span of the session's PSP, flat
    and black frames (:func:`sssjax.patterns.span_residual`), warning where a channel that varies
    keeps less than :data:`sssjax.patterns.MIN_SPAN_RESIDUAL` outside it: such a pattern can be
    relit from those captures without footprints, so it does not test them."""
    recs = [r for seq in ("psp", "calib", "black") for r in session.select(seq)]
    if not recs:
        return {}
    frames = np.stack([session.projected_pattern(r) for r in recs])
    out = {}
    for name, pat in zip(names, pats):
        res = pattern_lib.span_residual(pat, frames)
        out[name] = [round(float(v), 4) for v in res]
        low = [
            c
            for c, (v, ch) in enumerate(zip(res, np.moveaxis(pat, -1, 0)))
            if np.ptp(ch) > 0 and v < pattern_lib.MIN_SPAN_RESIDUAL
        ]
        if low:
            print(
                f"sssjax evaluate: warning: test pattern {name!r} of {session.root} lies within the span of the "
                f"session's PSP and flat frames in channel(s) {low} (residual {[round(float(res[c]), 3) for c in low]} "
                f"< {pattern_lib.MIN_SPAN_RESIDUAL}): a sum of those captures relights it without footprints"
            )
    return out


def view_span_method(
    session: Session, view: dict[str, np.ndarray], *, frames: str, demosaic: str
) -> dict[str, Callable]:
    """The ``span`` baseline of one view (:func:`sssjax.baselines.span_relight`) over the light
    frames its refinement fits (``relight.light_frames`` / ``relight.light_demosaic``), weighted by
    the projector pixels its object sees."""
    captures, frame_pats, _ = view_light_captures(
        session, view["black"], view["mask"], frames=frames, demosaic=demosaic
    )
    weights = baselines.projector_coverage(view["correspondence"], view["mask"], tuple(session.projector_shape))
    return {"span": lambda pats: baselines.span_relight(captures, frame_pats, pats, weights=weights)}


@functools.lru_cache(maxsize=1)
def _code_digest() -> bytes:
    """A digest of every source file of the ``sssjax`` package: an oracle map cached by other code
    (any change, the decoder's and the fit's included) is never read back."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for src in sorted(root.rglob("*.py")):
        h.update(src.relative_to(root).as_posix().encode() + b"\0" + src.read_bytes())
    return h.digest()


def oracle_key(session: Session, basis: np.ndarray, fit_meta: dict[str, Any], *, k: int, light_frames: str) -> str:
    """The hex digest of everything :func:`oracle_coefficients` reads: the code, the basis, the
    dataset's fit options, ``k``, the light frames, the session's raw pipeline and every file of
    the session folder (its name, size and modification time)."""
    h = hashlib.sha256(_code_digest())
    h.update(np.ascontiguousarray(basis, np.float32).tobytes())
    options = [fit_meta, int(k), light_frames, session.pipeline.to_dict()]
    h.update(json.dumps(options, sort_keys=True, default=str).encode())
    for f in sorted(session.root.rglob("*")):
        if f.is_file():
            st = f.stat()
            h.update(f"{f.relative_to(session.root).as_posix()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def cached_oracle_coefficients(
    session: Session,
    basis: np.ndarray,
    fit_meta: dict[str, Any],
    *,
    k: int,
    light_frames: str,
    cache: Path | None,
    name: str,
) -> np.ndarray | None:
    """:func:`oracle_coefficients`, read from ``cache`` (the dataset's ``oracle/`` folder) where an
    earlier evaluation fitted it from the same inputs (:func:`oracle_key`), else fitted and written
    there (atomically; the view's stale maps removed). The fit does not depend on the trained
    run, so every run on a dataset shares it. A folder that cannot be written is skipped with a
    note on stderr; an unreadable file is fitted again and replaced."""
    if cache is None:
        return oracle_coefficients(session, basis, fit_meta, k=k, light_frames=light_frames)
    key = oracle_key(session, basis, fit_meta, k=k, light_frames=light_frames)
    stem = name.replace("/", "_")
    path = cache / f"{stem}-{key[:24]}.npy"
    if path.is_file():
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            print(f"sssjax evaluate: {path} is unreadable ({e}); fitting the oracle again", file=sys.stderr)
    fitted = oracle_coefficients(session, basis, fit_meta, k=k, light_frames=light_frames)
    if fitted is None:
        return None
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        cache.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(fitted, np.float32), allow_pickle=False)
        os.replace(tmp, path)
        for old in cache.glob(f"{stem}-*.npy"):  # this view's stale fits (not another view's)
            if old != path and old.name.rsplit("-", 1)[0] == stem:
                old.unlink(missing_ok=True)
    except OSError as e:
        if tmp.parent.is_dir():
            tmp.unlink(missing_ok=True)
        print(f"sssjax evaluate: the oracle's cache {cache} cannot be written ({e}); not cached", file=sys.stderr)
    return fitted


def oracle_coefficients(
    session: Session,
    basis: np.ndarray,
    fit_meta: dict[str, Any],
    *,
    k: int,
    light_frames: str = "psp",
    init: np.ndarray | None = None,
    iterations: int | None = None,
) -> np.ndarray | None:
    """The ``oracle`` ceiling's coefficient map ``(H, W, R', C)`` (target units before the dataset's
    scale): footprints in the run's basis fitted, as the dataset's targets are
    (:func:`sssjax.dotfit.view_targets` with the dataset's fit options), to the *noiseless* dot and
    light frames (the PSP frames ``light_frames`` names, as the run's refinement reads them:
    ``"psp"`` every one, ``"hf"`` the six HF ones, and the white) of a simulated view through its
    *decoded* correspondence and masks, on every object pixel, then refined from those frames as the
    refined U-Net is. No method that sees the same geometry and basis through noisy captures should
    beat it. None without the simulator's noiseless frames. ``init``: an ``(H, W, R', C)``
    coefficient map (the same units) to start the fit from, e.g. the view's dataset targets;
    ``iterations``: the fit's CGLS iterations (default the dataset's)."""
    noiseless = read_noiseless_frames(session.root)
    if noiseless is None or not has_ground_truth(session.root):
        return None
    expected = read_ground_truth(session.root)["expected"]
    if not all(n in expected for n in ("black", "white", "red", "green", "blue")):
        return None
    dots, spacing, shifts = dot_captures(session)
    psp = session.high_frequency_records() if light_frames == "hf" else session.select("psp")
    if any(r["file"] not in noiseless for r in dots + psp):
        return None
    black = expected["black"]
    dec = decode_session(session)
    flats = {n: expected[n] - black for n in ("red", "green", "blue")}
    fields = set(dotfit.TargetFitConfig._fields)
    fit = dotfit.TargetFitConfig(**{kk: v for kk, v in fit_meta.items() if kk in fields})
    # the light frames and the shape refinement the refined U-Net gets, on noiseless RGB frames
    fit = fit._replace(light_frames=light_frames, mosaic=False, redemosaic="", light_demosaic="", refine_shapes=True)
    if iterations is not None:
        fit = fit._replace(iterations=int(iterations))
    start = None
    if init is not None:  # footprints of the fitted pixels (dotfit.dot_system's order), from the map
        pixels = np.argwhere(dec.mask & np.isfinite(dec.correspondence).all(-1))
        a = jnp.asarray(np.asarray(init, np.float32)[pixels[:, 0], pixels[:, 1]])
        start = np.asarray(basis_lib.reconstruct(a, jnp.asarray(basis, jnp.float32)))
    crosstalk = dotfit.crosstalk_estimate(flats["red"], flats["green"], flats["blue"], dec.object_mask)
    coords = np.argwhere(dec.object_mask & dec.mask)
    extra = np.stack([np.asarray(noiseless[r["file"]]) - black for r in psp] + [expected["white"] - black])
    extra_pats = np.stack(
        [session.projected_pattern(r) for r in psp] + [np.ones(tuple(session.projector_shape) + (3,), np.float32)]
    )
    _, _, coeff_map = dotfit.view_targets(
        dot_frames=np.stack([np.asarray(noiseless[r["file"]]) - black for r in dots]),
        dot_shifts=shifts,
        spacing=spacing,
        correspondence=dec.correspondence,
        fit_mask=dec.mask,
        coords=coords,
        basis=basis,
        projector_shape=tuple(session.projector_shape),
        k=k,
        extra_frames=extra,
        extra_patterns=extra_pats,
        crosstalk=crosstalk if fit.unmix else None,
        init=start,
        config=fit,
        dense=True,
        cfa=None,
        object_mask=dec.object_mask,
        extent=session_extent(session, dec),
    )
    return coeff_map


def evaluate_view(
    name: str,
    session: Session,
    *,
    predictors: dict[str, Callable],
    view: dict[str, np.ndarray],
    k: int,
    scale: float,
    band_rows: int,
    batch: int,
    fig_dir: Path | None,
    image_methods: dict[str, Callable[[np.ndarray], np.ndarray]] | None = None,
) -> dict[str, Any]:
    """Relit metrics per method and test pattern for one view.

    Every method relights the view's relight captures (the test patterns) and its R/G/B/W
    calibration frames; the calibration frames only fit that method's 3x3 colour matrix. Each
    test pattern is scored inside the decoded object mask against the black-subtracted capture
    and, on the virtual rig, against the noiseless expected capture (``gt/expected``); the
    ``noise_floor`` entry is the capture itself scored against the noiseless image, and the
    ``ceiling_truth`` / ``truth_decoded_geometry`` entries relight the true footprints through the
    true geometry (every lit pixel) and through the decoded correspondence and object mask.
    Every test pattern's :func:`sssjax.patterns.span_residual` against the session's PSP, flat
    and black frames is kept (``span_residual``), with a warning where a channel keeps less than
    :data:`sssjax.patterns.MIN_SPAN_RESIDUAL` of its variation outside that span.

    ``image_methods`` adds methods that relight patterns ``(P, Hp, Wp, 3)`` into images
    ``(P, H, W, 3)`` directly (camera units), e.g. the light-transport baseline.
    """
    pat_names, pats, captured, noiseless, gt = _relight_captures(session, view)
    nt, mask = len(pat_names), view["mask"]
    relit_all: dict[str, np.ndarray] = {m: np.asarray(fn(pats), np.float32) for m, fn in (image_methods or {}).items()}
    for method, fn in predictors.items():
        relit_all[method] = relight_view(fn, view, pats, k=k, target_scale=scale, band_rows=band_rows, batch=batch)
    relit_all.update(_truth_relights(gt, view, pats, k))
    res: dict[str, Any] = {"span_residual": pattern_span_residuals(session, pat_names, pats[:nt])}
    if noiseless is not None:
        res["noise_floor"] = {
            pn: {"kind": pattern_lib.PATTERN_KINDS.get(pn, "fine"), "noiseless": relit_metrics(c, t, mask, lpips=False)}
            for pn, c, t in zip(pat_names, captured[:nt], noiseless)
        }
    for method, relit in relit_all.items():
        x = color.fit_color_matrix(relit[nt:][:, mask].reshape(-1, 3), captured[nt:][:, mask].reshape(-1, 3))
        relit = color.apply_color_matrix(relit[:nt], x)
        res[method] = {}
        for i, (pn, out, tgt) in enumerate(zip(pat_names, relit, captured[:nt])):
            m = relit_metrics(out, tgt, mask, lpips=method == "unet")
            m["kind"] = pattern_lib.PATTERN_KINDS.get(pn, "fine")
            if noiseless is not None:
                m["noiseless"] = relit_metrics(out, noiseless[i], mask, lpips=False)
            res[method][pn] = m
            if fig_dir is not None and method == "unet":
                compare_figure(
                    fig_dir / f"relit_{name.replace('/', '_')}_{pn}.png",
                    tgt if noiseless is None else noiseless[i],
                    out,
                    mask,
                    f"{name} {pn}: U-Net PSNR {m['psnr']:.2f} dB vs capture"
                    + ("" if noiseless is None else f", {m['noiseless']['psnr']:.2f} dB vs noiseless"),
                )
    return res


def _relight_captures(session: Session, view: dict[str, np.ndarray]) -> tuple:
    """What :func:`evaluate_view` scores against: ``(test pattern names, projected patterns
    (T + F, Hp, Wp, 3) of the T test patterns then the F calibration frames, their
    black-subtracted captures (T + F, H, W, 3), the noiseless expected captures (T, H, W, 3) or
    None, the ground truth or None)``. Raises :class:`SessionError` naming what is missing."""
    tests = session.select("relight")
    calib = session.select("calib")
    if not tests and not calib:
        raise SessionError(f"{session.root}: no relight or calibration captures to evaluate relighting against")
    if not calib:
        raise SessionError(f"{session.root}: no calibration (R/G/B/W) captures to fit the colour matrix on")
    if not tests:
        raise SessionError(f"{session.root}: no relight captures (test patterns) to evaluate relighting against")
    recs = tests + calib
    pat_names = [Path(r["pattern"]).stem for r in tests]
    pats = np.stack([session.projected_pattern(r) for r in recs])
    captured = np.stack([session.read(r) - view["black"] for r in recs])
    gt = read_ground_truth(session.root) if has_ground_truth(session.root) else None
    noiseless = None
    if gt is not None and "black" in gt["expected"] and all(n in gt["expected"] for n in pat_names):
        noiseless = np.stack([gt["expected"][n] - gt["expected"]["black"] for n in pat_names])
    return pat_names, pats, captured, noiseless, gt


def _truth_relights(gt: dict | None, view: dict[str, np.ndarray], pats: np.ndarray, k: int) -> dict[str, np.ndarray]:
    """``ceiling_truth`` (the true footprints through the true geometry) and
    ``truth_decoded_geometry`` (through the decoded correspondence and object mask), where the
    ground truth has footprints of size ``k``; else nothing."""
    if gt is None or gt["footprints"] is None or gt["footprints"].shape[2] != k:
        return {}
    fp = jnp.asarray(np.asarray(gt["footprints"], np.float32))
    p = jnp.asarray(pats)
    return {
        "ceiling_truth": np.asarray(
            relight_unstreamed(fp, jnp.asarray(gt["correspondence"]), jnp.asarray(gt["lit"]), p)
        ),
        "truth_decoded_geometry": np.asarray(
            relight_unstreamed(fp, jnp.asarray(view["correspondence"]), jnp.asarray(view["mask"]), p)
        ),
    }


def footprint_gallery(path: Path, rows: list[tuple[str, np.ndarray]], title: str) -> None:
    """A grid of footprint tiles: one row per method, a few pixels as columns."""
    n = rows[0][1].shape[0]
    with images.figure_file(path, dpi=100, figsize=(1.3 * n, 1.4 * len(rows))) as fig:
        ax = fig.subplots(len(rows), n, squeeze=False)
        scale = max(float(np.percentile(rows[0][1], 99.5)), 1e-6)
        for i, (label, tiles) in enumerate(rows):
            for j in range(n):
                ax[i, j].imshow(images.to_uint8_preview(tiles[j], scale=scale, gamma=3.0))
                ax[i, j].set_xticks([])
                ax[i, j].set_yticks([])
            ax[i, 0].set_ylabel(label, fontsize=8)
        fig.suptitle(title, fontsize=9)
        # A fixed layout: tight_layout measured all 30-odd axes, most of the gallery's time.
        fig.subplots_adjust(
            left=0.04, right=0.99, bottom=0.01, top=1 - 0.35 / (1.4 * len(rows)), wspace=0.1, hspace=0.1
        )


def training_curves(path: Path, run_dir: Path) -> bool:

    rows = read_metrics(run_dir)
    if not rows:
        return False
    with images.figure_file(path, dpi=100, figsize=(9, 3.2)) as fig:
        ax = fig.subplots(1, 2)
        for split in sorted({r["split"] for r in rows}):
            rs = [r for r in rows if r["split"] == split]
            key = "loss" if split == "train" else "mse"
            ax[0].semilogy([r["step"] for r in rs], [r[key] for r in rs], label=f"{split} {key}")
            if "psnr" in rs[0]:
                ax[1].plot([r["step"] for r in rs], [r["psnr"] for r in rs], label=split)
        ax[0].set_xlabel("step")
        ax[0].legend(fontsize=7)
        ax[1].set_xlabel("step")
        ax[1].set_ylabel("footprint PSNR (dB)")
        ax[1].legend(fontsize=7)
        fig.tight_layout()
    return True


def _fmt(m: dict[str, float], keys=("mse", "psnr", "ssim", "lpips")) -> str:
    return " | ".join(f"{m[k]:.4g}" if k in m else "-" for k in keys)


def write_report(out: Path, result: dict[str, Any], figures: dict[str, list[str]]) -> Path:
    """``report.md``: the paper's three tables, the baselines, pattern kinds, figures."""
    lines = [
        f"# sssjax evaluation: {result['run']}",
        "",
        f"Checkpoint step {result['step']}. Footprints in target units (peak ~1); relit images "
        "colour-corrected per method (3x3 matrix fitted on the R/G/B/W captures, which are not scored), inside the "
        "object mask, data range = the reference's 99.9th percentile.",
        "",
    ]
    lines += _footprint_table(result)
    lines += _relit_tables(result)
    lines += _psnr_tables(result)
    lines += _span_table(result)
    lines += _baseline_tables(result)
    lines += ["", "## Headline", ""]
    for k, v in result["headline"].items():
        lines.append(f"- {k}: {v}")
    lines += ["", "## Figures", ""]
    for section, files in figures.items():
        lines += [f"### {section}", ""] + [f"![{Path(f).stem}]({f})" for f in files] + [""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _footprint_table(result: dict[str, Any]) -> list[str]:
    """Table 1: the U-Net's footprints against the dot-grid targets, per view and split."""
    lines = [
        "## Table 1: footprints (U-Net vs dot-grid targets)",
        "",
        "| object/view | split | MSE | PSNR | SSIM | LPIPS | tail err | energy err |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for view, splits in result["footprints"].items():
        for split, methods in splits.items():
            m = methods.get("unet", {})
            if m:
                lines.append(f"| {view} | {split} | {_fmt(m)} | {m['tail_error']:.3f} | {m['energy_error']:.3f} |")
    return lines


def _relit_tables(result: dict[str, Any]) -> list[str]:
    """Tables 2 and 3: the lead method's relit images per pattern, against the capture and the
    noiseless image, beside its distance to the oracle."""
    lead = lead_method(result)
    lines: list[str] = []
    for title, roles in (
        (
            "Table 2: relit images per pattern (validation, training and held-out views)",
            ("validation", "train", "heldout_view", "test"),
        ),
        ("Table 3: unseen objects", ("heldout_object",)),
    ):
        lines += [
            "",
            f"## {title}",
            "",
            f"{lead}, colour-corrected, inside the object mask; PSNR against the capture and "
            "against the noiseless expected capture (nl), and the distance to the oracle (nl).",
            "",
            "| object/view | role | pattern | kind | MSE | PSNR | SSIM | LPIPS | PSNR nl | SSIM nl "
            "| oracle - method (dB, nl) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for view, info in _by_role(result):
            if result["roles"].get(view) not in roles:
                continue
            for pn, m in info.get(lead, {}).items():
                nl = m.get("noiseless", {})
                ceil = info.get("oracle", {}).get(pn, {}).get("noiseless", {})
                gap = f"{ceil['psnr'] - nl['psnr']:.2f}" if nl and ceil else "-"
                nlc = f"{nl['psnr']:.2f} | {nl['ssim']:.4f}" if nl else "- | -"
                lines.append(f"| {view} | {result['roles'][view]} | {pn} | {m['kind']} | {_fmt(m)} | {nlc} | {gap} |")
    return lines


def _psnr_cell(info: dict[str, Any], column: str, pattern: str, against: str) -> str:
    """One cell of :func:`_psnr_tables`: :func:`_psnr` formatted, ``-`` where there is none (a
    capture scored against itself has none)."""
    v = None if against != "noiseless" and column == "noise_floor" else _psnr(info, column, pattern, against)
    return "-" if v is None else f"{v:.2f}"


def _psnr_tables(result: dict[str, Any]) -> list[str]:
    """Relit PSNR of every reference and method per test pattern, against the noiseless image and
    against the capture."""
    cols = [c for c in (*REFERENCES, *METHODS) if any(c in info for info in result["relit"].values())]
    lines: list[str] = []
    for against, title in (("noiseless", "against the noiseless expected capture"), ("capture", "against the capture")):
        lines += [
            "",
            f"## Relit PSNR (dB) per test pattern, {title}",
            "",
            "noise_floor: the capture itself; ceiling_truth: true footprints, true geometry; oracle: footprints "
            "in the run's basis fitted to the noiseless dot and light frames through the decoded geometry; "
            "truth_decoded_geometry: true footprints through the decoded correspondence and object mask (not a "
            "ceiling); span: the pattern as a least-squares combination of the light frames the refinement fits, "
            "relit as that combination of their captures; unet_local: the refinement per pixel in the gather form "
            "(each pixel's transport row; sssjax.gather); consistent / crop: the dot-consistent and the paper's "
            "crop targets; light_transport: sum_j P(j) D_j of the dot frames. Validation views choose every "
            "default; the test views (heldout_view, heldout_object) are scored after the choices.",
            "",
            "| object/view | role | pattern | " + " | ".join(cols) + " |",
            "|---|---|---|" + "---|" * len(cols),
        ]
        for view, info in _by_role(result):
            for pn in info.get("unet", {}):
                cells = [_psnr_cell(info, c, pn, against) for c in cols]
                if any(cc != "-" for cc in cells):
                    lines.append(f"| {view} | {result['roles'][view]} | {pn} | " + " | ".join(cells) + " |")
    return lines


def _span_table(result: dict[str, Any]) -> list[str]:
    """Each test pattern's residual outside the span of the view's captured light frames."""
    lines = [
        "",
        "## Test patterns outside the span of the captured light frames",
        "",
        "Relative residual per channel (R, G, B) of each test pattern's least-squares projection onto the "
        f"session's PSP, flat and black frames, the channel's mean removed (>= {pattern_lib.MIN_SPAN_RESIDUAL} "
        "keeps the pattern a test of footprints; sssjax.patterns.span_residual).",
        "",
        "| object/view | pattern | R | G | B |",
        "|---|---|---|---|---|",
    ]
    for view, info in _by_role(result):
        for pn, r in info.get("span_residual", {}).items():
            lines.append(f"| {view} | {pn} | " + " | ".join(f"{v:.3f}" for v in r) + " |")
    return lines


def _baseline_tables(result: dict[str, Any]) -> list[str]:
    """The baselines' relit PSNR per view (smooth / fine means) and their footprint metrics on
    held-out pixels."""
    lines = [
        "",
        "## Baselines: relit PSNR (dB) per view, mean over smooth / fine test patterns, vs capture",
        "",
        "| object/view | " + " | ".join(f"{m} smooth | {m} fine" for m in METHODS) + " |",
        "|---|" + "---|" * (2 * len(METHODS)),
    ]
    for view, info in _by_role(result):
        cells = []
        for m in METHODS:
            for kind in ("smooth", "fine"):
                vals = [v["psnr"] for v in info.get(m, {}).values() if v["kind"] == kind]
                cells.append(f"{np.mean(vals):.2f}" if vals else "-")
        lines.append(f"| {view} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Baselines: footprint metrics on held-out pixels",
        "",
        "| object/view | split | method | MSE | PSNR | SSIM | LPIPS | tail err | energy err |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for view, splits in result["footprints"].items():
        for split, methods in splits.items():
            if split == "train":
                continue
            for meth, m in methods.items():
                if m:
                    lines.append(
                        f"| {view} | {split} | {meth} | {_fmt(m)} | {m['tail_error']:.3f} | {m['energy_error']:.3f} |"
                    )
    return lines


def _legacy_report(out: Path) -> bool:
    """An evaluation folder written before output manifests: its report.json is an sssjax report."""
    return json_has(out / "report.json", "run", "step", "relit")


def run_evaluate(
    run_dir: str | os.PathLike,
    out: str | os.PathLike,
    *,
    max_tiles: int = 4096,
    methods: tuple[str, ...] = METHODS,
    progress: bool = True,
    views: Sequence[str] | None = None,
    oracle: bool = True,
    workers: int | None = None,
) -> dict[str, Any]:
    """The evaluate verb: see the module docstring. ``views``: the names of the views to evaluate
    (default every view of the dataset); ``oracle``: fit the oracle ceiling on the scored views
    (the costliest reference; an ablation that compares methods on a validation view skips it);
    ``workers``: views evaluated at once, in threads (default the run's ``config.eval.workers``,
    1 where the run predates it). Each view's work is independent and the report is the same for
    any count; views at once multiply the peak memory (docs/measurements.md, "Views at once")."""
    from tqdm import tqdm

    run_dir, out = Path(run_dir), Path(out)
    refuse_output_in_session(out, "--out")
    claim_outputs(out, ("report.json", "report.md", "figures"), verb="evaluate", legacy=_legacy_report, record=False)
    config, meta, params, predictor, step = load_run(run_dir)
    ds = FootprintDataset(config.data.dataset)
    _check_views(ds, views)
    workers = config_workers(config) if workers is None else check_workers(workers, what="views evaluated at once")
    split_cfg = SplitConfig(
        **{kk: (tuple(v) if isinstance(v, (list, tuple)) else v) for kk, v in config.data.split.to_dict().items()}
    )
    labels = ds.split(split_cfg)
    gains = gain_options(config)  # how the energy gains fit the view's captures
    basis_file = Path(ds.root) / "basis.npy"
    ctx = dict(
        model=(predictor, params),
        ds=ds,
        labels=labels,
        view_ids=np.asarray(ds.arrays["view_id"]),
        mean_tile=_mean_tile(ds, np.flatnonzero(labels == TRAIN)),
        pipeline=RawPipeline.from_meta(ds.meta, f"{ds.root}/dataset.json"),  # the one the targets were fitted through
        validation=set(config.data.split.validation_views),
        relight_train=bool(config.eval.relight_train),
        run_basis=np.load(basis_file) if basis_file.is_file() else None,
        methods=methods,
        gains=gains,
        local_damping=local_options(config)["local_damping"],  # the gather form's (unet_local)
        band_rows=int(config.relight.band_rows),
        batch=int(config.relight.batch),
        max_tiles=max_tiles,
        oracle=oracle,
    )
    claim_outputs(out, ("report.json", "report.md", "figures"), verb="evaluate", legacy=_legacy_report)
    ctx["fig_dir"] = out / "figures"
    ctx["fig_dir"].mkdir(parents=True, exist_ok=True)
    figures: dict[str, list[str]] = {"relit": [], "footprints": [], "decoding": [], "training": []}
    result: dict[str, Any] = {"run": str(run_dir), "step": step, "footprints": {}, "relit": {}, "roles": {}}
    chosen = [(vi, v) for vi, v in enumerate(ds.meta["views"]) if views is None or v["name"] in views]
    bar = tqdm(total=len(chosen), desc="evaluate", unit="view", disable=not progress)
    with ThreadPoolExecutor(workers) as pool:
        futures = [pool.submit(_evaluate_one, vi, v, **ctx) for vi, v in chosen]
        try:
            for f in as_completed(futures):
                f.result()  # a failed view stops the evaluation with its own error
                bar.update()
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    bar.close()
    for f in futures:  # in the dataset's view order, whichever finished first
        name, role, footprints, relit, figs = f.result()
        result["roles"][name] = role
        result["footprints"][name] = footprints
        if relit is not None:
            result["relit"][name] = relit
        for kind, paths in figs.items():
            figures[kind] += paths
    return _write_outputs(out, run_dir, result, figures)


def _evaluate_one(vi: int, v: dict[str, Any], *, ds: FootprintDataset, labels: np.ndarray, view_ids: np.ndarray,
                  pipeline: RawPipeline,
                  validation: set[str], relight_train: bool, fig_dir: Path, max_tiles: int, band_rows: int,
                  batch: int, **kw: Any) -> tuple:  # fmt: skip
    """One view of :func:`run_evaluate` (``kw``: :func:`_view_methods`' options): ``(name, role,
    footprint metrics per split, relit metrics or None, {figure kind: report paths})``."""
    name = v["name"]
    session = Session(v["session"], pipeline=pipeline)
    idx_v = np.flatnonzero(view_ids == vi)
    role = _view_role(name, labels[idx_v], validation)
    relit_here = relight_train or role != "train"
    view = view_inputs(session)
    preds, image_methods, dense_relit = _view_methods(
        session=session, view=view, ds=ds, rows=ds.take(idx_v, ("targets", "coords")), relit_here=relit_here,
        scored=relit_here and role != "train", batch=batch, name=name, **kw,
    )  # fmt: skip
    k, scale = ds.k, float(ds.meta["target_scale"])
    footprints, figs = _footprint_metrics_by_split(
        name, ds, labels, idx_v, preds, scale=scale, batch=batch, max_tiles=max_tiles, fig_dir=fig_dir
    )
    figures = {"footprints": figs, "decoding": _decoding_figures(fig_dir, name, view, session), "relit": []}
    if not relit_here:
        return name, role, footprints, None, figures
    streamed = {m: f for m, f in preds.items() if m not in dense_relit}
    opts = dict(view=view, k=k, scale=scale, band_rows=band_rows, batch=batch, fig_dir=fig_dir)
    relit = evaluate_view(name, session, predictors=streamed, image_methods=image_methods, **opts)
    figures["relit"] = [f"figures/relit_{name.replace('/', '_')}_{pn}.png" for pn in relit["unet"]]
    return name, role, footprints, relit, figures


def _check_views(ds: FootprintDataset, views: Sequence[str] | None) -> None:
    """``views`` (names to evaluate, ``None``: every view) must be views of ``ds``."""
    known = [v["name"] for v in ds.meta["views"]]
    unknown = sorted(set(views or ()) - set(known))
    if unknown:
        raise ValueError(f"views={unknown}: not views of the dataset {ds.root} (it has {', '.join(known)})")


def _write_outputs(out: Path, run_dir: Path, result: dict[str, Any], figures: dict[str, list[str]]) -> dict[str, Any]:
    """The training curves, ``report.json`` (with the headline) and ``report.md``; prints the
    headline and returns ``result``."""
    if training_curves(out / "figures" / "training_curves.png", run_dir):
        figures["training"].append("figures/training_curves.png")
    result["headline"] = headline(result)
    (out / "report.json").write_text(json.dumps(result, indent=2) + "\n")
    report = write_report(out, result, figures)
    print(f"report: {report}")
    for key, val in result["headline"].items():
        print(f"  {key}: {val}")
    return result


def _view_role(name: str, view_labels: np.ndarray, validation: set[str]) -> str:
    """A view's role in the report from its tiles' split labels: ``train`` (its held-out tiles
    are a within-view test split), ``validation`` (named in ``validation``), ``heldout_view`` or
    ``heldout_object``."""
    codes = np.unique(view_labels)
    role = SPLIT_LABEL[int(codes.max())] if len(codes) else "train"
    return "train" if role == "test" else ("validation" if name in validation else role)


def _view_methods(
    model: tuple[Predictor, Any],
    session: Session,
    view: dict[str, np.ndarray],
    *,
    ds: FootprintDataset,
    rows: dict[str, np.ndarray],
    mean_tile: np.ndarray,
    relit_here: bool,
    scored: bool,
    run_basis: np.ndarray | None,
    methods: tuple[str, ...],
    gains: dict[str, Any],
    batch: int,
    local_damping: float = 0.1,
    oracle: bool = True,
    name: str = "",
) -> tuple[dict[str, Callable], dict[str, Callable], dict[str, Callable]]:
    """The methods :func:`run_evaluate` scores on one view: ``(per-pixel footprint predictors,
    whole-image relighters, the relighters of coefficient maps)``. ``model``: the run's
    ``(predictor, params)``; ``rows``: the view's dataset targets and coords; ``relit_here``: the
    view is relit (the refinement and the span baseline are built); ``scored``: a validation or
    test view (the oracle ceiling is fitted, or read from the dataset's cache of it,
    :func:`cached_oracle_coefficients`, unless ``oracle`` is false; ``name`` the view's, the cache
    file's name). ``local_damping``: the
    gather form's shape damping (``unet_local``, :func:`sssjax.jobs.relight.local_rows`)."""
    predictor, params = model
    k, scale = ds.k, float(ds.meta["target_scale"])
    # The predictor's coefficient map (and its refined copy) is read per pixel for the footprint
    # metrics and relit by FFT convolutions (sssjax.lowrank); the ``unet`` footprint metrics score
    # the predictor's own footprints (a tile model's K x K outputs, not their projection).
    maps: dict[str, Any] = {}
    coeffs = predictor.coefficients(params, view, scale=scale, batch=batch)
    refined = [m for m in ("unet_refined", "unet_local") if m in methods] if coeffs is not None and relit_here else []
    # the light captures both refinements fit, read once
    light = (
        gain_captures(session, view, scale=scale, frames=gains["frames"], demosaic=gains["demosaic"])
        if refined
        else None
    )
    if coeffs is not None:
        maps["unet"] = coeffs
        if "unet_refined" in refined:
            basis = jnp.asarray(predictor.basis)
            maps["unet_refined"] = refined_coefficients(session, view, coeffs, basis, scale=scale, light=light, **gains)
    dense_relit = {m: lowrank_relighter(a, jnp.asarray(predictor.basis), view, scale=scale) for m, a in maps.items()}
    model_fn = predictor.pixel_fn(params, view, scale=scale, coefficients=coeffs)
    preds = view_predictors(
        view,
        session,
        model_fn=model_fn,
        k=k,
        scale=scale,
        mean_tile=mean_tile,
        coords=np.asarray(rows["coords"], np.int64),
        targets=rows["targets"],
        target_kind=str(ds.meta.get("targets", "crop")),
    )
    if "unet_refined" in methods and "unet" in preds and relit_here:
        if "unet_refined" in maps:
            preds["unet_refined"] = coefficient_predictor(maps["unet_refined"], jnp.asarray(predictor.basis))
        else:  # a predictor without a basis: the energy gains only
            preds["unet_refined"] = refined_predictor(
                session, view, preds["unet"], k=k, scale=scale, batch=batch, **gain_only_options(gains)
            )
    preds = {m: f for m, f in preds.items() if m in methods}
    image_methods = {m: f for m, f in view_image_methods(session, view).items() if m in methods}
    image_methods.update({m: f for m, f in dense_relit.items() if m in methods})
    if "unet_local" in refined:
        basis = jnp.asarray(predictor.basis)
        rows = local_rows(session, view, coeffs, basis, scale=scale, gains=gains, damping=local_damping, light=light)
        image_methods["unet_local"] = gather_relighter(rows, basis, view, scale=scale)
    if "span" in methods and relit_here:
        image_methods.update(view_span_method(session, view, frames=gains["frames"], demosaic=gains["demosaic"]))
    if oracle and scored and run_basis is not None and "target_fit" in ds.meta:
        image_methods.update(_oracle_method(session, view, ds, run_basis, frames=gains["frames"], name=name))
    return preds, image_methods, dense_relit


def _oracle_method(
    session: Session, view: dict[str, np.ndarray], ds: FootprintDataset, basis: np.ndarray, *, frames: str, name: str
) -> dict[str, Callable]:
    """``{"oracle": relighter}`` of the view's oracle fit (:func:`cached_oracle_coefficients`, the
    dataset's cache), or ``{}`` where the session has no noiseless frames."""
    fitted = cached_oracle_coefficients(
        session,
        basis,
        ds.meta["target_fit"],
        k=ds.k,
        light_frames=frames,
        cache=Path(ds.root) / ORACLE_CACHE,
        name=name or session.root.name,
    )
    if fitted is None:
        return {}
    scale = float(ds.meta["target_scale"])
    return {"oracle": lowrank_relighter(jnp.asarray(fitted * scale), jnp.asarray(basis), view, scale=scale)}


def _footprint_metrics_by_split(
    name: str,
    ds: FootprintDataset,
    labels: np.ndarray,
    idx_v: np.ndarray,
    preds: dict[str, Callable],
    *,
    scale: float,
    batch: int,
    max_tiles: int,
    fig_dir: Path,
) -> tuple[dict[str, dict], list[str]]:
    """Footprint metrics of every predictor per split on (a deterministic subset of) one view's
    tiles, and a gallery figure per held-out split: ``({split: {method: metrics}}, figures)``."""
    out: dict[str, dict] = {}
    figs: list[str] = []
    for code in np.unique(labels[idx_v]):
        idx = idx_v[labels[idx_v] == code]
        if len(idx) > max_tiles:
            idx = idx[np.linspace(0, len(idx) - 1, max_tiles).astype(int)]
        d = ds.take(idx, ("inputs", "targets", "light", "coords"))
        centres = np.asarray(d["coords"], np.int64)
        energy = d["light"] * scale
        split = SPLIT_LABEL[int(code)]
        out[split] = {}
        for meth, fn in preds.items():
            if meth in TARGET_METHODS:
                continue
            p = _predict_tiles(fn, d["inputs"], energy, centres, batch=batch)
            out[split][meth] = footprint_metrics(p, d["targets"])
        if split != "train":
            pick = np.linspace(0, len(idx) - 1, min(8, len(idx))).astype(int)
            gallery = [("target", d["targets"][pick])]
            for meth in [m for m in ("unet", "analytic", "constant") if m in preds]:
                gallery.append(
                    (meth, _predict_tiles(preds[meth], d["inputs"][pick], energy[pick], centres[pick], batch=batch))
                )
            f = fig_dir / f"footprints_{name.replace('/', '_')}_{split}.png"
            footprint_gallery(f, gallery, f"{name} ({split}): footprints at {len(pick)} pixels")
            figs.append(f"figures/{f.name}")
    return out, figs


def _decoding_figures(fig_dir: Path, name: str, view: dict[str, np.ndarray], session: Session) -> list[str]:
    """The view's correspondence, direct, global and mask pictures; returns their report paths."""
    base = name.replace("/", "_")
    images.write_image(
        fig_dir / f"corr_{base}.png", correspondence_preview(view["correspondence"], session.projector_shape)
    )
    images.write_image(fig_dir / f"direct_{base}.png", images.to_uint8_preview(view["direct"]))
    images.write_image(fig_dir / f"global_{base}.png", images.to_uint8_preview(view["global"]))
    images.write_image(fig_dir / f"mask_{base}.png", (view["mask"] * 255).astype(np.uint8))
    return [f"figures/{p}_{base}.png" for p in ("corr", "direct", "global", "mask")]


def _by_role(result: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """The relit views in report order: validation, held-out view, unseen objects, training."""
    order = {r: i for i, r in enumerate(ROLE_ORDER)}
    return sorted(result["relit"].items(), key=lambda kv: order.get(result["roles"].get(kv[0], "train"), len(order)))


def lead_method(result: dict[str, Any]) -> str:
    """The method a report leads with: the refined U-Net where it was evaluated, else the U-Net."""
    return "unet_refined" if any("unet_refined" in info for info in result["relit"].values()) else "unet"


def _psnr(info: dict[str, Any], method: str, pattern: str, against: str) -> float | None:
    m = info.get(method, {}).get(pattern)
    if m is None:
        return None
    return m.get("noiseless", {}).get("psnr") if against == "noiseless" else m.get("psnr")


def headline(result: dict[str, Any]) -> dict[str, str]:
    """Per validation and test view: the lead method's (:func:`lead_method`) relit PSNR per test
    pattern against the noiseless image (or the capture on a real rig) beside the oracle, the span
    baseline and the true footprints through the decoded geometry; the mean relit PSNR of every
    method over the test views; and how many footprint-free baselines the U-Net beats there."""
    out = {}
    lead = lead_method(result)
    held = [v for v, r in result["roles"].items() if r in ("heldout_object", "heldout_view") and v in result["relit"]]
    held = held or list(result["relit"])
    shown = [v for v, r in result["roles"].items() if r == "validation" and v in result["relit"]] + held
    for v in shown:
        info = result["relit"][v]
        if lead not in info:
            continue
        against = "noiseless" if any("noiseless" in m for m in info[lead].values()) else "capture"
        parts = []
        for p in info[lead]:
            refs = [(r, _psnr(info, r, p, against)) for r in ("oracle", "span", "truth_decoded_geometry")]
            refs_txt = ", ".join(f"{r} {x:.2f}" for r, x in refs if x is not None)
            parts.append(f"{p} {_psnr(info, lead, p, against):.2f}" + (f" ({refs_txt})" if refs_txt else ""))
        out[f"{result['roles'][v]} {v} {lead} relit PSNR vs {against} (dB)"] = "; ".join(parts)
    means = {
        m: np.mean(
            [np.mean([x["psnr"] for x in result["relit"][v][m].values()]) for v in held if m in result["relit"][v]]
        )
        for m in METHODS
        if any(m in result["relit"][v] for v in held)
    }
    out["mean relit PSNR vs capture on the test views"] = ", ".join(f"{m} {p:.2f} dB" for m, p in means.items())
    if "unet" not in means:
        return out
    others = [
        m for m in means if m not in ("unet", "unet_refined", "unet_local", "span", *TARGET_METHODS, "light_transport")
    ]
    beaten = [m for m in others if means["unet"] > means[m]]
    out["U-Net beats"] = f"{len(beaten)}/{len(others)} footprint baselines ({', '.join(beaten) or 'none'})"
    if "unet_refined" in means and "span" in means:
        out["refined U-Net - span (reads the same captures)"] = f"{means['unet_refined'] - means['span']:+.2f} dB"
    return out
