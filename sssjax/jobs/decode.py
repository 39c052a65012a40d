"""``sssjax decode``: a session's PSP frames -> correspondence, mask, direct and global maps.

Writes into ``OUT``::

    correspondence.exr   float32, channels x_p then y_p (projector px), NaN where invalid
    mask.png             uint8, 255 where the correspondence is valid
    object_mask.png      uint8, 255 on the object: valid and lit enough (sssjax.mask)
    direct.exr           float32 RGB, 2B of the high-frequency fringes (Nayar et al. 2006)
    global.exr           float32 RGB, 2(A - B)
    correspondence.png   preview: x_p in red, y_p in green (scaled to the projector), invalid black
    decode.json          summary: sizes, schedule, thresholds, valid fraction, raw pipeline

Every later stage (extract, relight, evaluate, adapt, the relit-image loss) needs the same decode
of a session; :func:`decode_session` keeps it in ``SESSION/decoded/KEY.npz``, keyed by the decode
config, the raw pipeline, ``session.json`` and every PSP and black frame's line, size and
modification time, so a session is decoded once and a changed frame or setting is decoded afresh. A session
folder that cannot be written is simply decoded each time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from sssjax import mask as masks, psp
from sssjax.io import images
from sssjax.io.outputs import claim_outputs, json_has
from sssjax.io.session import RawPipeline, Session, SessionError, refuse_output_in_session


@dataclasses.dataclass(frozen=True)
class DecodeConfig:
    """Thresholds of the decoder (camera values are in [0, 1] of the sensor range)."""

    min_modulation: float = 0.01
    saturation: float = 0.98
    order_tolerance: float = 0.3
    max_ratio: float = 8.0
    # None: the session's (``session.json``'s ``mask`` over the MaskConfig defaults, Session.mask_config)
    mask: masks.MaskConfig | None = None

    def __post_init__(self):
        # Checked where the thresholds are set, before any frame is read: a NaN threshold used
        # to decode nothing and be blamed on the projector's light.
        for name, flag, lo, hi in (
            ("min_modulation", "--min-modulation", 0.0, 1.0),
            ("saturation", "saturation", 0.0, 1.0),
            ("order_tolerance", "order_tolerance", 0.0, 0.5),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                raise ValueError(
                    f"{flag} {v!r}: expected a number from {lo:g} to {hi:g} (camera units of the sensor range)"
                )


@dataclasses.dataclass
class DecodeResult:
    correspondence: np.ndarray  # (H, W, 2)
    mask: np.ndarray  # (H, W) bool, valid correspondence
    object_mask: np.ndarray  # (H, W) bool, valid and on the object
    direct: np.ndarray  # (H, W, 3)
    global_: np.ndarray  # (H, W, 3)
    modulation: np.ndarray  # (H, W)
    order_error: np.ndarray  # (H, W) bool
    summary: dict[str, Any]


CACHE_VERSION = 1  # bump when the decoder's output changes for the same inputs


def cache_key(session: Session, config: DecodeConfig) -> str:
    """What a session's decode depends on, hashed (see the module docstring)."""
    h = hashlib.sha256()
    h.update(
        json.dumps(
            [CACHE_VERSION, dataclasses.asdict(config), session.pipeline.to_dict()], sort_keys=True, default=str
        ).encode()
    )
    h.update((session.root / "session.json").read_bytes())
    for rec in session.select("psp") + session.select("black"):  # the black frames shape the object mask
        st = (session.root / rec["file"]).stat()
        h.update(json.dumps([rec, st.st_size, st.st_mtime_ns], sort_keys=True).encode())
    return h.hexdigest()[:24]


_ARRAYS = ("correspondence", "mask", "object_mask", "direct", "global_", "modulation", "order_error")


def decode_session(session: Session, config: DecodeConfig = DecodeConfig(), *, cache: bool = True) -> DecodeResult:
    """Decode a session's PSP frames (luminance for the phase, per channel for direct/global), or
    read the decode kept in ``SESSION/decoded/`` for the same inputs (``cache``; module docstring)."""
    path = session.root / "decoded" / f"{cache_key(session, config)}.npz" if cache else None
    if path is not None and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                summary = dict(json.loads(str(z["summary"])), session=str(session.root))
                return DecodeResult(*(z[n] for n in _ARRAYS), summary)
        except (OSError, ValueError, KeyError):
            pass  # damaged: decode again and replace it
    result = _decode(session, config)
    if path is not None:
        try:
            path.parent.mkdir(exist_ok=True)
            tmp = path.with_name(f"{path.stem}.partial-{os.getpid()}.npz")
            np.savez(tmp, summary=json.dumps(result.summary), **{n: getattr(result, n) for n in _ARRAYS})
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only session: decode each time
    return result


def _decode(session: Session, config: DecodeConfig) -> DecodeResult:
    hp, wp = session.projector_shape
    stacks, levels, hf = {}, {}, []
    saturated = None
    for direction, extent in (("x", wp), ("y", hp)):
        periods, stack = session.psp_stack(direction)  # (P, N, H, W, 3)
        levels[direction] = psp.plan_unwrapping(
            periods,
            extent=extent,
            max_ratio=config.max_ratio,
            name=f"{session.root / 'frames.jsonl'}: PSP direction {direction}",
        )
        sat = np.any(stack >= config.saturation, axis=(0, 1, 4))
        saturated = sat if saturated is None else saturated | sat
        stacks[direction] = np.asarray(psp.luminance(jnp.asarray(stack)))
        hf.append(stack[levels[direction][-1].index])  # (N, H, W, 3) at p0
    dec = psp.decode_psp(
        stacks["x"],
        stacks["y"],
        levels_x=levels["x"],
        levels_y=levels["y"],
        projector_shape=(hp, wp),
        min_modulation=config.min_modulation,
        order_tolerance=config.order_tolerance,
        saturated=jnp.asarray(saturated),
    )
    direct, glob = zip(*(psp.direct_global_from_psp(jnp.asarray(f)) for f in hf))
    direct = np.asarray(0.5 * (direct[0] + direct[1]))
    glob = np.asarray(0.5 * (glob[0] + glob[1]))
    mask = np.asarray(dec.mask)
    black = session.black_frame()
    mask_cfg = config.mask if config.mask is not None else session.mask_config()
    obj = masks.object_mask(0.5 * (direct + glob), 0.5 * direct, black=black, valid=mask, config=mask_cfg)
    h, w = session.camera_shape
    summary = {
        "session": str(session.root),
        "camera": {"height": h, "width": w, "cfa": session.cfa},
        "projector": {"height": hp, "width": wp},
        "levels": {d: [dataclasses.asdict(lv) for lv in levels[d]] for d in levels},
        "config": dataclasses.asdict(dataclasses.replace(config, mask=mask_cfg)),
        "valid_fraction": float(mask.mean()),
        "object_fraction": float(obj.mean()),
        "order_errors": int(np.asarray(dec.order_error).sum()),
        "saturated": int(saturated.sum()),
    }
    if session.cfa is not None:
        summary["raw_pipeline"] = session.pipeline.to_dict()
    return DecodeResult(
        np.asarray(dec.correspondence),
        mask,
        obj,
        direct,
        glob,
        np.asarray(dec.modulation),
        np.asarray(dec.order_error),
        summary,
    )


def correspondence_preview(corr: np.ndarray, projector_shape: tuple[int, int]) -> np.ndarray:
    """uint8 RGB preview ``(H, W, 3)``: x_p / W_p in red, y_p / H_p in green, invalid black."""
    hp, wp = projector_shape
    rgb = np.zeros(corr.shape[:2] + (3,), np.float32)
    rgb[..., 0] = corr[..., 0] / max(wp - 1, 1)
    rgb[..., 1] = corr[..., 1] / max(hp - 1, 1)
    rgb = np.nan_to_num(np.clip(rgb, 0, 1), nan=0.0)
    return (rgb * 255 + 0.5).astype(np.uint8)


DECODE_FILES = (
    "correspondence.exr",
    "mask.png",
    "object_mask.png",
    "direct.exr",
    "global.exr",
    "correspondence.png",
    "direct.png",
    "global.png",
    "decode.json",
)


def claim_decode_outputs(out: str | os.PathLike, *, record: bool = True) -> Path:
    """Refuse an ``--out`` holding a file of :data:`DECODE_FILES` that no earlier decode wrote
    (:func:`sssjax.io.outputs.claim_outputs`); returns ``Path(out)``."""
    return claim_outputs(
        out,
        DECODE_FILES,
        verb="decode",
        legacy=lambda d: json_has(d / "decode.json", "camera", "valid_fraction"),
        record=record,
    )


def write_decode(result: DecodeResult, out: str | os.PathLike) -> Path:
    """Write a :class:`DecodeResult` into ``out`` (see the module docstring); refuses to overwrite
    files it did not write (:func:`claim_decode_outputs`)."""
    out = claim_decode_outputs(out)
    images.write_image(
        out / "correspondence.exr", result.correspondence.astype(np.float32), channel_names=("x_p", "y_p")
    )
    images.write_image(out / "mask.png", (result.mask * 255).astype(np.uint8))
    images.write_image(out / "object_mask.png", (result.object_mask * 255).astype(np.uint8))
    images.write_image(out / "direct.exr", result.direct.astype(np.float32))
    images.write_image(out / "global.exr", result.global_.astype(np.float32))
    proj = (result.summary["projector"]["height"], result.summary["projector"]["width"])
    images.write_image(out / "correspondence.png", correspondence_preview(result.correspondence, proj))
    images.write_image(out / "direct.png", images.to_uint8_preview(result.direct))
    images.write_image(out / "global.png", images.to_uint8_preview(result.global_))
    (out / "decode.json").write_text(json.dumps(result.summary, indent=2) + "\n")
    return out


def read_decode(out: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a decode folder back: correspondence ``(H, W, 2)``, mask, direct, global."""
    out = Path(out)
    for name in ("correspondence.exr", "mask.png", "object_mask.png", "direct.exr", "global.exr"):
        if not (out / name).is_file():
            raise SessionError(f"{out / name}: missing; run `sssjax decode SESSION --out {out}` first")
    return {
        "correspondence": images.read_image(out / "correspondence.exr").astype(np.float32),
        "mask": images.read_image(out / "mask.png") > 127,
        "object_mask": images.read_image(out / "object_mask.png") > 127,
        "direct": images.read_image(out / "direct.exr").astype(np.float32),
        "global": images.read_image(out / "global.exr").astype(np.float32),
    }


MIN_USABLE_FRACTION = 0.01  # under this a decode is refused: the capture, not the object, is wrong
WARN_FRACTION = 0.05


def decode_failure_reasons(session: Session, summary: dict[str, Any], config: DecodeConfig) -> list[str]:
    """Why few pixels decoded, from the decode summary and the HF frames: saturation, dark frames,
    fringe periods that disagree (order errors: frames out of order, or noise), no modulation."""
    n_px = summary["camera"]["height"] * summary["camera"]["width"]
    mean = float(np.mean(session.high_frequency_frames()))
    why = []
    if summary["saturated"] > 0.5 * n_px:
        why.append(f"{summary['saturated']} of {n_px} pixels are saturated (lower the exposure)")
    if mean < 0.01:
        why.append(
            f"the fringe frames are dark (mean {mean:.4f} of the sensor range; raise the exposure or check "
            "the projector)"
        )
    if summary["order_errors"] > 0.5 * n_px:
        why.append(
            f"the fringe periods disagree at {summary['order_errors']} of {n_px} pixels (frames out of order, "
            "a wrong period in frames.jsonl, or frames of noise)"
        )
    if not why:
        why.append(
            f"the fringes' modulation is below --min-modulation {config.min_modulation} almost everywhere "
            "(no projector light reaches the object, or the frames are noise)"
        )
    return why


def run_decode(
    session_dir: str, out: str, *, config: DecodeConfig = DecodeConfig(), pipeline: RawPipeline = RawPipeline()
) -> DecodeResult:
    """The decode verb: read, decode, write, print a one-line summary. A session where under 5 % of
    the pixels decode is a warning saying why (:func:`decode_failure_reasons`), and an error
    (nothing usable, nothing written) under 1 % or where the fringe periods disagree at most pixels."""
    session = Session(session_dir, pipeline=pipeline)
    refuse_output_in_session(out, "--out", allow="decoded")
    claim_decode_outputs(out, record=False)  # before the decode: a refused folder costs nothing
    result = decode_session(session, config)
    s = result.summary
    if s["valid_fraction"] < WARN_FRACTION:
        why = "; ".join(decode_failure_reasons(session, s, config))
        msg = f"{session_dir}: {100 * s['valid_fraction']:.1f}% of pixels decoded: {why}"
        n_px = s["camera"]["height"] * s["camera"]["width"]
        # Where the periods disagree almost everywhere the frames are not fringes, and the few
        # pixels that pass are chance agreements (pure noise decodes 1-3 % so).
        if s["valid_fraction"] < MIN_USABLE_FRACTION:
            raise ValueError(f"{msg}; under {100 * MIN_USABLE_FRACTION:.0f}% is not a usable decode, nothing written")
        if s["order_errors"] > 0.5 * n_px:
            raise ValueError(
                f"{msg}; with the periods disagreeing at most pixels it is not a usable decode, nothing written"
            )
        print(f"sssjax decode: warning: {msg}", file=sys.stderr)
    write_decode(result, out)
    print(
        f"decoded {session_dir}: camera {s['camera']['height']}x{s['camera']['width']}, projector "
        f"{s['projector']['height']}x{s['projector']['width']}, valid {100 * s['valid_fraction']:.1f}%, "
        f"object {100 * s['object_fraction']:.1f}%, "
        f"order errors {s['order_errors']}, saturated {s['saturated']} -> {out}"
    )
    return result
