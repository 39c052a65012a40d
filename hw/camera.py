"""Camera backends: GenICam (harvesters), FLIR Spinnaker (PySpin), tethered raw files; frame checks.

Every backend implements :class:`hw.devices.Camera`: ``capture(index=...)`` returns a
:class:`~hw.devices.Frame` whose ``image`` is a uint16 ``(H, W)`` Bayer mosaic (or ``(H, W, 3)``
RGB) in sensor units and whose metadata carries a monotonically increasing ``frame_id`` (the
device's block id where there is one), ``discarded`` (frames fetched and thrown away, or
triggers that brought no frame, since the previous frame; None when unknown, as in
free-running mode), exposure, gain, bit depth and timestamps.
A failure worth retrying (timeout, dropped, stale or incomplete frame) is a
:class:`~hw.devices.CaptureError`; :class:`CheckedCamera` turns frame-id and shape anomalies
into such errors so that :func:`hw.runner.acquire` retries them.

- :class:`HarvestersCamera`: any GenICam camera through a GenTL producer (``.cti``; e.g. FLIR's
  Spinnaker GenTL producer for the Oryx 10GigE). It sets what the node map supports: PixelFormat
  (Bayer formats map to CFA names, :func:`pixel_format_info`), ExposureAuto off + ExposureTime,
  GainAuto off + Gain, GammaEnable off, TriggerMode On + TriggerSource Software. Packed formats
  (``BayerRG12p``, ``BayerRG12Packed``) are unpacked by harvesters (PFNC) into uint16.
- :class:`PySpinCamera`: the same through FLIR's PySpin, imported only when used. It needs an
  unpacked pixel format (``BayerRG8``/``BayerRG16``); use the harvesters backend for ``...12p``.
- :class:`TetheredRawCamera`: cameras that deliver raw files into a folder (gphoto2 tethering,
  vendor tools): runs a configured command per shot, waits for one new raw file, reads it with
  :func:`sssjax.io.images.read_raw`.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shlex
import subprocess
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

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


def gentl_producers(cti: Sequence[str | os.PathLike] | None = None) -> list[Path]:
    """The GenTL producer files to load: ``cti`` if given, else ``$SSSJAX_GENTL_CTI`` (files,
    ``os.pathsep``-separated), else every ``*.cti`` in the ``$GENICAM_GENTL64_PATH`` folders."""
    if cti:
        paths = [Path(c) for c in cti]
    elif os.environ.get("SSSJAX_GENTL_CTI"):
        paths = [Path(c) for c in os.environ["SSSJAX_GENTL_CTI"].split(os.pathsep) if c]
    else:
        paths = []
        for d in os.environ.get("GENICAM_GENTL64_PATH", "").split(os.pathsep):
            if d and Path(d).is_dir():
                paths += sorted(Path(d).glob("*.cti"))
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise CameraConfigError(f"GenTL producer file(s) not found: {missing}")
    if not paths:
        raise CameraConfigError(
            "no GenTL producer (.cti) given: set camera.cti in the rig file, $SSSJAX_GENTL_CTI, "
            "or $GENICAM_GENTL64_PATH (the camera vendor's SDK installs one)"
        )
    return paths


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


class HarvestersCamera(_PixelFormatProperties):
    """A GenICam camera driven through harvesters, stop-and-go: each :meth:`capture` drains
    stale buffers, fires the software trigger and fetches that one frame.

    Build it with :meth:`open` (by serial number or the first device). ``acquirer`` is a
    harvesters ``ImageAcquirer`` (or an object with the same attributes: ``remote_device.
    node_map``, ``start``, ``stop``, ``is_acquiring``, ``fetch``, ``try_fetch``, ``destroy``).
    ``trigger``: "software" (required), "free_run" (take the next frame after ``free_run_skip``
    whole frames, for cameras without a software trigger) or "auto" (software if the node map
    has it). ``exposure_us``, ``gain_db``, ``pixel_format`` None keep the camera's setting; a
    requested value the camera cannot take is a :class:`CameraConfigError`. ``settings`` records
    what was applied (read back) and ``unsupported`` the best-effort features the camera lacks.
    """

    backend = "harvesters"

    def __init__(
        self,
        acquirer: Any,
        *,
        harvester: Any = None,
        pixel_format: str | None = None,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        trigger: str = "auto",
        timeout_s: float = 5.0,
        free_run_skip: int = 1,
        device: Mapping[str, Any] | None = None,
    ):
        if trigger not in ("auto", "software", "free_run"):
            raise ValueError(f"trigger must be 'auto', 'software' or 'free_run', got {trigger!r}")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self._ia, self._harvester = acquirer, harvester
        self.timeout_s, self.free_run_skip = float(timeout_s), int(free_run_skip)
        self.device = dict(device or {})
        self.settings: dict[str, Any] = {}
        self.unsupported: list[str] = []
        self._count = 0
        self._unanswered = 0  # software triggers that timed out since the last frame
        self._last_id: int | None = None
        try:
            self._configure(pixel_format, exposure_us, gain_db, trigger)
            self._ia.start()
        except BaseException:
            self.close()
            raise

    # -- opening --------------------------------------------------------------------------
    @classmethod
    def open(
        cls, *, cti: Sequence[str | os.PathLike] | None = None, serial: str | None = None, **kwargs: Any
    ) -> "HarvestersCamera":
        """Load the GenTL producer(s) (:func:`gentl_producers`), find the camera by ``serial``
        (or take the first one) and set it up (keyword arguments as in the constructor)."""
        try:
            from harvesters.core import Harvester
        except ImportError as e:
            raise ImportError(
                "the harvesters camera needs harvesters: pip install -e '.[hw]' (or pip install harvesters)"
            ) from e
        h = Harvester()
        try:
            for p in gentl_producers(cti):
                h.add_file(str(p), check_existence=True)
            h.update()
            devices = list(h.device_info_list)
            if not devices:
                raise CameraConfigError(
                    "no GenICam camera found (is it connected, powered, on the right network "
                    "interface, and is the vendor's GenTL producer the right one?)"
                )
            listing = ", ".join(f"{_info(d, 'model')} serial {_info(d, 'serial_number')}" for d in devices)
            if serial is not None:
                hits = [i for i, d in enumerate(devices) if str(_info(d, "serial_number")) == str(serial)]
                if not hits:
                    raise CameraConfigError(f"no camera with serial number {serial!r}; found: {listing}")
                index = hits[0]
            else:
                index = 0
            d = devices[index]
            device = {k: _info(d, k) for k in ("vendor", "model", "serial_number", "id_", "tl_type", "version")}
            ia = h.create(index)
        except BaseException:
            h.reset()
            raise
        return cls(ia, harvester=h, device=device, **kwargs)

    # -- configuration --------------------------------------------------------------------
    @property
    def node_map(self) -> Any:
        return self._ia.remote_device.node_map

    def _set(self, name: str, value: Any, *, required: bool, aliases: Sequence[str] = ()) -> bool:
        """Set a feature. Missing: an error if ``required`` else noted in ``unsupported``."""
        nm = self.node_map
        for n in (name, *aliases):
            node = _node(nm, n)
            if node is not None:
                break
        else:
            if required:
                raise CameraConfigError(f"camera has no {name} feature; leave it unset in the rig file")
            self.unsupported.append(name)
            return False
        syms = _symbolics(node)
        if syms is not None and isinstance(value, str) and value not in syms:
            if required:
                raise CameraConfigError(f"camera {n} cannot be {value!r}; it offers {list(syms)}")
            self.unsupported.append(f"{n}={value}")
            return False
        lo, hi = getattr(node, "min", None), getattr(node, "max", None)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and lo is not None and hi is not None:
            try:
                inside = float(lo) <= float(value) <= float(hi)
            except (TypeError, ValueError):
                inside = True  # a range that is not numbers: let the camera judge
            if not inside:
                raise CameraConfigError(f"camera {n} = {value} is outside its range [{lo}, {hi}]")
        try:
            node.value = value
        except Exception as e:
            if required:
                raise CameraConfigError(f"camera {n} = {value!r} was refused ({type(e).__name__}: {e})") from e
            self.unsupported.append(f"{n}={value}")
            return False
        self.settings[n] = _value(nm, n, value)
        return True

    def _configure(
        self, pixel_format: str | None, exposure_us: float | None, gain_db: float | None, trigger: str
    ) -> None:
        nm = self.node_map
        try:
            if self._ia.is_acquiring():
                self._ia.stop()
        except Exception:
            pass
        if pixel_format is not None:
            pixel_format_info(pixel_format)
            self._set("PixelFormat", pixel_format, required=True)
        current = _value(nm, "PixelFormat")
        if current is None:
            raise CameraConfigError("camera reports no PixelFormat")
        try:
            self.format = pixel_format_info(current)
        except ValueError as e:
            raise CameraConfigError(f"camera delivers {e}; set camera.pixel_format") from None
        if self.format.channels == 1 and self.format.cfa is None:
            raise CameraConfigError(
                f"camera delivers monochrome {current}: sssjax sessions need a Bayer format "
                "(e.g. BayerRG12p, BayerRG16) or RGB8; set camera.pixel_format"
            )
        self.settings["PixelFormat"] = current
        if exposure_us is not None:
            self._set("ExposureAuto", "Off", required=False)
            self._set("ExposureTime", float(exposure_us), required=True, aliases=("ExposureTimeAbs",))
        if gain_db is not None:
            self._set("GainAuto", "Off", required=False)
            self._set("Gain", float(gain_db), required=True)
        # Linear response: a camera-side gamma would bend the PSP sinusoids.
        self._set("GammaEnable", False, required=False)
        self._set("AcquisitionMode", "Continuous", required=False)
        has_trigger = all(_node(nm, n) is not None for n in ("TriggerMode", "TriggerSource", "TriggerSoftware"))
        if trigger == "software" and not has_trigger:
            raise CameraConfigError(
                "camera has no software trigger (TriggerMode/TriggerSource/TriggerSoftware); "
                "set camera.trigger: free_run"
            )
        self.trigger = "software" if (trigger != "free_run" and has_trigger) else "free_run"
        if self.trigger == "software":
            sel = _node(nm, "TriggerSelector")
            if sel is not None and "FrameStart" in (_symbolics(sel) or ()):
                self._set("TriggerSelector", "FrameStart", required=False)
            self._set("TriggerMode", "Off", required=True)  # many cameras lock TriggerSource while on
            self._set("TriggerSource", "Software", required=True)
            self._set("TriggerMode", "On", required=True)
        else:
            if _node(nm, "TriggerMode") is not None:
                self._set("TriggerMode", "Off", required=False)
            else:
                self.unsupported.append("TriggerMode")
        self.settings["trigger"] = self.trigger
        self.width, self.height = int(_value(nm, "Width")), int(_value(nm, "Height"))
        if self.format.cfa is not None and (self.width % 2 or self.height % 2):
            raise CameraConfigError(
                f"a Bayer image must have even width and height, camera gives {self.width}x{self.height}"
            )
        for n in (
            "ExposureTime",
            "ExposureTimeAbs",
            "Gain",
            "BlackLevel",
            "DeviceModelName",
            "DeviceSerialNumber",
            "DeviceFirmwareVersion",
            "DeviceTemperature",
        ):
            v = _value(nm, n)
            if v is not None:
                self.settings.setdefault(n, v)

    @property
    def exposure_us(self) -> float | None:
        v = self.settings.get("ExposureTime", self.settings.get("ExposureTimeAbs"))
        return None if v is None else float(v)

    def set_exposure(self, exposure_us: float) -> None:
        """Change the exposure time (µs) between captures (black frames per exposure)."""
        self._set("ExposureAuto", "Off", required=False)
        self._set("ExposureTime", float(exposure_us), required=True, aliases=("ExposureTimeAbs",))

    # -- capturing ------------------------------------------------------------------------
    def _try_fetch(self, timeout: float) -> Any:
        buf = self._ia.try_fetch(timeout=timeout)
        return buf[0] if isinstance(buf, list) else buf

    def _drain(self) -> int:
        """Requeue every buffer already delivered (a late frame of an earlier trigger)."""
        n = 0
        while True:
            buf = self._try_fetch(1e-3)
            if buf is None:
                return n
            buf.queue()
            n += 1

    def _fetch(self) -> Any:
        try:
            return self._ia.fetch(timeout=self.timeout_s)
        except Exception as e:
            if _is_timeout(e):
                raise CaptureError(f"no frame within {self.timeout_s} s (trigger lost, cable or bandwidth?)") from e
            raise

    def capture(self, *, index: int) -> Frame:
        """Trigger and fetch one frame (see the class docstring)."""
        t0 = time.monotonic()
        discarded: int | None = self._drain()
        if self.trigger == "software":
            # One block id per trigger: this trigger's frame is the first id past every earlier one.
            expected = None if self._last_id is None else self._last_id + 1 + self._unanswered
            self.node_map.TriggerSoftware.execute()
            while True:
                try:
                    buf = self._fetch()
                except CaptureError:
                    self._unanswered += 1  # its frame is lost, or late (then drained or skipped)
                    raise
                fid = int(buf.module.frame_id)
                if expected is not None and 0 < expected - fid <= 1 + self._unanswered:
                    buf.queue()  # a late frame of an earlier trigger, arriving after the drain
                    discarded += 1
                    continue
                break
            discarded += self._unanswered
            self._unanswered = 0
            self._last_id = fid
        else:
            # Free running: frames started before this call may show the previous pattern.
            for _ in range(self.free_run_skip):
                self._fetch().queue()
            discarded = None
            buf = self._fetch()
        try:
            comp = buf.payload.components[0]
            module = buf.module
            fmt = pixel_format_info(comp.data_format) if comp.data_format != self.format.name else self.format
            try:
                complete = bool(module.is_complete())
            except Exception:
                complete = True
            meta: dict[str, Any] = {
                "backend": self.backend,
                "index": index,
                "frame_id": int(module.frame_id),
                "block_id": int(module.frame_id),
                "discarded": discarded,
                "incomplete": not complete,
                "timestamp": _info(buf, "timestamp"),
                "timestamp_frequency": _info(buf, "timestamp_frequency"),
                "pixel_format": fmt.name,
                "bit_depth": fmt.bit_depth,
                "alignment": "lsb",
                "exposure_us": self.exposure_us,
                "gain_db": self.settings.get("Gain"),
                "trigger": self.trigger,
            }
            image = np.zeros(self.shape, np.uint16)
            if not complete:
                meta["incomplete_reason"] = "GenTL buffer not complete"
            else:
                try:
                    image = image_from_data(comp.data, width=int(comp.width), height=int(comp.height), fmt=fmt)
                except CaptureError as e:  # returned flagged, so that CheckedCamera still sees its id
                    meta.update(incomplete=True, incomplete_reason=str(e))
        finally:
            buf.queue()
        meta["capture_s"] = time.monotonic() - t0
        self._count += 1
        return Frame(image, meta)

    def close(self) -> None:
        ia, self._ia = self._ia, None
        if ia is not None:
            try:
                if ia.is_acquiring():
                    ia.stop()
            except Exception:
                pass
            try:
                ia.destroy()
            except Exception:
                pass
        h, self._harvester = self._harvester, None
        if h is not None:
            h.reset()


def _info(d: Any, key: str) -> Any:
    try:
        return getattr(d, key)
    except Exception:
        return None


# -- FLIR Spinnaker through PySpin ----------------------------------------------------------


class PySpinCamera(_PixelFormatProperties):
    """A FLIR camera through PySpin (Spinnaker's Python bindings, not on PyPI), stop-and-go with
    the software trigger. Needs an unpacked pixel format (``BayerRG8``, ``BayerRG16``): PySpin
    hands packed ``...12p`` buffers over as bytes; use :class:`HarvestersCamera` with
    Spinnaker's GenTL producer for those. Not tested here (no PySpin on PyPI)."""

    backend = "pyspin"

    def __init__(
        self,
        *,
        serial: str | None = None,
        pixel_format: str | None = None,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        timeout_s: float = 5.0,
    ):
        try:
            import PySpin  # type: ignore[import-not-found]
        except ImportError as e:
            raise ImportError(
                "PySpinCamera needs FLIR's PySpin (the spinnaker_python wheel that comes with the "
                "Spinnaker SDK; it is not on PyPI). Without it use camera.backend: harvesters with "
                "Spinnaker's GenTL producer (.cti)"
            ) from e
        self._ps = PySpin
        self.timeout_s = float(timeout_s)
        self._system = PySpin.System.GetInstance()
        self._list = self._system.GetCameras()
        self._cam = None
        try:
            if self._list.GetSize() == 0:
                raise CameraConfigError("PySpin finds no camera")
            self._cam = self._list.GetBySerial(str(serial)) if serial is not None else self._list.GetByIndex(0)
            if self._cam is None or not self._cam.IsValid():
                raise CameraConfigError(f"PySpin finds no camera with serial {serial!r}")
            cam = self._cam
            cam.Init()
            self.settings: dict[str, Any] = {}
            if pixel_format is not None:
                fmt = pixel_format_info(pixel_format)
                if fmt.packed:
                    raise CameraConfigError(
                        f"PySpinCamera needs an unpacked pixel format, got {pixel_format}; "
                        "use BayerRG16 or the harvesters backend"
                    )
                cam.PixelFormat.SetValue(getattr(PySpin, f"PixelFormat_{pixel_format}"))
            self.format = pixel_format_info(cam.PixelFormat.GetCurrentEntry().GetSymbolic())
            if self.format.packed or (self.format.cfa is None and self.format.channels == 1):
                raise CameraConfigError(f"camera pixel format {self.format.name} is not usable here")
            if exposure_us is not None:
                cam.ExposureAuto.SetValue(PySpin.ExposureAuto_Off)
                cam.ExposureTime.SetValue(float(exposure_us))
            if gain_db is not None:
                cam.GainAuto.SetValue(PySpin.GainAuto_Off)
                cam.Gain.SetValue(float(gain_db))
            try:
                cam.GammaEnable.SetValue(False)
            except Exception:
                pass
            cam.AcquisitionMode.SetValue(PySpin.AcquisitionMode_Continuous)
            cam.TriggerMode.SetValue(PySpin.TriggerMode_Off)
            cam.TriggerSelector.SetValue(PySpin.TriggerSelector_FrameStart)
            cam.TriggerSource.SetValue(PySpin.TriggerSource_Software)
            cam.TriggerMode.SetValue(PySpin.TriggerMode_On)
            self.width, self.height = int(cam.Width.GetValue()), int(cam.Height.GetValue())
            self.settings.update(
                PixelFormat=self.format.name,
                ExposureTime=float(cam.ExposureTime.GetValue()),
                Gain=float(cam.Gain.GetValue()),
                trigger="software",
            )
            cam.BeginAcquisition()
        except BaseException:
            self.close()
            raise

    @property
    def exposure_us(self) -> float | None:
        return self.settings.get("ExposureTime")

    def set_exposure(self, exposure_us: float) -> None:
        self._cam.ExposureTime.SetValue(float(exposure_us))
        self.settings["ExposureTime"] = float(self._cam.ExposureTime.GetValue())

    def capture(self, *, index: int) -> Frame:
        ps, cam = self._ps, self._cam
        t0 = time.monotonic()
        discarded = 0
        while True:  # drain late frames of earlier triggers
            try:
                stale = cam.GetNextImage(1)
            except ps.SpinnakerException:
                break
            stale.Release()
            discarded += 1
        cam.TriggerSoftware.Execute()
        try:
            img = cam.GetNextImage(int(self.timeout_s * 1000))
        except ps.SpinnakerException as e:
            raise CaptureError(f"no frame within {self.timeout_s} s ({e})") from e
        try:
            incomplete = bool(img.IsIncomplete())
            meta = {
                "backend": self.backend,
                "index": index,
                "frame_id": int(img.GetFrameID()),
                "discarded": discarded,
                "incomplete": incomplete,
                "timestamp": int(img.GetTimeStamp()),
                "timestamp_frequency": 10**9,
                "pixel_format": self.format.name,
                "bit_depth": self.format.bit_depth,
                "alignment": "lsb",
                "exposure_us": self.exposure_us,
                "gain_db": self.settings.get("Gain"),
            }
            image = np.zeros(self.shape, np.uint16)
            if incomplete:
                meta["incomplete_reason"] = f"image status {img.GetImageStatus()}"
            else:
                try:
                    image = image_from_data(
                        np.asarray(img.GetNDArray()), width=self.width, height=self.height, fmt=self.format
                    )
                except CaptureError as e:
                    meta.update(incomplete=True, incomplete_reason=str(e))
        finally:
            img.Release()
        meta["capture_s"] = time.monotonic() - t0
        return Frame(image, meta)

    def close(self) -> None:
        cam, self._cam = getattr(self, "_cam", None), None
        if cam is not None:
            try:
                if cam.IsStreaming():
                    cam.EndAcquisition()
                cam.DeInit()
            except Exception:
                pass
            del cam
        lst = getattr(self, "_list", None)
        if lst is not None:
            lst.Clear()
            self._list = None
        sysm = getattr(self, "_system", None)
        if sysm is not None:
            sysm.ReleaseInstance()
            self._system = None


# -- tethered cameras that write raw files --------------------------------------------------


def _default_reader(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    from sssjax.io.images import read_raw

    raw = read_raw(path)
    return raw.mosaic, {"cfa": raw.cfa, "black_level": list(raw.black_level), "white_level": raw.white_level}


class TetheredRawCamera:
    """A camera that delivers raw files into ``folder`` (gphoto2 tethering, a vendor's tool).

    Each :meth:`capture` runs ``command`` (a shell string, or an argument list run without a
    shell; ``{index}`` (plan position), ``{shot}`` (1, 2, ... per command run, unique across
    retries) and ``{folder}`` are replaced), then waits up to ``timeout_s`` for exactly one new
    (or rewritten) raw file (extension in ``extensions``) whose size has stopped changing for
    ``stable_s``, and reads it (``reader(path) -> (mosaic, info)``, default
    :func:`sssjax.io.images.read_raw`; a file still being written is read again once it grows).
    More than one new raw file means a late file of an earlier shot: all are set aside and the
    capture fails (:class:`CaptureError`), so the runner shoots again. ``frame_id`` counts raw
    files that arrived, so a set-aside file shows as a drop to :class:`CheckedCamera`.

    Example command: ``gphoto2 --capture-image-and-download --filename {folder}/shot_{shot}.%C``.
    """

    backend = "tethered"

    def __init__(
        self,
        folder: str | os.PathLike,
        command: str | Sequence[str],
        *,
        timeout_s: float = 30.0,
        poll_s: float = 0.05,
        stable_s: float = 0.2,
        extensions: Sequence[str] | None = None,
        reader: Callable[[Path], tuple[np.ndarray, dict[str, Any]]] | None = None,
        command_timeout_s: float | None = None,
    ):
        from sssjax.io.images import RAW_EXTENSIONS

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise CameraConfigError(f"tethered camera folder {self.folder} does not exist")
        if isinstance(command, str):
            if not command.strip():
                raise ValueError("command must not be empty")
        elif not command:
            raise ValueError("command must not be empty")
        self.command = command
        self.timeout_s, self.poll_s, self.stable_s = float(timeout_s), float(poll_s), float(stable_s)
        self.command_timeout_s = command_timeout_s if command_timeout_s is not None else max(60.0, self.timeout_s)
        self.extensions = tuple(e.lower() for e in (extensions or RAW_EXTENSIONS))
        self.reader = reader or _default_reader
        self._seen = self._raw_files()  # name -> mtime_ns: a rewritten file counts as new
        self._shots = 0
        self._arrived = 0
        self._set_aside = 0  # raw files that arrived but were not returned, since the last frame
        self.cfa: str | None = None
        self.black_level: list[float] | None = None
        self.white_level: float | None = None
        self._shape: tuple[int, ...] | None = None
        self.settings: dict[str, Any] = {"command": command if isinstance(command, str) else list(command)}

    @property
    def shape(self) -> tuple[int, ...] | None:
        return self._shape

    def _raw_files(self) -> dict[str, int]:
        out = {}
        for p in self.folder.iterdir():
            if p.suffix.lower() in self.extensions and ".partial" not in p.name:
                try:
                    st = p.stat()
                except OSError:
                    continue
                out[p.name] = st.st_mtime_ns
        return out

    def _new_files(self) -> list[str]:
        return sorted(n for n, m in self._raw_files().items() if self._seen.get(n) != m)

    def _run_command(self, index: int) -> None:
        self._shots += 1

        def fill(s: str) -> str:
            return (
                s.replace("{index}", str(index))
                .replace("{shot}", str(self._shots))
                .replace("{folder}", str(self.folder))
            )

        if isinstance(self.command, str):
            args: Any = fill(self.command)
            shell = True
        else:
            args, shell = [fill(a) for a in self.command], False
        try:
            res = subprocess.run(args, shell=shell, capture_output=True, text=True, timeout=self.command_timeout_s)
        except subprocess.TimeoutExpired as e:
            raise CaptureError(f"trigger command timed out after {self.command_timeout_s} s: {args}") from e
        except OSError as e:
            raise CaptureError(f"trigger command could not run: {args} ({e})") from e
        if res.returncode != 0:
            tail = (res.stderr or res.stdout or "").strip()[-500:]
            raise CaptureError(f"trigger command exited {res.returncode}: {args}: {tail}")

    def _wait_for_file(self) -> Path:
        deadline = time.monotonic() + self.timeout_s
        last: tuple[str, int] | None = None
        stable_since = 0.0
        while True:
            new = self._new_files()
            if len(new) > 1:
                self._set_aside_files(new)
                raise CaptureError(
                    f"{len(new)} new raw files appeared ({', '.join(new)}): a late file of an "
                    "earlier shot? all set aside"
                )
            if new:
                path = self.folder / new[0]
                try:
                    size = path.stat().st_size
                except OSError:
                    size = -1
                now = time.monotonic()
                if last != (new[0], size):
                    last, stable_since = (new[0], size), now
                elif size > 0 and now - stable_since >= self.stable_s:
                    return path
            if time.monotonic() > deadline:
                what = f"{new[0]} kept changing or could not be read" if new else "no new raw file appeared"
                raise CaptureError(f"tethered camera: {what} in {self.folder} within {self.timeout_s} s")
            time.sleep(self.poll_s)

    def _set_aside_files(self, names: Sequence[str]) -> None:
        files = self._raw_files()
        self._seen.update({n: files.get(n) for n in names})
        self._arrived += len(names)
        self._set_aside += len(names)

    def capture(self, *, index: int) -> Frame:
        t0 = time.monotonic()
        # Files that arrived since the last capture belong to an earlier shot.
        self._set_aside_files(self._new_files())
        self._run_command(index)
        deadline = time.monotonic() + self.timeout_s
        while True:
            path = self._wait_for_file()
            try:
                mosaic, info = self.reader(path)
                break
            except Exception as e:  # a file still being written reads as truncated: wait for it to grow
                if time.monotonic() > deadline:
                    self._set_aside_files([path.name])
                    raise CaptureError(f"tethered camera: cannot read {path} ({e})") from e
                size = path.stat().st_size
                while path.stat().st_size == size and time.monotonic() < deadline:
                    time.sleep(self.poll_s)
        self._seen[path.name] = self._raw_files().get(path.name)
        self._arrived += 1
        mosaic = np.asarray(mosaic)
        if mosaic.dtype != np.uint16:
            mosaic = mosaic.astype(np.uint16)
        self.cfa = info.get("cfa", self.cfa)
        self.black_level = info.get("black_level", self.black_level)
        self.white_level = info.get("white_level", self.white_level)
        self._shape = mosaic.shape
        discarded, self._set_aside = self._set_aside, 0
        meta = {
            "backend": self.backend,
            "index": index,
            "frame_id": self._arrived,
            "discarded": discarded,
            "file": path.name,
            "cfa": self.cfa,
            "black_level": self.black_level,
            "white_level": self.white_level,
            "bit_depth": int(np.ceil(np.log2(float(self.white_level) + 1))) if self.white_level else None,
            "capture_s": time.monotonic() - t0,
        }
        return Frame(mosaic, meta)

    def probe(self) -> Frame:
        """Take one shot to learn the frame size, CFA and levels (before a session starts)."""
        return self.capture(index=-1)

    def close(self) -> None:
        pass


def command_string(command: str | Sequence[str]) -> str:
    """A command as one shell-quoted string (for logs and session metadata)."""
    return command if isinstance(command, str) else " ".join(shlex.quote(c) for c in command)
