"""Sessions as relit-image loss views (the impure half of :mod:`sssjax.relit_loss`): read and
decode a session's captures under known patterns into a :class:`sssjax.relit_loss.RelitView`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import jax.numpy as jnp
import numpy as np

from sssjax.tiles import hf_input_image, measured_light
from sssjax.io.session import Session
from sssjax.jobs.decode import decode_session
from sssjax.relit_loss import SEQUENCES, RelitView
from sssjax.splat import sample_projector


def _session(session_dir):
    return session_dir if isinstance(session_dir, Session) else Session(session_dir)


def _hf_records(session) -> list[dict[str, Any]]:
    """The HF PSP frame lines in :meth:`Session.high_frequency_frames` order (x then y steps at p0)."""
    return session.high_frequency_records()


def relit_records(
    session_dir: str | os.PathLike | Any,
    *,
    sequences: Sequence[str] = ("psp_hf", "relight"),
    exclude: Sequence[str] = (),
) -> list[tuple[str, dict[str, Any]]]:
    """``(name, frame line)`` of the patterns :func:`load_relit_view` loads, in its order.

    Names: ``psp_x_p4_s0`` (direction, period, step) for the HF PSP frames, the pattern file's
    stem for relight captures (``gradient``), ``calib_red`` for calibration frames, ``dots_3_7``
    (shift) for dot frames: with ``"dots"`` the loss splats the dot patterns and compares with
    the dot frames, so a model trains on the captures alone (docs/fidelity.md).
    ``exclude`` names relight patterns to leave out (held out for evaluation).

    Raises ValueError (naming the session) for an unknown sequence, relight captures asked for
    in a session that has none, an excluded name that is not a relight pattern, or nothing left.
    """
    session = _session(session_dir)
    bad = [s for s in sequences if s not in SEQUENCES]
    if bad:
        raise ValueError(f"sequences: unknown {bad}; choose from {SEQUENCES}")
    if not sequences:
        raise ValueError("sequences: expected at least one of " + str(SEQUENCES))
    relight = [(Path(r["pattern"]).stem, r) for r in session.select("relight")]
    names = {n for n, _ in relight}
    unknown = [n for n in exclude if n not in names]
    if unknown:
        raise ValueError(
            f"{session.root}: exclude names {unknown}, which are not relight patterns of this "
            f"session (it has {sorted(names)})"
        )
    out: list[tuple[str, dict[str, Any]]] = []
    for seq in sequences:
        if seq == "psp_hf":
            out += [
                (f"psp_{r['direction']}_p{float(r['period']):g}_s{int(r['step'])}", r) for r in _hf_records(session)
            ]
        elif seq == "relight":
            if not relight:
                raise ValueError(
                    f"{session.root}: no relight captures (sequence 'relight'), but the relit-image "
                    "loss was asked for them; capture relight patterns or use sequences=('psp_hf',)"
                )
            out += [(n, r) for n, r in relight if n not in exclude]
        elif seq == "dots":
            dots = session.select("dots")
            if not dots:
                raise ValueError(f"{session.root}: no dot captures (sequence 'dots') to load")
            out += [(f"dots_{int(r['shift'][0])}_{int(r['shift'][1])}", r) for r in dots]
        else:
            calib = session.select("calib")
            if not calib:
                raise ValueError(f"{session.root}: no calibration captures (sequence 'calib') to load")
            out += [(f"calib_{Path(r['file']).stem}", r) for r in calib]
    if not out:
        raise ValueError(
            f"{session.root}: no patterns left to load from {tuple(sequences)} after exclude={tuple(exclude)}"
        )
    return out


def load_relit_view(
    session_dir: str | os.PathLike | Any,
    *,
    target_scale: float,
    sequences: Sequence[str] = ("psp_hf", "relight"),
    exclude: Sequence[str] = (),
    decoded: Any = None,
) -> RelitView:
    """Read and decode a session into a :class:`RelitView` (impure: reads files).

    Args:
      session_dir: a session folder (or an open :class:`sssjax.io.session.Session`).
      target_scale: the dataset's ``target_scale`` (``dataset.json``): captures and energy are
        multiplied by it so they are in the model's units.
      sequences: any of ``"psp_hf"`` (the six HF PSP frames, relit images of fringe patterns),
        ``"relight"`` (relight captures), ``"calib"`` (flat R/G/B/W frames), ``"dots"`` (the dot
        grid frames), in the order given.
      exclude: relight pattern names held out (see :func:`relit_records`).
      decoded: an existing :func:`sssjax.jobs.decode.decode_session` result (else decoded here).

    The mean black frame is subtracted from every capture (ambient); a session without black
    frames is taken as ambient-free.
    """
    if not (np.isfinite(target_scale) and target_scale > 0):
        raise ValueError(f"target_scale: expected a positive number (dataset.json target_scale), got {target_scale}")
    session = _session(session_dir)
    records = relit_records(session, sequences=sequences, exclude=exclude)
    dec = decoded if decoded is not None else decode_session(session)
    h, w = session.camera_shape
    black = session.black_frame()
    black = np.zeros((h, w, 3), np.float32) if black is None else black
    hf = session.high_frequency_frames()
    scale = np.float32(target_scale)
    energy = measured_light(hf, black) * scale
    pats = np.stack([session.projected_pattern(r) for _, r in records]).astype(np.float32)
    weights = sample_projector(jnp.asarray(pats), jnp.asarray(dec.correspondence, jnp.float32))
    captured = np.stack([session.read(r) - black for _, r in records]) * scale
    return RelitView(
        inputs=jnp.asarray(hf_input_image(hf), jnp.float32),
        energy=jnp.asarray(energy, jnp.float32),
        mask=jnp.asarray(np.asarray(dec.object_mask, bool)),
        weights=jnp.asarray(weights, jnp.float32),
        captured=jnp.asarray(captured, jnp.float32),
    )
