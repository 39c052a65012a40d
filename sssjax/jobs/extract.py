"""``sssjax extract``: sessions with dot captures -> a footprint dataset (inputs, targets, ids).

Each session is decoded (:mod:`sssjax.jobs.decode`), its object mask and valid correspondence
select the pixels, and :func:`sssjax.footprints.extract_view` cuts the input tiles (six HF PSP
frames) and target tiles (dot frames minus the black frame, times |det J|). One global
``target_scale`` (:func:`sssjax.footprints.target_scale`) over all sessions puts the targets
near [0, 1]; it is stored in ``dataset.json``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from sssjax import footprints
from sssjax.io.dataset import write_dataset
from sssjax.io.session import RawPipeline, Session, SessionError
from sssjax.jobs.decode import DecodeConfig, decode_session


def view_name(session: Session) -> tuple[str, str]:
    """``(object, view)`` of a session: from its rig metadata, else its folder name."""
    rig = session.meta.get("rig", {})
    obj = rig.get("object") or session.root.name
    view = rig.get("view") or "default"
    return str(obj), str(view)


def extract_session(session: Session, *, k: int, decode: DecodeConfig = DecodeConfig()) -> dict[str, np.ndarray]:
    """Extract one session's tiles (unscaled); errors name the session if it has no dots."""
    dots = session.select("dots")
    if not dots:
        raise SessionError(f"{session.root}: no dot captures; extraction needs the dot grid (sequence 'dots')")
    spacings = {int(r["spacing"]) for r in dots}
    if len(spacings) != 1:
        raise SessionError(f"{session.root}: dot frames mix spacings {sorted(spacings)}")
    dec = decode_session(session, decode)
    black = session.black_frame()
    dot_frames = np.stack([session.read(r) for r in dots])
    shifts = np.array([r["shift"] for r in dots], np.int64)
    return footprints.extract_view(correspondence=dec.correspondence, valid=dec.object_mask,
                                   hf_frames=session.high_frequency_frames(), dot_frames=dot_frames,
                                   dot_shifts=shifts, spacing=spacings.pop(), k=k, black=black)


def run_extract(sessions: Sequence[str], out: str, *, k: int = 16, dtype: str = "float16",
                pipeline: RawPipeline = RawPipeline(), progress: bool = True) -> Path:
    """The extract verb: every session -> one dataset folder ``out``."""
    if not sessions:
        raise ValueError("extract needs at least one --session")
    parts, views = [], []
    for path in tqdm(sessions, desc="extract", unit="session", disable=not progress):
        s = Session(path, pipeline=pipeline)
        obj, view = view_name(s)
        part = extract_session(s, k=k)
        parts.append(part)
        views.append({"name": f"{obj}/{view}", "object": obj, "view": view, "session": str(path)})
    names = [v["name"] for v in views]
    if len(set(names)) != len(names):
        raise ValueError(f"two sessions have the same object/view name: {names}")
    scale = footprints.target_scale(np.concatenate([p["targets"] for p in parts]))
    extra = {"raw_pipeline": pipeline.to_dict()}
    write_dataset(out, parts, views, k=k, target_scale=scale, dtype=dtype, extra=extra)
    n = sum(len(p["coords"]) for p in parts)
    print(f"extracted {n} tiles (K={k}) from {len(parts)} sessions -> {out} (target_scale {scale:.4g})")
    return Path(out)
