"""``sssjax extract``: sessions with dot captures -> a footprint dataset (inputs, targets, ids).

Each session is decoded (:mod:`sssjax.jobs.decode`), its object mask and valid correspondence
select the pixels, and :func:`sssjax.tiles.extract_view` cuts the input tiles (six HF PSP
frames) and the paper's crop targets (dot frames minus the black frame, times |det J|).

``targets="consistent"`` (the default, docs/fidelity.md) then replaces the crop targets by
footprints whose splat reproduces every dot frame (:mod:`sssjax.dotfit`): a low-rank basis is
fitted by PCA of the training views' crop targets (stored as ``basis.npy``), and each view's
footprints are solved in it, with the white frame and the HF PSP frames as further constraints.
``targets="crop"`` keeps the paper's targets (the ablation). One global ``target_scale``
(:func:`sssjax.tiles.target_scale`) over the training views' targets puts them near [0, 1];
it is stored in ``dataset.json``.

Held-out views and objects (``heldout``: view names ``object/view`` or object names) are projected
onto that basis and scaled by that scale, never fitted into them, so nothing a training array holds
depends on a held-out view's captures (docs/fidelity.md, "What the scores may see").
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed

from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from sssjax import basis as basis_lib, dotfit, raw, tiles
from sssjax.jobs import check_workers
from sssjax.splat import pixel_extent
from sssjax.io.dataset import DTYPES, check_dataset_folder, write_dataset
from sssjax.io.session import RawPipeline, Session, SessionError, refuse_output_in_session
from sssjax.jobs.decode import DecodeConfig, decode_session


def view_name(session: Session) -> tuple[str, str]:
    """``(object, view)`` of a session: from its rig metadata, else its folder name."""
    rig = session.meta.get("rig", {})
    obj = rig.get("object") or session.root.name
    view = rig.get("view") or "default"
    return str(obj), str(view)


TARGET_KINDS = ("consistent", "crop")


def dot_captures(session: Session) -> tuple[list, int, np.ndarray]:
    """The session's dot records, their spacing and shifts ``(S, 2)``; errors name the session."""
    dots = session.select("dots")
    if not dots:
        raise SessionError(f"{session.root}: no dot captures; extraction needs the dot grid (sequence 'dots')")
    spacings = {int(r["spacing"]) for r in dots}
    if len(spacings) != 1:
        raise SessionError(f"{session.root}: dot frames mix spacings {sorted(spacings)}")
    return dots, spacings.pop(), np.array([r["shift"] for r in dots], np.int64)


FLAT_COLOURS = {(1.0, 0.0, 0.0): "red", (0.0, 1.0, 0.0): "green", (0.0, 0.0, 1.0): "blue", (1.0, 1.0, 1.0): "white"}


LIGHT_FRAMES = ("hf", "psp")


def light_frames(value: str, key: str) -> str:
    """``value`` if it names a choice of :data:`LIGHT_FRAMES`, else an error naming ``key``."""
    if value not in LIGHT_FRAMES:
        raise ValueError(f"{key}={value!r}: expected one of {LIGHT_FRAMES}")
    return str(value)


def light_demosaic(value: str, key: str) -> str:
    """``value`` if it is ``""`` (the session's own demosaic) or a method of
    :data:`sssjax.raw.HUE_DEMOSAIC_METHODS`, else an error naming ``key``."""
    if value != "" and value not in raw.HUE_DEMOSAIC_METHODS:
        raise ValueError(f"{key}={value!r}: expected '' (the session's demosaic) or one of {raw.HUE_DEMOSAIC_METHODS}")
    return str(value)


def view_light_captures(
    session: Session, black: np.ndarray | float, mask: np.ndarray, *, frames: str = "hf", demosaic: str = ""
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """What every view captured under known dense patterns: its PSP frames then the white frame
    ``(E, H, W, 3)`` (black subtracted), their projector images ``(E, Hp, Wp, 3)``, and the camera's
    cross-talk ``M`` from the flat R/G/B captures over ``mask``
    (:func:`sssjax.dotfit.crosstalk_estimate`; None without them).

    ``frames``: ``"hf"`` the six highest-frequency PSP frames, ``"psp"`` every PSP frame (more
    captures of known patterns average more of the sensor's noise out of what is fitted to them;
    docs/fidelity.md). Memory grows with them: the paper's rig has 54 PSP frames, and each
    ``(E, H, W, 3)`` array of 55 captures is 6.3 GB at 3000 x 3200, against 0.8 GB for ``"hf"``
    (and the fit and the gains hold several), so ``"psp"`` is for views of demo size.

    ``demosaic``: ``"constant_hue"`` demosaics the PSP and white frames of a Bayer session again
    from their measured samples (:func:`sssjax.raw.demosaic_constant_hue`, seeded by the
    session's own demosaic; the R/G/B flats, which only give the cross-talk, stay as they are),
    whose interpolation holds on the object's rim where the session's linear demosaic is biased
    and every fit to these frames learns that bias (docs/fidelity.md, "The light frames'
    demosaic"); ``""`` keeps the session's. An RGB session is unchanged."""
    light_frames(frames, "frames")
    light_demosaic(demosaic, "demosaic")
    flats = {}
    for r in session.select("calib"):
        colour = tuple(float(v) for v in r.get("color", ()))
        if colour in FLAT_COLOURS:
            flats[FLAT_COLOURS[colour]] = session.read(r) - black
    recs = session.high_frequency_records() if frames == "hf" else session.select("psp")
    images = [session.read(r) - black for r in recs]
    pats = [session.projected_pattern(r) for r in recs]
    if "white" in flats:
        images.append(flats["white"])
        pats.append(np.ones(tuple(session.projector_shape) + (3,), np.float32))
    if demosaic and session.cfa is not None:
        # A demosaic keeps the measured samples, so the black-subtracted mosaic is exact; the
        # session's own demosaic seeds the ratios. In place: one frame more in memory, not a list.
        sites = np.asarray(raw.cfa_masks(images[0].shape[:2], cfa=session.cfa), np.float32)
        for i, im in enumerate(images):
            images[i] = np.asarray(
                raw.demosaic_constant_hue(np.sum(im * sites, axis=-1), cfa=session.cfa, seed=session.pipeline.demosaic)
            )
    crosstalk = None
    if all(n in flats for n in ("red", "green", "blue")):
        crosstalk = dotfit.crosstalk_estimate(flats["red"], flats["green"], flats["blue"], mask)
    return np.stack(images), np.stack(pats), crosstalk


def session_extent(session: Session, dec) -> np.ndarray | None:
    """Each camera pixel's side in projector px (:func:`sssjax.splat.pixel_extent` of the decoded
    correspondence) where the session's projector has box pixels (``projector.pixels``), else None."""
    return pixel_extent(dec.correspondence, dec.mask) if session.projector_pixels == "box" else None


def fit_consistent(
    session: Session,
    part: dict[str, np.ndarray],
    basis: np.ndarray,
    *,
    k: int,
    decode: DecodeConfig = DecodeConfig(),
    decoded=None,
    config: dotfit.TargetFitConfig = dotfit.TargetFitConfig(),
) -> tuple[np.ndarray, dict, np.ndarray]:
    """Dot-consistent targets at ``part["coords"]`` and the coefficient map ``(H, W, R', C)`` of
    every fitted pixel (:func:`sssjax.dotfit.view_targets`); ``decoded``: the session's
    :func:`decode_session` result if already at hand."""
    light_frames(config.light_frames, "data.target_fit.light_frames")
    demosaic = light_demosaic(config.light_demosaic, "data.target_fit.light_demosaic")
    dots, spacing, shifts = dot_captures(session)
    dec = decoded if decoded is not None else decode_session(session, decode)
    black = session.black_frame()
    black = 0.0 if black is None else black
    dot_frames = np.stack([session.read(r) for r in dots]) - black
    extra, extra_pats, crosstalk = view_light_captures(
        session,
        black,
        dec.object_mask,
        frames=config.light_frames,
        demosaic=demosaic,
    )
    if not config.unmix:
        crosstalk = None
    elif crosstalk is None:
        print(
            f"sssjax extract: warning: {session.root} has no red, green and blue calibration frames "
            "(sequence 'calib'); its targets are fitted without undoing the camera's colour cross-talk "
            "(data.target_fit.unmix is true; capture the R/G/B flats, or set it false to silence this)",
            file=sys.stderr,
        )
    targets, info, coeff_map = dotfit.view_targets(
        dot_frames=dot_frames,
        dot_shifts=shifts,
        spacing=spacing,
        correspondence=dec.correspondence,
        fit_mask=dec.mask,
        coords=part["coords"],
        basis=basis,
        projector_shape=tuple(session.projector_shape),
        k=k,
        extra_frames=extra,
        extra_patterns=extra_pats,
        crosstalk=crosstalk,
        config=config,
        dense=True,
        cfa=session.cfa,
        object_mask=dec.object_mask,
        extent=session_extent(session, dec),
    )
    info["crosstalk"] = None if crosstalk is None else np.asarray(crosstalk).round(5).tolist()
    return targets, info, coeff_map


def extract_session(
    session: Session, *, k: int, decode: DecodeConfig = DecodeConfig(), decoded=None
) -> dict[str, np.ndarray]:
    """Extract one session's tiles with the paper's crop targets (unscaled); errors name the
    session if it has no dots. ``decoded``: its :func:`decode_session` result if at hand."""
    dots, spacing, shifts = dot_captures(session)
    dec = decoded if decoded is not None else decode_session(session, decode)
    if not dec.object_mask.any():
        raise SessionError(
            f"{session.root}: the decoded object mask is empty (no pixel received enough light or, with"
            " session.json's mask settings, enough global light); see its decode's object_mask.png"
        )
    black = session.black_frame()
    dot_frames = np.stack([session.read(r) for r in dots])
    return tiles.extract_view(
        correspondence=dec.correspondence,
        valid=dec.object_mask,
        hf_frames=session.high_frequency_frames(),
        dot_frames=dot_frames,
        dot_shifts=shifts,
        spacing=spacing,
        k=k,
        black=black,
    )


def fitted_views(views: Sequence[dict], heldout: Sequence[str]) -> list[int]:
    """Indices of the views the basis and target scale are fitted on: those neither named in
    ``heldout`` nor of an object named there; an error if a name matches no view or none is left."""
    known = {v["name"] for v in views} | {v["object"] for v in views}
    unknown = sorted(set(heldout) - known)
    if unknown:
        raise ValueError(f"held-out {unknown} match no session's object or object/view (have {sorted(known)})")
    keep = [i for i, v in enumerate(views) if v["name"] not in heldout and v["object"] not in heldout]
    if not keep:
        raise ValueError(f"every session is held out ({list(heldout)}): nothing to fit the basis and scale on")
    return keep


def run_extract(
    sessions: Sequence[str],
    out: str,
    *,
    k: int = 16,
    dtype: str = "float16",
    pipeline: RawPipeline = RawPipeline(),
    progress: bool = True,
    targets: str = "consistent",
    fit: dotfit.TargetFitConfig = dotfit.TargetFitConfig(),
    heldout: Sequence[str] = (),
    workers: int = 1,
) -> Path:
    """The extract verb: every session -> one dataset folder ``out`` (see the module docstring).

    ``heldout``: views (``object/view``) and objects that the basis and the target scale are not
    fitted on (the evaluation's validation, held-out and unseen views). ``workers``: views whose
    targets are fitted at once, in threads (the same dataset for any count; docs/measurements.md,
    "Views at once")."""
    _check_arguments(sessions, out, k=k, targets=targets, dtype=dtype)
    workers = check_workers(workers, what="views fitted at once")
    opened_sessions = [Session(path, pipeline=pipeline) for path in sessions]  # cheap: metadata only
    fitted_views([dict(zip(("object", "name"), (o, f"{o}/{v}"))) for o, v in map(view_name, opened_sessions)], heldout)
    parts, views, opened = _crop_views(
        sessions, opened_sessions, out, k=k, decode=targets == "consistent", progress=progress
    )
    names = [v["name"] for v in views]
    if len(set(names)) != len(names):
        raise ValueError(f"two sessions have the same object/view name: {names}")
    fit_on = fitted_views(views, heldout)
    extra = {"raw_pipeline": pipeline.to_dict(), "targets": targets, "basis_views": [names[i] for i in fit_on]}
    basis = None
    dense_maps = []
    if targets == "consistent":
        crops = np.concatenate([parts[i]["targets"] for i in fit_on])
        basis = basis_lib.fit_basis(crops, fit.rank, deltas=fit.deltas)
        extra["target_fit"] = dict(fit._asdict(), views={})
        with ThreadPoolExecutor(workers) as pool:
            jobs = [
                pool.submit(fit_consistent, s, part, basis, k=k, decoded=dec, config=fit)
                for (s, dec), part in zip(opened, parts)
            ]
            bar = tqdm(total=len(jobs), desc="extract (fit)", unit="session", disable=not progress)
            for _ in as_completed(jobs):
                bar.update()
            bar.close()
        for job, part, v in zip(jobs, parts, views):  # in the sessions' order
            part["targets"], info, coeff_map = job.result()
            extra["target_fit"]["views"][v["name"]] = info
            fitted = np.any(coeff_map != 0, axis=(-2, -1))  # the samples' pixels the fit reached
            dense_maps.append((part["input_image"], coeff_map, fitted, part["light_image"]))
    scale = tiles.target_scale(np.concatenate([parts[i]["targets"] for i in fit_on]))
    files = {} if basis is None else {"basis": basis}
    files.update(_dense_files(dense_maps, scale, dtype))
    write_dataset(out, parts, views, k=k, target_scale=scale, dtype=dtype, extra=extra, files=files)
    n = sum(len(p["coords"]) for p in parts)
    print(
        f"extracted {n} tiles (K={k}, {targets} targets) from {len(parts)} sessions -> {out} (target_scale {scale:.4g})"
    )
    return Path(out)


def _check_arguments(sessions: Sequence[str], out: str, *, k: int, targets: str, dtype: str) -> None:
    """:func:`run_extract`'s arguments, checked before any work (a refused folder, a bad K,
    target kind or dtype), each error naming its argument."""
    if not sessions:
        raise ValueError("extract needs at least one --session")
    refuse_output_in_session(out, "--out")
    check_dataset_folder(out)  # before the fit: a folder the swap would empty is refused at once
    if not (isinstance(k, int) and 1 <= k <= 512):
        raise ValueError(f"--k {k}: the footprint tile size K must be a whole number of pixels from 1 to 512")
    if targets not in TARGET_KINDS:
        raise ValueError(f"targets must be one of {TARGET_KINDS}, got {targets!r}")
    if dtype not in DTYPES:  # before any work (write_dataset checks it too)
        raise ValueError(f"--dtype must be one of {DTYPES} (tiles are fractions of 1), got {dtype!r}")


def _crop_views(
    paths: Sequence[str], sessions: Sequence[Session], out: str, *, k: int, decode: bool, progress: bool
) -> tuple[list[dict], list[dict], list[tuple]]:
    """Every session's crop samples (:func:`extract_session`): ``(parts, view records, (session,
    decoded or None) pairs)``; ``decode``: decode each session once, for the target fit too."""
    parts, views, opened = [], [], []
    for path, s in tqdm(list(zip(paths, sessions)), desc="extract (crop)", unit="session", disable=not progress):
        obj, view = view_name(s)
        dec = decode_session(s) if decode else None  # decoded once for both passes
        parts.append(extract_session(s, k=k, decoded=dec))
        opened.append((s, dec))
        session_abs = Path(path).resolve()
        views.append(
            {
                "name": f"{obj}/{view}",
                "object": obj,
                "view": view,
                "session": str(session_abs),
                # found again when the dataset moves together with its sessions
                "session_relative": os.path.relpath(session_abs, Path(out).resolve()),
            }
        )
    return parts, views, opened


def _dense_files(dense_maps: list[tuple], scale: float, dtype: str) -> dict[str, np.ndarray]:
    """The dense predictor's training data (sssjax.models.dense): every view's HF image and the
    targets of its samples as coefficients, where the views share one image size (else none)."""
    if not dense_maps:
        return {}
    if len({m[0].shape for m in dense_maps}) != 1:
        print("sssjax extract: views of different image sizes; no dense maps written (the dense predictor needs them)")
        return {}
    return {
        "dense_inputs": np.stack([m[0] for m in dense_maps]).astype(dtype),
        "dense_coeffs": (np.stack([m[1] for m in dense_maps]) * scale).astype(np.float32),
        "dense_mask": np.stack([m[2] for m in dense_maps]).astype(bool),
        "dense_light": (np.stack([m[3] for m in dense_maps]) * scale).astype(np.float32),
    }
