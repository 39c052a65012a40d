"""GenICam cameras through harvesters and a GenTL producer (:class:`HarvestersCamera`)."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from hw.devices import CaptureError, Frame
from hw.camera.common import (
    _info,
    CameraConfigError,
    pixel_format_info,
    image_from_data,
    _node,
    _value,
    _symbolics,
    _is_timeout,
    _PixelFormatProperties,
)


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
