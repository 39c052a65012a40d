"""Device protocols of the acquisition layer: what a projector and a camera must do.

Backends (virtual ones in :mod:`hw.virtual`, real ones in :mod:`hw.projector` and
:mod:`hw.camera`) implement these; :mod:`hw.runner` drives them.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import numpy as np


class CaptureError(RuntimeError):
    """A capture failed in a way worth retrying (timeout, dropped, stale or incomplete frame)."""


@dataclasses.dataclass
class Frame:
    """A captured frame: ``image`` is a uint16 ``(H, W)`` Bayer mosaic or ``(H, W, 3)`` RGB, in
    sensor units; ``metadata`` holds exposure, gain, frame id, timestamps, bit depth."""

    image: np.ndarray
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)


@runtime_checkable
class Projector(Protocol):
    """Shows linear projector images ``(Hp, Wp, 3)`` in [0, 1] (the backend applies its LUT)."""

    shape: tuple[int, int]

    def show(self, linear: np.ndarray) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class Camera(Protocol):
    """Captures one frame of what is shown now. ``index`` is the frame's position in the plan:
    real backends log it, the virtual one derives its noise from it (so a resumed session equals
    an uninterrupted one)."""

    def capture(self, *, index: int) -> Frame: ...

    def close(self) -> None: ...
