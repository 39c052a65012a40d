"""The resumable acquisition runner: show each planned frame, capture it, write it crash-safely.

``acquire`` writes ``plan.jsonl`` once, stores the relight pattern images the plan refers to, and
then, for every planned frame whose line and file are not already in the session, shows its
pattern (:func:`sssjax.io.session.pattern_for_record`), waits for the projector to settle,
captures, checks the frame and writes it through :class:`sssjax.io.session.SessionWriter`
(atomic image write, then an fsynced line). A capture that raises :class:`CaptureError` is
retried up to ``retries`` times; after that, or on any other exception, the run stops with
:class:`AcquisitionAborted` and the session stays resumable: rerunning the same command
continues where it stopped without recapturing finished frames.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from hw.devices import Camera, CaptureError, Frame, Projector
from sssjax.io import images
from sssjax.io.session import SessionWriter, pattern_for_record, temp_path


class AcquisitionAborted(RuntimeError):
    """The acquisition stopped; the session is consistent and can be resumed."""


@dataclasses.dataclass
class Rig:
    """A projector and a camera, with the time to wait after each pattern change."""

    projector: Projector
    camera: Camera
    settle_s: float = 0.0

    def close(self) -> None:
        self.camera.close()
        self.projector.close()


def check_frame(frame: Frame, camera_meta: Mapping[str, Any], where: str) -> None:
    """A frame must have the session's camera shape (mosaic if ``cfa`` set) and integer type."""
    h, w = int(camera_meta["height"]), int(camera_meta["width"])
    want = (h, w) if camera_meta.get("cfa") else (h, w, 3)
    if frame.image.shape != want:
        raise CaptureError(f"{where}: camera returned shape {frame.image.shape}, expected {want}")
    if frame.image.dtype != np.uint16:
        raise CaptureError(f"{where}: camera returned {frame.image.dtype}, expected uint16 sensor units")


def write_patterns(
    writer: SessionWriter, plan: Sequence[Mapping[str, Any]], pattern_images: Mapping[str, np.ndarray]
) -> None:
    """Store the relight pattern files the plan names (``patterns/NAME.exr``), atomically."""
    for rec in plan:
        rel = rec.get("pattern")
        if rec.get("sequence") != "relight" or rel is None:
            continue
        path = writer.root / rel
        if path.is_file():
            continue
        name = Path(rel).stem
        if name not in pattern_images:
            raise AcquisitionAborted(f"plan frame {rec['file']} needs pattern {rel!r}, which was not given")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_path(writer.root, path)
        images.write_image(tmp, np.asarray(pattern_images[name], np.float32))
        tmp.replace(path)


def acquire(
    rig: Rig,
    plan: Sequence[Mapping[str, Any]],
    writer: SessionWriter,
    *,
    pattern_images: Mapping[str, np.ndarray] | None = None,
    retries: int = 2,
    progress: bool = True,
) -> int:
    """Capture every planned frame not yet in the session. Returns the number captured now."""
    from tqdm import tqdm

    writer.write_plan(plan)
    write_patterns(writer, plan, pattern_images or {})
    todo = [(i, rec) for i, rec in enumerate(plan) if not writer.has(rec["file"])]
    projector_shape = (int(writer.meta["projector"]["height"]), int(writer.meta["projector"]["width"]))
    bar = tqdm(
        todo,
        desc=f"acquire {writer.root.name}",
        unit="frame",
        disable=not progress,
        initial=len(plan) - len(todo),
        total=len(plan),
    )
    captured = 0
    for index, rec in bar:
        pattern = pattern_for_record(rec, projector_shape, root=writer.root)
        for attempt in range(retries + 1):
            try:
                rig.projector.show(pattern)
                if rig.settle_s:
                    time.sleep(rig.settle_s)
                frame = rig.camera.capture(index=index)
                check_frame(frame, writer.meta["camera"], f"{writer.root / rec['file']}")
                break
            except CaptureError as e:
                if attempt == retries:
                    raise AcquisitionAborted(
                        f"frame {rec['file']} failed {retries + 1} times ({e}); {captured} frames captured "
                        f"this run, the session in {writer.root} is resumable"
                    ) from e
            except Exception as e:
                raise AcquisitionAborted(
                    f"frame {rec['file']}: {type(e).__name__}: {e}; the session in {writer.root} is resumable"
                ) from e
        writer.write_frame(rec, frame.image)
        captured += 1
    return captured
