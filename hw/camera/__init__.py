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

from hw.camera.common import (
    BAYER_CFA,
    CameraConfigError,
    CheckedCamera,
    PixelFormatInfo,
    image_from_data,
    pixel_format_info,
)
from hw.camera.genicam import HarvestersCamera, gentl_producers
from hw.camera.pyspin import PySpinCamera
from hw.camera.tethered import TetheredRawCamera, command_string

__all__ = [
    "BAYER_CFA",
    "CameraConfigError",
    "CheckedCamera",
    "HarvestersCamera",
    "PixelFormatInfo",
    "PySpinCamera",
    "TetheredRawCamera",
    "command_string",
    "gentl_producers",
    "image_from_data",
    "pixel_format_info",
]
