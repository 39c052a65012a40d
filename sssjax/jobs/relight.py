"""``sssjax relight``: a trained run + a session's HF frames + pattern images -> relit images.

Writes into ``OUT``: ``NAME.exr`` (linear, camera units, colour corrected), ``NAME.png``
(preview), ``color_matrix.json`` (the 3x3 matrix fitted from the session's R/G/B/W captures),
and where the session holds a capture of a pattern of the same name, ``NAME_compare.png``
(target / output / error) and ``relight.json`` with PSNR/SSIM inside the object mask. The colour
matrix is also stored with the run (``RUN/color/<session name>.json``).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sssjax import color, gather, metrics, splat as splat_lib, tiles as fp_extract
from sssjax.io import images
from sssjax.io.session import RawPipeline, Session, SessionError, read_pattern, refuse_output_in_session
from sssjax.io.run import load_run_meta, restore_run
from sssjax.jobs.decode import DecodeConfig, decode_session
from sssjax.predictors import Predictor
from sssjax.predictors.base import model_inputs
from sssjax.inference import (
    energy_gains,
    energy_gains_lowrank,
    frame_mesh,
    on_default_device,
    on_mesh,
    predict_footprints,
    refine_coefficients_lowrank,
    relight_streamed,
    residual_region,
    support_box,
)
from sssjax.jobs.extract import light_demosaic, light_frames, session_extent, view_light_captures
from sssjax.lowrank import relight_planar, to_planar


GAIN_RESIDUAL_KEY = "config relight.gain_residual"


def gain_options(config) -> dict[str, Any]:
    """The run config's options of the energy gains and shape refinement at inference, as
    keywords of :func:`refined_coefficients`: ``relight.light_frames`` (the PSP captures fitted
    beside the white frame: ``"hf"`` or ``"psp"``), ``relight.gain_residual`` (where the captures
    are compared: ``"object"`` or ``"all"``), ``relight.refine_shapes`` (then the coefficients
    too), ``relight.iterations`` (both solves' PCG steps), ``relight.gain_damping`` /
    ``relight.refine_damping`` and ``relight.light_demosaic``
    (those captures demosaiced again by constant hue, ``"constant_hue"``, or as the session
    demosaics them, ``""``: :func:`sssjax.jobs.extract.view_light_captures`). Their defaults are
    the base config's (:mod:`sssjax.base_config`); an error names a bad value."""

    rc = config.relight
    frames = light_frames(rc.light_frames, "config relight.light_frames")
    demosaic = light_demosaic(rc.light_demosaic, "config relight.light_demosaic")
    residual_region(rc.gain_residual, None, key=GAIN_RESIDUAL_KEY)
    if not isinstance(rc.refine_shapes, bool):
        raise ValueError(f"config relight.refine_shapes={rc.refine_shapes!r}: expected true or false")
    damp = {key: _positive_number(rc, key) for key in ("gain_damping", "refine_damping")}
    steps = _whole_number(rc, "iterations", "steps")
    return {
        "frames": frames,
        "residual": rc.gain_residual,
        "shapes": rc.refine_shapes,
        "demosaic": demosaic,
        "iterations": steps,
        **damp,
    }


def gain_only_options(options: dict[str, Any]) -> dict[str, Any]:
    """:func:`gain_options` without the shape refinement's keywords (:func:`refined_predictor`, whose
    splat-form gains keep their 15 steps)."""
    return {k: v for k, v in options.items() if k not in ("shapes", "refine_damping", "iterations")}


def gain_captures(
    session: Session,
    view: dict[str, np.ndarray],
    *,
    scale: float,
    frames: str = "hf",
    demosaic: str = "",
    span: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """What the energy gains fit: the view's light captures (:func:`sssjax.jobs.extract.view_light_captures`)
    ``(E, H, W, 3)`` in the projector's colour basis (the R/G/B cross-talk undone) and target units
    (``scale``), and their patterns sampled at each masked pixel's correspondence ``(E, H, W, 3)``.
    ``span`` (the default): both rotated onto their projector patterns' span
    (:func:`sssjax.gather.pattern_span`), so both are ``(J, H, W, 3)`` (the demo's white + 30 PSP
    frames are 21). Every least squares over the frames, its preconditioners and so its CG
    iterates stay the same (docs/fidelity.md, "Fewer frames, the same solution"); ``False`` keeps
    the frames as captured (the reference)."""

    mask = view["mask"]
    captures, pats, crosstalk = view_light_captures(session, view["black"], mask, frames=frames, demosaic=demosaic)
    if crosstalk is not None:
        captures = captures @ np.linalg.inv(crosstalk).T.astype(np.float32)
    corr = np.where(mask[..., None], view["correspondence"], np.nan)
    w = splat_lib.projector_light(jnp.asarray(pats, jnp.float32), jnp.asarray(corr, jnp.float32), view_extent(view))
    captures = jnp.asarray(captures * scale, jnp.float32)
    if span:
        captures, w = gather.rotate(gather.pattern_span(jnp.asarray(pats, jnp.float32)), captures, w)
    return captures, w


def view_extent(view: dict[str, Any]) -> jax.Array | None:
    """The view's camera-pixel extent in projector px where its projector has box pixels
    (``view["extent"]``, :func:`view_inputs`), else None (bilinear sampling)."""
    ext = view.get("extent")
    return None if ext is None else jnp.asarray(ext, jnp.float32)


def refined_coefficients(
    session: Session,
    view: dict[str, np.ndarray],
    coeffs: jax.Array,
    basis: jax.Array,
    *,
    scale: float,
    frames: str = "hf",
    residual: str = "object",
    shapes: bool = True,
    demosaic: str = "",
    gain_damping: float = 0.01,
    refine_damping: float = 0.03,
    solver: str = "pcg",
    iterations: int = 15,
    light: tuple[jax.Array, jax.Array] | None = None,
    box: bool = True,
    mesh: jax.sharding.Mesh | None = None,
) -> jax.Array:
    """A coefficient map times per-pixel energy gains that make it reproduce the view's own white
    and HF PSP captures (``frames="psp"``: every PSP capture; config ``relight.light_frames``)
    (:func:`sssjax.inference.energy_gains_lowrank`; the low-rank form of :func:`refined_predictor`,
    which never builds the ``(H, W, K, K, C)`` footprints). ``residual``: where the captures are
    compared (:func:`sssjax.inference.residual_region`). ``shapes`` (config ``relight.refine_shapes``): then the
    coefficients themselves are refined from the same captures, the gained prediction as the
    prior (:func:`sssjax.inference.refine_coefficients_lowrank`; inside the object mask).
    ``demosaic`` (config ``relight.light_demosaic``): how the captures are demosaiced
    (:func:`sssjax.jobs.extract.view_light_captures`). ``gain_damping`` / ``refine_damping``
    (config ``relight.gain_damping`` / ``relight.refine_damping``): the two solves' Tikhonov weights
    relative to their normal equations' diagonals. ``solver`` / ``iterations``: both solves'
    (``"pcg"``, 15, the default here; ``"cg"``, 60, the reference: docs/fidelity.md, "A faster refinement";
    config ``relight.iterations``, 8, is what :func:`gain_options` passes).
    ``light``: the view's :func:`gain_captures` of these options where they were read already
    (by default on their patterns' span). ``box``: both solves on the mask's bounding box
    (:func:`sssjax.inference.support_box`: the same minimiser at the box's cost), else on the
    whole image. ``mesh``: both solves with the captures split over its devices
    (:func:`sssjax.inference.frame_mesh`: the same minimiser to float32 rounding; one view
    relit at a time, as ``sssjax relight`` does, is 1.4x faster on two CPU cores), else on the
    default device."""

    captures, w = light or gain_captures(session, view, scale=scale, frames=frames, demosaic=demosaic)
    # Both solves on the mask's box (the same minimiser at the box's cost: inference.support_box).
    h, w_ = np.shape(view["mask"])
    margin = 0 if residual == "object" else int(basis.shape[1]) // 2
    rows, cols = support_box(view["mask"], margin=margin) if box else (slice(0, h), slice(0, w_))
    full = on_default_device(coeffs)
    mask = np.asarray(view["mask"], bool)[rows, cols]
    coeffs, basis, w, captures, mask = on_mesh(
        mesh, full[rows, cols], basis, w[:, rows, cols], captures[:, rows, cols], mask
    )
    gains = energy_gains_lowrank(
        coeffs,
        basis,
        w,
        captures,
        mask,
        damping=gain_damping,
        where=residual_region(residual, mask, key=GAIN_RESIDUAL_KEY),
        solver=solver,
        iterations=iterations,
        mesh=mesh,
    )
    coeffs = coeffs * gains[:, :, None, :]
    if shapes:
        coeffs = refine_coefficients_lowrank(
            coeffs, basis, w, captures, mask, damping=refine_damping, solver=solver, iterations=iterations, mesh=mesh
        )
    return full.at[rows, cols].set(on_default_device(coeffs))


def lowrank_relighter(
    coeffs: jax.Array, basis: jax.Array, view: dict[str, np.ndarray], *, scale: float, chunk: int = 8
) -> Callable[[np.ndarray], np.ndarray]:
    """``relight_fn(patterns (P, Hp, Wp, 3)) -> (P, H, W, 3)`` camera units (before colour
    correction): :func:`sssjax.lowrank.relight_planar` of the coefficient map inside the view's
    mask (taken to the planar layout once), ``chunk`` patterns per call (one compiled shape)."""

    planar = jax.jit(to_planar)(on_default_device(coeffs))
    corr = jnp.asarray(view["correspondence"], jnp.float32)
    mask = jnp.asarray(view["mask"])
    extent = view_extent(view)
    return _chunked(lambda part: relight_planar(planar, basis, corr, mask, part, extent), chunk=chunk, scale=scale)


def _chunked(relight_chunk: Callable[[jax.Array], jax.Array], *, chunk: int, scale: float):
    """``relight_fn(patterns (P, Hp, Wp, 3)) -> (P, H, W, 3) / scale`` from ``relight_chunk`` of
    exactly ``chunk`` patterns a call (the last chunk zero-padded: one compiled shape)."""

    def relight_fn(patterns):
        pats = np.asarray(patterns, np.float32)
        out = []
        for s in range(0, len(pats), chunk):
            part = pats[s : s + chunk]
            n = len(part)
            if n < chunk:
                part = np.concatenate([part, np.zeros((chunk - n,) + part.shape[1:], np.float32)])
            out.append(np.asarray(relight_chunk(jnp.asarray(part)))[:n])
        return np.concatenate(out) / scale

    return relight_fn


def local_options(config) -> dict[str, Any]:
    """The run config's choice of refinement at inference, ``relight.refinement`` (``"image"``:
    :func:`refined_coefficients`; ``"local"``: :func:`local_rows`; ``"auto"``: the image-wide one
    where the object mask's box has at most ``relight.image_max_pixels`` pixels, else the local
    one, :func:`choose_refinement`), and the local form's ``relight.local_damping``; an error
    names a bad value."""
    rc = config.relight
    if rc.refinement not in ("auto", "image", "local"):
        raise ValueError(f"config relight.refinement={rc.refinement!r}: expected 'auto', 'image' or 'local'")
    most = _whole_number(rc, "image_max_pixels", "pixels")
    damping = _positive_number(rc, "local_damping")
    return {"refinement": rc.refinement, "local_damping": damping, "image_max_pixels": most}


def choose_refinement(options: dict[str, Any], mask: np.ndarray) -> str:
    """``"image"`` or ``"local"``: :func:`local_options`' choice, ``"auto"`` resolved by the size of
    the object mask's box (:func:`sssjax.inference.support_box`, the image-wide solver's domain;
    its cost grows with the box, hours at the paper's scale: docs/measurements.md)."""
    if options["refinement"] != "auto":
        return options["refinement"]
    rows, cols = support_box(mask)
    return "image" if (rows.stop - rows.start) * (cols.stop - cols.start) <= options["image_max_pixels"] else "local"


def _whole_number(rc, key: str, unit: str) -> int:
    """``config.relight[key]``, or an error naming the key unless it is a whole number >= 1 of
    ``unit`` (a run's config lacking the key reads the base config's, ``complete_config``)."""
    v = rc[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"config relight.{key}={v!r}: expected a whole number of {unit} >= 1")
    return v


def _positive_number(rc, key: str) -> float:
    """``config.relight[key]`` as a float, or an error naming the key unless it is a positive
    finite number (a run's ``config.json`` can hold any type)."""
    v = rc[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 and np.isfinite(v)):
        raise ValueError(f"config relight.{key}={v!r}: expected a positive number")
    return float(v)


def local_rows(
    session: Session,
    view: dict[str, np.ndarray],
    coeffs: jax.Array,
    basis: jax.Array,
    *,
    scale: float,
    gains: dict[str, Any],
    damping: float,
    band_rows: int = 128,
    light: tuple[jax.Array, jax.Array] | None = None,
) -> jax.Array:
    """The refinement in the gather form (:mod:`sssjax.gather`): each object pixel's transport row
    ``(H, W, R', C)``, the prediction ``coeffs`` as its prior, gains then shapes solved per pixel
    from the view's light captures (``gains``: :func:`gain_options`' frames, demosaic, gain
    damping and shapes; the captures are compared inside the object mask, the only pixels
    solved), the frames on their patterns' span (:func:`gain_captures`).
    ``damping``: the shapes' (config ``relight.local_damping``). Solved band by band of
    ``band_rows`` rows (:func:`sssjax.gather.refine_banded`: the per-pixel normal equations of a
    full-resolution view never exist at once; 128 rows were the fastest of 64, 128 and 256 at the
    paper's scale, docs/measurements.md). Relight with :func:`gather_relighter`. ``light``:
    the view's :func:`gain_captures` of these options where they were read already."""
    captures, w = light or gain_captures(session, view, scale=scale, frames=gains["frames"], demosaic=gains["demosaic"])
    w, captures = np.asarray(w), np.asarray(captures)
    rows = gather.refine_banded(
        np.asarray(coeffs), basis, np.asarray(view["mask"]), lambda lo, hi: (w[:, lo:hi], captures[:, lo:hi]),
        band_rows=min(band_rows, len(view["mask"])), gain_damping=gains["gain_damping"], shape_damping=damping,
        shapes=gains["shapes"],
    )  # fmt: skip
    return jnp.asarray(rows)


def gather_relighter(
    rows: jax.Array,
    basis: jax.Array,
    view: dict[str, np.ndarray],
    *,
    scale: float,
    chunk: int = 8,
    band_rows: int = 128,
) -> Callable[[np.ndarray], np.ndarray]:
    """:func:`lowrank_relighter` of gather kernels (:func:`local_rows`): ``relight_fn(patterns
    (P, Hp, Wp, 3)) -> (P, H, W, 3)`` camera units, by :func:`sssjax.gather.relight_rows`,
    ``chunk`` patterns per call (one compiled shape). A view of more than ``band_rows`` rows is
    relit band by band (:func:`sssjax.gather.relight_banded`, equal to the whole view's to float
    rounding), so a full-resolution view's features of a pattern never exist at once, as the
    refinement's (:func:`local_rows`)."""
    corr = np.asarray(view["correspondence"], np.float32)
    mask = np.asarray(view["mask"], bool)
    extent = view_extent(view)
    if len(mask) <= band_rows:
        whole = (jnp.asarray(corr), jnp.asarray(mask))
        return _chunked(lambda part: gather.relight_rows(rows, basis, *whole, part, extent), chunk=chunk, scale=scale)
    host_rows = np.asarray(rows)
    ext = None if extent is None else np.asarray(extent)

    def banded(part):
        return gather.relight_banded(host_rows, basis, corr, mask, part, band_rows=band_rows, extent=ext)

    return _chunked(banded, chunk=chunk, scale=scale)


def view_inputs(session: Session, decode_cfg: DecodeConfig = DecodeConfig()) -> dict[str, Any]:
    """What relighting needs of a view: HF input image, measured light, correspondence, mask,
    the black frame; ``extent`` (each camera pixel's side in projector px,
    :func:`sssjax.splat.pixel_extent`) where the session's projector has box pixels
    (``session.json``: ``projector.pixels = "box"``), else None."""

    dec = decode_session(session, decode_cfg)
    hf = session.high_frequency_frames()
    black = session.black_frame()
    black = np.zeros_like(hf[0]) if black is None else black
    return {
        "inputs": fp_extract.hf_input_image(hf),
        "light": fp_extract.measured_light(hf, black),
        "correspondence": dec.correspondence,
        "mask": dec.object_mask,
        "black": black,
        "direct": dec.direct,
        "global": dec.global_,
        "extent": session_extent(session, dec),
    }


def relight_view(
    predict_model: Callable,
    view: dict[str, np.ndarray],
    patterns: np.ndarray,
    *,
    k: int,
    target_scale: float,
    band_rows: int = 16,
    batch: int = 512,
) -> np.ndarray:
    """Relit images ``(P, H, W, 3)`` in camera units (before colour correction)."""
    out = relight_streamed(
        predict_model,
        **model_inputs(view, target_scale),
        correspondence=view["correspondence"],
        patterns=patterns,
        k=k,
        band_rows=band_rows,
        batch=batch,
        extent=view_extent(view),
    )
    return out / target_scale


def fit_session_color(
    session: Session, view: dict[str, np.ndarray], relight_fn: Callable[[np.ndarray], np.ndarray]
) -> np.ndarray:
    """The 3x3 colour matrix from the session's calibration captures (R/G/B and W if present)."""
    calib = session.select("calib")
    if not calib:
        raise SessionError(f"{session.root}: no calibration (R/G/B) captures to fit the colour matrix on")
    pats = np.stack([session.projected_pattern(r) for r in calib])
    relit = relight_fn(pats)
    captured = np.stack([session.read(r) - view["black"] for r in calib])
    m = view["mask"]
    return color.fit_color_matrix(relit[:, m].reshape(-1, 3), captured[:, m].reshape(-1, 3))


def _check_writable(folder: Path, what: str) -> None:
    """Make ``folder`` and prove it takes a file, before any long computation."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".sssjax-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"{folder}: {what} cannot be written ({e.strerror or e})") from e


def compare_figure(path: Path, target: np.ndarray, output: np.ndarray, mask: np.ndarray, title: str) -> None:
    """Target / output / |error| side by side (PNG)."""
    scale = float(np.percentile(target[mask], 99.5)) if mask.any() else 1.0
    err = np.abs(output - target).mean(-1) * mask
    with images.figure_file(path, dpi=110, figsize=(10, 3.6)) as fig:
        ax = fig.subplots(1, 3)
        for a, img, t in ((ax[0], target, "captured"), (ax[1], output, "relit")):
            a.imshow(images.to_uint8_preview(img, scale=scale))
            a.set_title(t)
        im = ax[2].imshow(err, cmap="magma", vmin=0, vmax=max(float(err.max()), 1e-6))
        ax[2].set_title("|error|")
        fig.colorbar(im, ax=ax[2], fraction=0.046)
        for a in ax:
            a.axis("off")
        fig.suptitle(title)
        # A fixed layout: tight_layout measured every text box, half of each figure's time.
        fig.subplots_adjust(left=0.01, right=0.95, bottom=0.03, top=0.84, wspace=0.06)


def refined_predictor(
    session: Session,
    view: dict[str, np.ndarray],
    fn: Callable,
    *,
    k: int,
    scale: float,
    batch: int,
    smoothness: float = 0.0,
    frames: str = "hf",
    residual: str = "object",
    demosaic: str = "",
    gain_damping: float = 0.01,
) -> Callable:
    """``fn`` with per-pixel energy gains solved so its footprints reproduce the view's own white
    frame and HF PSP frames (:func:`sssjax.inference.energy_gains`; captures every view has), the
    frames taken to the projector's colour basis with the cross-talk estimated from the R/G/B
    captures (:func:`sssjax.dotfit.crosstalk_estimate`): what a predictor without a basis gets
    (refining the shapes needs a coefficient map, :func:`refined_coefficients`; the keywords are
    :func:`gain_only_options`)."""

    mask = view["mask"]
    captures, w = gain_captures(session, view, scale=scale, frames=frames, demosaic=demosaic)
    fp = predict_footprints(fn, **model_inputs(view, scale), k=k, batch=batch)
    m = jnp.asarray(mask)
    gains = np.asarray(
        energy_gains(
            jnp.asarray(fp),
            w,
            captures,
            m,
            damping=gain_damping,
            smoothness=smoothness,
            where=residual_region(residual, m, key=GAIN_RESIDUAL_KEY),
        )
    )

    def predict(x_in, e_in, centres):
        out = np.asarray(fn(x_in, e_in, centres))
        ok = centres[:, 0] >= 0
        g = np.ones((len(centres), gains.shape[-1]), np.float32)
        g[ok] = gains[centres[ok, 0], centres[ok, 1]]
        return out * g[:, None, None, :]

    return predict


def relight_outputs(names: Sequence[str], captured: set[str]) -> list[str]:
    """The files ``run_relight`` writes into its output folder for patterns ``names`` (the
    comparison figure where the session captured the pattern)."""
    files = ["color_matrix.json", "relight.json"]
    for n in names:
        files += [f"{n}.exr", f"{n}.png"] + ([f"{n}_compare.png"] if n in captured else [])
    return files


def _own_files(out_dir: Path) -> list[str]:
    """The files an earlier relight into ``out_dir`` wrote (its ``relight.json`` lists them)."""
    try:
        listed = json.loads((out_dir / "relight.json").read_text()).get("files", [])
    except (OSError, ValueError, AttributeError):
        return []
    return [str(f) for f in listed] if isinstance(listed, list) else []


def refuse_foreign_files(out_dir: Path, files: Sequence[str]) -> None:
    """An error naming the first of ``files`` that exists in ``out_dir`` but was not written by an
    earlier relight there: relighting never overwrites a file it did not write itself."""
    own = set(_own_files(out_dir))
    for f in files:
        if (out_dir / f).exists() and f not in own:
            raise ValueError(
                f"--out {out_dir}: {out_dir / f} exists and was not written by sssjax relight; "
                "choose an empty folder (or one an earlier relight wrote)"
            )


def run_relight(
    run_dir: str,
    session_dir: str,
    pattern_files: Sequence[str],
    out: str,
    *,
    band_rows: int | None = None,
    batch: int | None = None,
    refine_energy: bool = True,
) -> dict[str, Any]:
    """The relight verb. ``refine_energy``: scale each pixel's predicted footprint so the view's
    own white and HF PSP captures are reproduced (:func:`refined_predictor`)."""
    refuse_output_in_session(out, "--out")
    names = _pattern_names(pattern_files, out)
    # Every input is checked before the run's checkpoint is restored and the view decoded.
    config, meta = load_run_meta(run_dir)
    session = Session(session_dir, pipeline=RawPipeline.from_meta(meta, f"{config.data.dataset}/dataset.json"))
    pats = np.stack([read_pattern(p, session.projector_shape) for p in pattern_files])
    k, scale = int(meta["k"]), float(meta["target_scale"])
    band_rows = band_rows or int(config.relight.band_rows)
    batch = batch or int(config.relight.batch)
    h = int(session.meta["camera"]["height"])
    if not 1 <= band_rows <= h:
        raise ValueError(f"--band-rows {band_rows}: expected 1 to the camera's {h} rows")
    if not 1 <= batch <= 1 << 16:
        raise ValueError(f"batch {batch}: expected 1 to 65536 tiles")
    out_dir = Path(out)
    written = relight_outputs(names, {Path(r["pattern"]).stem for r in session.select("relight")})
    refuse_foreign_files(out_dir, written)
    _check_writable(out_dir, "the output folder (--out)")
    params, predictor, step = restore_run(run_dir, config, meta)
    color_dir = Path(run_dir) / "color"
    try:
        _check_writable(color_dir, "the run's colour-matrix cache")
    except ValueError as e:
        print(f"sssjax relight: {e}; the colour matrix is written to {out_dir} only", file=sys.stderr)
        color_dir = None
    view = view_inputs(session)
    kw = dict(k=k, scale=scale, band_rows=band_rows, batch=batch, refine_energy=refine_energy)
    relight_fn, refinement = _view_relighter(config, predictor, params, session, view, **kw)
    x = fit_session_color(session, view, relight_fn)
    relit = color.apply_color_matrix(relight_fn(pats), x)
    (out_dir / "color_matrix.json").write_text(json.dumps({"X": x.tolist(), "session": str(session_dir)}, indent=2))
    if color_dir is not None:
        (color_dir / f"{session.root.name}.json").write_text(json.dumps({"X": x.tolist()}, indent=2))
    report: dict[str, Any] = {
        "run": str(run_dir),
        "step": step,
        "session": str(session_dir),
        "refinement": refinement,
        "patterns": _write_relit(out_dir, names, relit, session, view),
        "files": sorted(set(written) | set(_own_files(out_dir))),
    }
    (out_dir / "relight.json").write_text(json.dumps(report, indent=2) + "\n")
    parts = [f"{n} {m['psnr']:.2f} dB" for n, m in report["patterns"].items()]
    how = {"image": "image-wide refinement", "local": "local refinement", "gains": "energy gains"}
    scores = f" (vs captures: {', '.join(parts)})" if parts else ""
    print(f"relit {len(names)} patterns ({how.get(refinement, 'unrefined')}) -> {out_dir}{scores}")
    return report


def _pattern_names(pattern_files: Sequence[str], out: str) -> list[str]:
    """The relit images' names (the patterns' file stems); two patterns of one name are refused
    (their images would overwrite each other in ``out``)."""
    names = [Path(p).stem for p in pattern_files]
    seen: dict[str, str] = {}
    for p, n in zip(pattern_files, names):
        if n in seen:
            raise ValueError(
                f"patterns {seen[n]} and {p} have the same name {n!r}: their relit images "
                f"would overwrite each other in {out}; rename one"
            )
        seen[n] = str(p)
    return names


def _view_relighter(
    config,
    predictor: Predictor,
    params,
    session: Session,
    view: dict[str, np.ndarray],
    *,
    k: int,
    scale: float,
    band_rows: int,
    batch: int,
    refine_energy: bool,
) -> tuple[Callable[[np.ndarray], np.ndarray], str]:
    """The run's relighter of one view, patterns ``(P, Hp, Wp, 3)`` -> images ``(P, H, W, 3)``,
    and the refinement it used (``"image"``, ``"local"``, ``"gains"`` or ``"none"``): the
    predictor's coefficient map (refined from the view's captures with ``refine_energy``,
    image-wide or per pixel in the gather form by config ``relight.refinement``,
    :func:`choose_refinement`) relit by FFT convolutions; a predictor without a basis has its
    energy gains refined and its footprints splatted band by band instead."""
    gains = gain_options(config)
    coeffs = predictor.coefficients(params, view, scale=scale, batch=batch)
    if coeffs is not None:  # a coefficient map, then FFT convolutions (sssjax.lowrank)
        basis = jnp.asarray(predictor.basis)
        local = local_options(config)
        choice = choose_refinement(local, view["mask"]) if refine_energy else "none"
        if choice == "local":
            rows = local_rows(session, view, coeffs, basis, scale=scale, gains=gains, damping=local["local_damping"])
            return gather_relighter(rows, basis, view, scale=scale), choice
        if choice == "image":  # one view: its solves split over every local device
            coeffs = refined_coefficients(session, view, coeffs, basis, scale=scale, mesh=frame_mesh(), **gains)
        return lowrank_relighter(coeffs, basis, view, scale=scale), choice  # it holds its planar copy of the map
    model_fn = predictor.pixel_fn(params, view, scale=scale)
    if refine_energy:
        model_fn = refined_predictor(session, view, model_fn, k=k, scale=scale, batch=batch, **gain_only_options(gains))

    def relight_fn(pats):
        return relight_view(model_fn, view, pats, k=k, target_scale=scale, band_rows=band_rows, batch=batch)

    return relight_fn, "gains" if refine_energy else "none"


def _write_relit(
    out_dir: Path, names: list[str], relit: np.ndarray, session: Session, view: dict[str, np.ndarray]
) -> dict[str, dict]:
    """Each relit image as EXR and PNG preview; where the session captured the same pattern, its
    metrics against that capture and a comparison figure. Returns ``{name: metrics}``."""
    captures = {Path(r["pattern"]).stem: r for r in session.select("relight")}
    scores: dict[str, dict] = {}
    for name, img in zip(names, relit):
        images.write_image(out_dir / f"{name}.exr", img)
        images.write_image(out_dir / f"{name}.png", images.to_uint8_preview(img))
        if name in captures:
            target = session.read(captures[name]) - view["black"]
            m = metrics.relit_image_metrics(img, target, view["mask"])
            scores[name] = m
            compare_figure(
                out_dir / f"{name}_compare.png",
                target,
                img,
                view["mask"],
                f"{name}: PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.3f}",
            )
    return scores
