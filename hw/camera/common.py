"""What every camera backend shares: pixel formats, frame unpacking, the frame checks of
:class:`CheckedCamera`, GenICam node helpers."""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import numpy as np

from hw.devices import CaptureError, Frame


BAYER_CFA = {"BayerRG": "RGGB", "BayerGR": "GRBG", "BayerGB": "GBRG", "BayerBG": "BGGR"}


class CameraConfigError(ValueError):
    """A camera cannot be set up as asked (missing feature, value out of range, no device)."""


@dataclasses.dataclass(frozen=True)
class PixelFormatInfo:
    """What a GenICam (PFNC) pixel format holds: ``cfa`` for Bayer mosaics, ``channels``
    (1, 3 or 4 with alpha), ``order`` of colour channels, ``bit_depth`` of the values and whether
    the transport packs them."""

    name: str
    cfa: str | None
    channels: int
    order: str
    bit_depth: int
    packed: bool

    @property
    def white_level(self) -> int:
        return 2**self.bit_depth - 1


_PF_RE = re.compile(
    r"^(?P<kind>BayerRG|BayerGR|BayerGB|BayerBG|Mono|RGBa|BGRa|RGB|BGR)"
    r"(?P<bits>8|10|12|14|16)(?P<packed>p|Packed)?$"
)


def pixel_format_info(name: str) -> PixelFormatInfo:
    """Parse a PFNC pixel format name (``BayerRG12p``, ``BayerGB16``, ``RGB8``, ``Mono12``...)."""
    m = _PF_RE.match(str(name))
    if not m:
        raise ValueError(
            f"pixel format {name!r} is not supported: use a Bayer format (BayerRG8/12/12p/16, "
            "BayerGR..., BayerGB..., BayerBG...), RGB8/BGR8/RGBa8/BGRa8, or Mono for checks"
        )
    kind, bits, packed = m.group("kind"), int(m.group("bits")), bool(m.group("packed"))
    if kind in BAYER_CFA:
        return PixelFormatInfo(name, BAYER_CFA[kind], 1, "bayer", bits, packed)
    if kind == "Mono":
        return PixelFormatInfo(name, None, 1, "mono", bits, packed)
    return PixelFormatInfo(name, None, 4 if kind.endswith("a") else 3, kind, bits, packed)


def image_from_data(data: np.ndarray, *, width: int, height: int, fmt: PixelFormatInfo) -> np.ndarray:
    """Unpacked pixel values (1-D, as harvesters delivers them) -> uint16 ``(H, W)`` mosaic or
    ``(H, W, 3)`` RGB (alpha dropped, BGR reversed). Too few values is an incomplete frame
    (:class:`CaptureError`)."""
    data = np.asarray(data).reshape(-1)
    n = height * width * fmt.channels
    if data.size < n:
        raise CaptureError(f"incomplete frame: {data.size} values, expected {height}x{width}x{fmt.channels} = {n}")
    img = data[:n].reshape((height, width) if fmt.channels == 1 else (height, width, fmt.channels))
    if fmt.channels == 4:
        img = img[..., :3]
    if fmt.order.startswith("BGR"):
        img = img[..., ::-1]
    return np.ascontiguousarray(img, dtype=np.uint16)


# -- checks ---------------------------------------------------------------------------------


class CheckedCamera:
    """Wraps a camera and turns anomalies into :class:`CaptureError` (which the runner retries).

    - stale: ``frame_id`` equal to (or, barring a counter wrap, below) the previous frame's: an
      old buffer was delivered again;
    - dropped: ``frame_id`` above ``previous + 1 + discarded`` (the device sent frames that never
      arrived; a frame now may belong to an earlier trigger). With ``discarded`` None (free-running
      cameras) only strict increase is checked;
    - incomplete: metadata ``incomplete`` true, wrong dtype, or a shape other than ``shape`` (the
      first good frame's shape when not given).

    After a dropped frame the new id becomes the reference, so a retry can succeed. ``stats``
    counts each kind.
    """

    WRAPS = (2**16, 2**32, 2**64)  # GigE Vision 1.x block ids are 16 bit, GEV 2 / U3V 64 bit

    def __init__(self, camera: Any, *, shape: tuple[int, ...] | None = None, check_ids: bool = True):
        self.camera = camera
        self.shape = None if shape is None else tuple(shape)
        self.check_ids = check_ids
        self.last_id: int | None = None
        self.stats = {"ok": 0, "stale": 0, "dropped": 0, "incomplete": 0}

    def __getattr__(self, name: str) -> Any:  # cfa, shape, set_exposure, settings... of the camera
        if name == "camera":
            raise AttributeError(name)
        return getattr(self.camera, name)

    def _wrapped(self, prev: int, new: int) -> bool:
        return any(prev >= m - 16 and new < 16 for m in self.WRAPS)

    def check(self, frame: Frame, *, index: int) -> None:
        """Raise :class:`CaptureError` if ``frame`` is stale, follows a drop, or is incomplete."""
        meta = frame.metadata
        where = f"frame {index}"
        dropped = None
        if self.check_ids:
            if "frame_id" not in meta:
                raise RuntimeError(f"{where}: camera backend {type(self.camera).__name__} reports no frame_id")
            fid, prev = int(meta["frame_id"]), self.last_id
            if prev is not None and not self._wrapped(prev, fid):
                if fid <= prev:
                    self.stats["stale"] += 1
                    raise CaptureError(f"{where}: stale frame (frame id {fid} after {prev}: an old buffer again)")
                discarded = meta.get("discarded", 0)
                if discarded is not None and fid > prev + 1 + int(discarded):
                    dropped = (
                        f"{where}: {fid - prev - 1 - int(discarded)} dropped frame(s) (frame id {fid} after "
                        f"{prev}, {discarded} discarded): the frame may belong to an earlier trigger"
                    )
            # Even a frame refused below used up its id: the next one is judged against it.
            self.last_id = fid
        incomplete = None
        img = frame.image
        if meta.get("incomplete"):
            incomplete = f"camera flagged the frame incomplete ({meta.get('incomplete_reason', 'no reason given')})"
        elif not isinstance(img, np.ndarray) or img.dtype != np.uint16:
            incomplete = f"expected a uint16 image, got {getattr(img, 'dtype', type(img))}"
        elif self.shape is not None and img.shape != self.shape:
            incomplete = f"incomplete or wrong-size frame {img.shape}, expected {self.shape}"
        if dropped is not None:
            self.stats["dropped"] += 1
            raise CaptureError(dropped)
        if incomplete is not None:
            self.stats["incomplete"] += 1
            raise CaptureError(f"{where}: {incomplete}")
        if self.shape is None:
            self.shape = img.shape
        self.stats["ok"] += 1

    def capture(self, *, index: int) -> Frame:
        frame = self.camera.capture(index=index)
        self.check(frame, index=index)
        return frame

    def close(self) -> None:
        self.camera.close()


# -- GenICam through harvesters -------------------------------------------------------------


def _node(node_map: Any, name: str) -> Any:
    try:
        return getattr(node_map, name)
    except Exception:  # AttributeError, genicam LogicalErrorException
        return None


def _value(node_map: Any, name: str, default: Any = None) -> Any:
    node = _node(node_map, name)
    if node is None:
        return default
    try:
        return node.value
    except Exception:
        return default


def _symbolics(node: Any) -> tuple[str, ...] | None:
    try:
        return tuple(node.symbolics)
    except Exception:
        return None


def _is_timeout(e: BaseException) -> bool:
    return "timeout" in type(e).__name__.lower()


class _PixelFormatProperties:
    """Frame shape, CFA, bit depth and white level derived from ``self.format``
    (:class:`PixelFormatInfo`), ``self.height`` and ``self.width``: shared by the GenICam backends."""

    format: "PixelFormatInfo"
    height: int
    width: int

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.height, self.width) if self.format.channels == 1 else (self.height, self.width, 3)

    @property
    def cfa(self) -> str | None:
        return self.format.cfa

    @property
    def bit_depth(self) -> int:
        return self.format.bit_depth

    @property
    def white_level(self) -> int:
        return self.format.white_level


def _info(d: Any, key: str) -> Any:
    try:
        return getattr(d, key)
    except Exception:
        return None
