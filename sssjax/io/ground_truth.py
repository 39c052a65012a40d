"""The virtual rig's ground truth of a session (``SESSION/gt/``, written by ``hw.simulate``).

What is there is listed in ``hw/simulate.py``'s docstring. Readers here so that the library
(evaluation against the noiseless truth) and the rig share one reader; ``sssjax`` never imports
``hw``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from sssjax.io import images


def has_ground_truth(session_dir: str | Path) -> bool:
    """Whether a session folder holds the simulator's ``gt/`` (a virtual-rig session)."""
    return (Path(session_dir) / "gt" / "gt.json").is_file()


def read_ground_truth(session_dir: str | Path) -> dict[str, Any]:
    """Read a simulated session's ``gt/`` back (footprints memory-mapped).

    ``jacobian``, ``albedo`` and ``footprints`` are None where the renderer does not know them (a
    physically based render, ``hw/mitsuba_rig.py``, has no per-pixel footprints); ``relit`` is then
    empty."""
    gt = Path(session_dir) / "gt"
    if not (gt / "gt.json").is_file():
        raise FileNotFoundError(f"{gt / 'gt.json'}: missing; this session has no simulator ground truth")
    out: dict[str, Any] = {"info": json.loads((gt / "gt.json").read_text())}
    out["correspondence"] = images.read_image(gt / "correspondence.exr").astype(np.float32)
    out["mask"] = images.read_image(gt / "mask.png") > 127
    out["lit"] = images.read_image(gt / "lit.png") > 127
    for name in ("jacobian", "albedo"):
        path = gt / f"{name}.exr"
        out[name] = images.read_image(path).astype(np.float32) if path.is_file() else None
    path = gt / "footprints.npy"
    out["footprints"] = np.load(path, mmap_mode="r") if path.is_file() else None
    out["relit"] = {p.stem: images.read_image(p).astype(np.float32) for p in sorted((gt / "relit").glob("*.exr"))}
    out["expected"] = {p.stem: images.read_image(p).astype(np.float32) for p in sorted((gt / "expected").glob("*.exr"))}
    return out


def read_noiseless_frames(session_dir: str | Path) -> dict[str, np.ndarray] | None:
    """The noiseless expected captures ``{session file: (H, W, 3)}`` of a simulated session's PSP
    and dot frames (``gt/noiseless_frames.npy``, memory-mapped), or None where it was not written."""
    gt = Path(session_dir) / "gt"
    if not (gt / "noiseless_frames.json").is_file() or not (gt / "noiseless_frames.npy").is_file():
        return None
    files = json.loads((gt / "noiseless_frames.json").read_text())["files"]
    stack = np.load(gt / "noiseless_frames.npy", mmap_mode="r")
    if len(stack) != len(files):
        raise ValueError(f"{gt / 'noiseless_frames.npy'}: {len(stack)} frames, but its listing names {len(files)}")
    return dict(zip(files, stack))
