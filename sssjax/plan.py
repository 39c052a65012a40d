"""Acquisition plans: the ordered frame lines a capture session intends to take (pure).

A plan is a list of ``frames.jsonl`` records (docs/design.md, session format); every frame's
projected pattern follows from its record alone (:func:`sssjax.io.session.pattern_for_record`).
The runner in ``hw/`` shows and captures them in order and can resume from any point.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

from sssjax import patterns


def psp_records(
    projector_shape: tuple[int, int], *, p0: float = 4.0, steps: int = 3, kind: str = "heterodyne", ext: str = "png"
) -> list[dict[str, Any]]:
    """The PSP sequence (54 frames for the paper's rig and defaults)."""
    frames = patterns.psp_schedule(projector_shape, p0=p0, steps=steps, kind=kind)
    return [
        {
            "sequence": "psp",
            "file": f"psp/{i:04d}.{ext}",
            "direction": f.direction,
            "period": f.period,
            "step": f.step,
            "steps": f.steps,
        }
        for i, f in enumerate(frames)
    ]


def dot_records(
    spacing: int, *, shifts: Iterable[Sequence[int]] | None = None, ext: str = "png"
) -> list[dict[str, Any]]:
    """Dot-grid frames of spacing ``m``: all ``m * m`` shifts or a chosen subset."""
    shifts = patterns.dot_shifts(spacing) if shifts is None else [tuple(int(v) for v in s) for s in shifts]
    out = []
    for sy, sx in shifts:
        if not (0 <= sy < spacing and 0 <= sx < spacing):
            raise ValueError(f"dot shift {(sy, sx)} outside [0, {spacing})^2")
        out.append(
            {"sequence": "dots", "file": f"dots/{sy:03d}_{sx:03d}.{ext}", "spacing": int(spacing), "shift": [sy, sx]}
        )
    return out


def calib_records(*, ext: str = "png") -> list[dict[str, Any]]:
    """Full-field red, green, blue and white frames (colour calibration)."""
    return [
        {"sequence": "calib", "file": f"calib/{name}.{ext}", "color": list(color)}
        for name, color in patterns.CALIBRATION_COLORS.items()
    ]


def black_records(count: int = 2, *, ext: str = "png") -> list[dict[str, Any]]:
    """Frames with the projector black (ambient light + black level)."""
    return [{"sequence": "black", "file": f"black/{i:04d}.{ext}"} for i in range(count)]


def relight_records(names: Iterable[str], *, ext: str = "png") -> list[dict[str, Any]]:
    """Captures of relighting test patterns stored in the session as ``patterns/NAME.exr``."""
    return [{"sequence": "relight", "file": f"relight/{n}.{ext}", "pattern": f"patterns/{n}.exr"} for n in names]


def paper_plan(
    projector_shape: tuple[int, int],
    *,
    dot_spacing: int | None = 55,
    dot_shifts: Iterable[Sequence[int]] | None = None,
    relight: Iterable[str] = (),
    p0: float = 4.0,
    steps: int = 3,
    kind: str = "heterodyne",
    black: int = 32,
    ext: str = "png",
) -> list[dict[str, Any]]:
    """The paper's acquisition: black, calibration, PSP (54), dot grid (m x m), relight captures.

    ``black`` frames: 32 by default. Every dot frame has the mean black frame subtracted and every
    relit pixel sums about ``K^2 |det J|`` dot-frame pixels, so the black frame's noise adds up
    coherently; with 2 frames it cost ~3 dB of relit PSNR on the virtual rig (docs/fidelity.md).

    ``dot_spacing=None`` leaves the dots out (a view for inference only).
    """
    plan = black_records(black, ext=ext) + calib_records(ext=ext)
    plan += psp_records(projector_shape, p0=p0, steps=steps, kind=kind, ext=ext)
    if dot_spacing is not None:
        plan += dot_records(dot_spacing, shifts=dot_shifts, ext=ext)
    plan += relight_records(relight, ext=ext)
    return plan
