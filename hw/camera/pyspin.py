"""FLIR Spinnaker cameras through PySpin, imported only when used (:class:`PySpinCamera`)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from hw.devices import CaptureError, Frame
from hw.camera.common import CameraConfigError, _PixelFormatProperties, image_from_data, pixel_format_info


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
