"""Camera backends (hw.camera): GenICam through harvesters, tethered raw files, frame checks.

The harvesters backend runs against a real GenTL producer when one is there: ``$SSSJAX_GENTL_CTI``,
``$GENICAM_GENTL64_PATH``, or the simulated camera ``viky.cti`` that the ``genicam`` wheel (a
dependency of harvesters) ships. That producer has no trigger, exposure, gain or Bayer formats,
so those paths run against a fake ImageAcquirer / node map with the attributes harvesters
exposes; its packed pixel data are unpacked by harvesters' own PFNC code, as in a real fetch.
Tethered capture reads real DNG files written with tifffile and read back through rawpy.
"""

from __future__ import annotations

import importlib.util
import os
import types
from pathlib import Path

import numpy as np
import pytest

from hw.camera import (
    CameraConfigError,
    CheckedCamera,
    HarvestersCamera,
    TetheredRawCamera,
    gentl_producers,
    image_from_data,
    pixel_format_info,
)
from hw.devices import CaptureError, Frame

# The fake camera unpacks pixels with harvesters' own PFNC code, as a real fetch does.
needs_harvesters = pytest.mark.skipif(
    importlib.util.find_spec("harvesters") is None, reason="harvesters not installed (pip install -e '.[hw]')"
)


# -- pixel formats -----------------------------------------------------------------------------


def test_pixel_format_info():
    """PFNC names map to CFA, channels, bit depth and packing; unknown names are errors."""
    f = pixel_format_info("BayerRG12p")
    assert (f.cfa, f.channels, f.bit_depth, f.packed, f.white_level) == ("RGGB", 1, 12, True, 4095)
    assert pixel_format_info("BayerGB16").cfa == "GBRG" and pixel_format_info("BayerGB16").white_level == 65535
    assert pixel_format_info("BayerBG12Packed").cfa == "BGGR"
    assert pixel_format_info("BayerGR8").cfa == "GRBG"
    assert (pixel_format_info("RGBa8").channels, pixel_format_info("BGR8").order) == (4, "BGR")
    with pytest.raises(ValueError, match="not supported"):
        pixel_format_info("YUV422_8")


def test_image_from_data_shapes_and_incomplete():
    """Values become uint16 (H, W) mosaics or (H, W, 3) RGB (alpha dropped, BGR reversed); too
    few values is a CaptureError."""
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    bgra = np.concatenate([rgb[..., ::-1], np.full((2, 3, 1), 255, np.uint8)], -1)
    np.testing.assert_array_equal(
        image_from_data(bgra.ravel(), width=3, height=2, fmt=pixel_format_info("BGRa8")), rgb.astype(np.uint16)
    )
    with pytest.raises(CaptureError, match="incomplete frame"):
        image_from_data(np.zeros(5, np.uint16), width=3, height=2, fmt=pixel_format_info("BayerRG16"))


# -- a fake GenICam camera -------------------------------------------------------------------


def pack_12p(values: np.ndarray) -> np.ndarray:
    """PFNC 12p: pixel pairs in 3 bytes, little-endian bit order (independent of harvesters)."""
    v = values.astype(np.uint32).reshape(-1, 2)
    a, b = v[:, 0], v[:, 1]
    return np.stack([a & 0xFF, ((b & 0xF) << 4) | (a >> 8), b >> 4], -1).astype(np.uint8).ravel()


def pack_12packed(values: np.ndarray) -> np.ndarray:
    """GigE Vision 12Packed: byte0 = a[11:4], byte1 = b[3:0] << 4 | a[3:0], byte2 = b[11:4]."""
    v = values.astype(np.uint32).reshape(-1, 2)
    a, b = v[:, 0], v[:, 1]
    return np.stack([a >> 4, ((b & 0xF) << 4) | (a & 0xF), b >> 4], -1).astype(np.uint8).ravel()


def encode(image: np.ndarray, fmt: str) -> np.ndarray:
    """The bytes a camera sends for ``image`` in ``fmt``."""
    if fmt.endswith("12p"):
        return pack_12p(image.ravel())
    if fmt.endswith("12Packed"):
        return pack_12packed(image.ravel())
    if fmt.endswith(("12", "16")):
        return image.astype("<u2").ravel().view(np.uint8)
    if fmt in ("RGB8", "BGR8", "RGBa8", "BGRa8"):
        px = image[..., ::-1] if fmt.startswith("BGR") else image
        if fmt.endswith("a8"):
            px = np.concatenate([px, np.full(px.shape[:2] + (1,), 255, px.dtype)], -1)
        return px.astype(np.uint8).ravel()
    return image.astype(np.uint8).ravel()


class FakeTimeoutException(Exception):
    """Stands in for genicam.gentl.TimeoutException (matched by name)."""


class FakeAccessException(Exception):
    pass


class FakeNode:
    def __init__(self, value=None, *, symbolics=None, min=None, max=None, writable=True, execute=None, check=None):
        self._value, self._symbolics, self.min, self.max = value, symbolics, min, max
        self.writable, self._execute, self._check = writable, execute, check

    @property
    def symbolics(self):
        if self._symbolics is None:
            raise AttributeError("not an enumeration")
        return tuple(self._symbolics)

    @property
    def value(self):
        return self._value

    @value.setter
    def value(self, v):
        if not self.writable:
            raise FakeAccessException("node is not writable")
        if self._symbolics is not None and v not in self._symbolics:
            raise FakeAccessException(f"{v} is not an entry")
        if self._check is not None:
            self._check(v)
        self._value = v

    def execute(self):
        self._execute()


class FakeNodeMap:
    def __init__(self, nodes):
        self._nodes = nodes

    def __getattr__(self, name):
        try:
            return self.__dict__["_nodes"][name]
        except KeyError:
            raise AttributeError(name) from None


class FakeBuffer:
    def __init__(self, acq, frame_id, fmt, image, *, complete=True, truncate=False):
        from harvesters.util.pfnc import Dictionary

        data = encode(image, fmt)
        if truncate:
            data = data[: data.size // 2]
        # What harvesters' Component2DImage does with the raw buffer: PFNC expand (unpacks 12p).
        comp = types.SimpleNamespace(
            data=Dictionary.get_proxy(symbolic=fmt).expand(data),
            width=image.shape[1],
            height=image.shape[0],
            data_format=fmt,
        )
        self.payload = types.SimpleNamespace(components=[comp])
        self.module = types.SimpleNamespace(frame_id=frame_id, is_complete=lambda: complete)
        self.timestamp, self.timestamp_frequency = 1000 * frame_id, 10**9
        self._acq = acq

    def queue(self):
        self._acq.requeued += 1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.queue()


class FakeAcquirer:
    """A camera with a node map, software trigger and injectable faults: ``lose`` (the frame of
    the next trigger never arrives but its block id is used), ``late`` (it arrives at the next
    trigger), ``incomplete``, ``truncate``."""

    def __init__(self, *, width=8, height=6, pixel_format="BayerRG12", formats=None, features=True):
        formats = formats or [
            "BayerRG12",
            "BayerRG12p",
            "BayerRG12Packed",
            "BayerRG16",
            "BayerRG8",
            "BayerGB12p",
            "RGB8",
            "BGR8",
            "RGBa8",
            "Mono8",
        ]
        self.width, self.height = width, height
        nodes = {
            "PixelFormat": FakeNode(pixel_format, symbolics=formats),
            "Width": FakeNode(width),
            "Height": FakeNode(height),
        }
        if features:

            def source_check(v):
                if nodes["TriggerMode"].value == "On":
                    raise FakeAccessException("TriggerSource is locked while TriggerMode is On")

            nodes.update(
                ExposureAuto=FakeNode("Continuous", symbolics=["Off", "Continuous"]),
                ExposureTime=FakeNode(1000.0, min=10.0, max=1e6),
                GainAuto=FakeNode("Once", symbolics=["Off", "Once"]),
                Gain=FakeNode(0.0, min=0.0, max=24.0),
                GammaEnable=FakeNode(True),
                AcquisitionMode=FakeNode("SingleFrame", symbolics=["Continuous", "SingleFrame"]),
                TriggerSelector=FakeNode("AcquisitionStart", symbolics=["AcquisitionStart", "FrameStart"]),
                TriggerMode=FakeNode("Off", symbolics=["Off", "On"]),
                TriggerSource=FakeNode("Line0", symbolics=["Line0", "Software"], check=source_check),
                TriggerSoftware=FakeNode(execute=self._trigger),
                DeviceSerialNumber=FakeNode("1234"),
            )
        self.nm = FakeNodeMap(nodes)
        self.remote_device = types.SimpleNamespace(node_map=self.nm)
        self.acquiring = self.destroyed = False
        self.block_id, self.requeued = 0, 0
        self.delivered: list[FakeBuffer] = []
        self.held: list[FakeBuffer] = []
        self.faults: list[str] = []
        self.images: dict[int, np.ndarray] = {}

    def image(self, frame_id):
        rng = np.random.default_rng(frame_id)
        fmt = pixel_format_info(self.nm.PixelFormat.value)
        hi = 2**fmt.bit_depth
        shape = (self.height, self.width) if fmt.channels == 1 else (self.height, self.width, 3)
        return rng.integers(0, hi, shape).astype(np.uint16)

    def _trigger(self):
        assert self.acquiring, "triggered while not acquiring"
        if self.nm.TriggerMode.value != "On" or self.nm.TriggerSource.value != "Software":
            return
        self.delivered += self.held
        self.held = []
        self.block_id += 1
        fault = self.faults.pop(0) if self.faults else None
        img = self.image(self.block_id)
        self.images[self.block_id] = img
        buf = FakeBuffer(
            self,
            self.block_id,
            self.nm.PixelFormat.value,
            img,
            complete=fault != "incomplete",
            truncate=fault == "truncate",
        )
        if fault == "late":
            self.held.append(buf)
        elif fault != "lose":
            self.delivered.append(buf)

    def start(self):
        self.acquiring = True

    def stop(self):
        self.acquiring = False

    def is_acquiring(self):
        return self.acquiring

    def destroy(self):
        self.destroyed = True

    def try_fetch(self, *, timeout):
        return self.delivered.pop(0) if self.delivered else None

    def fetch(self, *, timeout):
        if not self.delivered:
            raise FakeTimeoutException("no buffer")
        return self.delivered.pop(0)


@needs_harvesters
def test_configures_what_the_node_map_offers():
    """Exposure and gain go manual and take the asked values, gamma goes off, the frame start
    trigger becomes the software trigger (TriggerSource set while TriggerMode is Off, as
    cameras require), the pixel format gives the CFA and white level; all is recorded."""
    ia = FakeAcquirer()
    cam = HarvestersCamera(ia, pixel_format="BayerGB12p", exposure_us=20000, gain_db=3.0, trigger="software")
    nm = ia.nm
    got = {
        n: getattr(nm, n).value
        for n in (
            "ExposureAuto",
            "ExposureTime",
            "GainAuto",
            "Gain",
            "GammaEnable",
            "AcquisitionMode",
            "TriggerSelector",
            "TriggerMode",
            "TriggerSource",
            "PixelFormat",
        )
    }
    assert got == {
        "ExposureAuto": "Off",
        "ExposureTime": 20000.0,
        "GainAuto": "Off",
        "Gain": 3.0,
        "GammaEnable": False,
        "AcquisitionMode": "Continuous",
        "TriggerSelector": "FrameStart",
        "TriggerMode": "On",
        "TriggerSource": "Software",
        "PixelFormat": "BayerGB12p",
    }
    assert (cam.cfa, cam.white_level, cam.shape, cam.trigger, cam.exposure_us) == (
        "GBRG",
        4095,
        (6, 8),
        "software",
        20000.0,
    )
    assert cam.settings["ExposureTime"] == 20000.0 and cam.settings["DeviceSerialNumber"] == "1234"
    assert cam.unsupported == [] and ia.acquiring
    cam.close()
    assert ia.destroyed and not ia.acquiring


@needs_harvesters
@pytest.mark.parametrize(
    "fmt", ["BayerRG12p", "BayerRG12Packed", "BayerRG12", "BayerRG16", "BayerRG8", "RGB8", "BGR8", "RGBa8"]
)
def test_capture_returns_the_sent_pixels(fmt):
    """Each capture triggers once and returns exactly the image the camera sent (packed 12-bit
    formats unpacked, colour orders fixed), with its block id, levels and settings."""
    ia = FakeAcquirer()
    cam = CheckedCamera(HarvestersCamera(ia, pixel_format=fmt, exposure_us=5000))
    for i in range(3):
        frame = cam.capture(index=i)
        np.testing.assert_array_equal(frame.image, ia.images[i + 1])
        assert frame.image.dtype == np.uint16
        m = frame.metadata
        assert (m["frame_id"], m["discarded"], m["bit_depth"], m["pixel_format"], m["exposure_us"]) == (
            i + 1,
            0,
            pixel_format_info(fmt).bit_depth,
            fmt,
            5000.0,
        )
    assert ia.block_id == 3 and ia.requeued == 3
    cam.close()


@needs_harvesters
def test_missing_features_and_bad_requests():
    """On a node map without exposure, gain, gamma or trigger, 'auto' falls back to free running
    and the gaps are recorded; asking for a missing feature, an out-of-range value, an absent
    pixel format or a monochrome one is a CameraConfigError naming it."""
    ia = FakeAcquirer(features=False)
    cam = HarvestersCamera(ia)
    assert cam.trigger == "free_run" and {"GammaEnable", "TriggerMode"} <= set(cam.unsupported)
    cam.close()
    with pytest.raises(CameraConfigError, match="no ExposureTime feature"):
        HarvestersCamera(FakeAcquirer(features=False), exposure_us=1000)
    with pytest.raises(CameraConfigError, match="no software trigger"):
        HarvestersCamera(FakeAcquirer(features=False), trigger="software")
    with pytest.raises(CameraConfigError, match=r"ExposureTime = 5.0 is outside its range \[10.0, 1000000.0\]"):
        HarvestersCamera(FakeAcquirer(), exposure_us=5)
    with pytest.raises(CameraConfigError, match="cannot be 'BayerBG16'; it offers"):
        HarvestersCamera(FakeAcquirer(), pixel_format="BayerBG16")
    with pytest.raises(CameraConfigError, match="monochrome"):
        HarvestersCamera(FakeAcquirer(), pixel_format="Mono8")
    ia = FakeAcquirer()
    with pytest.raises(CameraConfigError):
        HarvestersCamera(ia, pixel_format="Mono8")
    assert ia.destroyed  # a failed setup releases the device


@needs_harvesters
def test_lost_late_and_incomplete_frames_are_retryable_and_then_recover():
    """A lost frame and a late one time out (CaptureError); the late frame is drained before the
    next trigger and not returned; an incomplete or truncated buffer is refused by CheckedCamera;
    each next capture returns the right image and is accepted (no false drop or stale report)."""
    ia = FakeAcquirer()
    cam = CheckedCamera(HarvestersCamera(ia, pixel_format="BayerRG12p", timeout_s=0.01))
    assert cam.capture(index=0).metadata["frame_id"] == 1
    for fault in ("lose", "late", "incomplete", "truncate"):
        ia.faults.append(fault)
        with pytest.raises(CaptureError, match="no frame within|incomplete"):
            cam.capture(index=1)
        frame = cam.capture(index=1)
        np.testing.assert_array_equal(frame.image, ia.images[ia.block_id])
    assert cam.stats == {"ok": 5, "stale": 0, "dropped": 0, "incomplete": 2}
    cam.close()


# -- frame checks ----------------------------------------------------------------------------


class Scripted:
    """A camera returning scripted (frame_id, discarded, shape, incomplete) frames."""

    def __init__(self, script):
        self.script = list(script)

    def capture(self, *, index):
        fid, discarded, shape, incomplete = self.script.pop(0)
        meta = {"frame_id": fid, "discarded": discarded}
        if incomplete:
            meta["incomplete"] = True
        return Frame(np.zeros(shape, np.uint16), meta)

    def close(self):
        pass


def test_checked_camera_classifies_frame_ids():
    """Consecutive ids pass; a repeated id is stale; a jump beyond the discarded count is a drop
    (and resets the reference); a counter wrap passes; free running (discarded None) allows
    jumps; a wrong shape or the incomplete flag is incomplete; each is a CaptureError."""
    s = (4, 4)
    script = [
        (1, 0, s, 0),
        (2, 0, s, 0),
        (2, 0, s, 0),
        (5, 0, s, 0),
        (6, 0, s, 0),
        (9, 2, s, 0),
        (10, None, s, 0),
        (20, None, s, 0),
        (21, 0, (4, 2), 0),
        (22, 0, s, 1),
        (65535, 65512, s, 0),
        (1, 0, s, 0),
    ]
    cam = CheckedCamera(Scripted(script))
    outcome = []
    for i in range(len(script)):
        try:
            cam.capture(index=i)
            outcome.append("ok")
        except CaptureError as e:
            outcome.append(str(e).split(": ")[1].split(" ")[0])
    assert outcome == ["ok", "ok", "stale", "2", "ok", "ok", "ok", "ok", "incomplete", "camera", "ok", "ok"]
    assert cam.stats == {"ok": 8, "stale": 1, "dropped": 1, "incomplete": 2}
    with pytest.raises(RuntimeError, match="reports no frame_id"):
        CheckedCamera(types.SimpleNamespace(capture=lambda index: Frame(np.zeros(s, np.uint16), {}))).capture(index=0)


# -- a real GenTL producer -----------------------------------------------------------------------


def _producer() -> list[str] | None:
    for var in ("SSSJAX_GENTL_CTI", "GENICAM_GENTL64_PATH"):
        if os.environ.get(var):
            return None  # gentl_producers reads it
    try:
        import genicam
    except ImportError:
        return []
    viky = Path(genicam.__file__).with_name("viky.cti")
    return [str(viky)] if viky.is_file() else []


@pytest.fixture(scope="module")
def producer():
    pytest.importorskip("harvesters", reason="harvesters not installed (pip install -e '.[hw]')")
    cti = _producer()
    if cti == []:
        pytest.skip("no GenTL producer: set SSSJAX_GENTL_CTI or GENICAM_GENTL64_PATH")
    return cti


def test_real_producer_opens_configures_and_fetches(producer):
    """Through a real GenTL producer (the genicam wheel's simulated camera unless one is set):
    the camera opens, takes the settings it supports (records the rest), and delivers frames of
    its stated shape with strictly increasing block ids that CheckedCamera accepts."""
    cam = HarvestersCamera.open(cti=producer, timeout_s=5.0)
    try:
        checked = CheckedCamera(cam, shape=cam.shape)
        frames = [checked.capture(index=i) for i in range(3)]
        ids = [f.metadata["frame_id"] for f in frames]
        assert all(b > a for a, b in zip(ids, ids[1:]))
        assert all(f.image.shape == cam.shape and f.image.dtype == np.uint16 for f in frames)
        assert max(int(f.image.max()) for f in frames) <= cam.white_level
        assert cam.settings["PixelFormat"] and cam.settings["trigger"] in ("software", "free_run")
        if cam.trigger == "free_run":
            assert frames[0].metadata["discarded"] is None
    finally:
        cam.close()


def test_real_producer_errors(producer):
    """An unknown serial number lists the cameras there are; a feature the camera lacks or a
    monochrome format is refused with the feature named."""
    with pytest.raises(CameraConfigError, match="no camera with serial number 'nope'; found:"):
        HarvestersCamera.open(cti=producer, serial="nope")
    if producer and producer[0].endswith("viky.cti"):
        with pytest.raises(CameraConfigError, match="no ExposureTime feature"):
            HarvestersCamera.open(cti=producer, exposure_us=1000)
        with pytest.raises(CameraConfigError, match="monochrome"):
            HarvestersCamera.open(cti=producer, serial="1", pixel_format="Mono8")


def test_gentl_producer_lookup(tmp_path, monkeypatch):
    """Producers come from the argument, else $SSSJAX_GENTL_CTI, else the .cti files in the
    $GENICAM_GENTL64_PATH folders; none, or a missing file, is an error saying where to set one."""
    a, b = tmp_path / "a.cti", tmp_path / "sub" / "b.cti"
    b.parent.mkdir()
    a.write_bytes(b"")
    b.write_bytes(b"")
    monkeypatch.delenv("SSSJAX_GENTL_CTI", raising=False)
    monkeypatch.setenv("GENICAM_GENTL64_PATH", os.pathsep.join([str(b.parent), str(tmp_path / "none")]))
    assert gentl_producers() == [b]
    monkeypatch.setenv("SSSJAX_GENTL_CTI", str(a))
    assert gentl_producers() == [a]
    assert gentl_producers([b]) == [b]
    with pytest.raises(CameraConfigError, match="not found"):
        gentl_producers([tmp_path / "x.cti"])
    monkeypatch.delenv("SSSJAX_GENTL_CTI")
    monkeypatch.delenv("GENICAM_GENTL64_PATH")
    with pytest.raises(CameraConfigError, match="no GenTL producer"):
        gentl_producers()


def test_pyspin_missing_is_a_clear_error():
    """Without FLIR's PySpin, the PySpin backend says where PySpin comes from and what to use."""
    try:
        import PySpin  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("PySpin is installed")
    from hw.camera import PySpinCamera

    with pytest.raises(ImportError, match="not on PyPI"):
        PySpinCamera()


# -- tethered raw files ------------------------------------------------------------------------


def write_dng(path: Path, mosaic: np.ndarray, *, cfa: str = "RGGB", black: int = 64, white: int = 4095) -> None:
    """A minimal DNG (CFA, 16 bit) that LibRaw reads: DNG version, CFA pattern, levels, matrix."""
    tifffile = pytest.importorskip("tifffile")
    pat = bytes({"R": 0, "G": 1, "B": 2}[c] for c in cfa)
    extratags = [
        (271, "s", 0, "sssjax", True),
        (272, "s", 0, "test", True),
        (33421, "H", 2, (2, 2), True),
        (33422, "B", 4, pat, True),
        (50706, "B", 4, (1, 4, 0, 0), True),
        (50707, "B", 4, (1, 1, 0, 0), True),
        (50708, "s", 0, "sssjax test camera", True),
        (50714, "H", 1, black, True),
        (50717, "H", 1, white, True),
        (50721, "2i", 9, (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1), True),
        (50728, "2I", 3, (1, 1, 1, 1, 1, 1), True),
        (50778, "H", 1, 21, True),
    ]
    tifffile.imwrite(path, mosaic, photometric=32803, subfiletype=0, extratags=extratags, metadata=None)


@pytest.fixture(scope="module")
def dng(tmp_path_factory):
    # LibRaw refuses images under 22 px a side.
    mosaic = np.random.default_rng(0).integers(64, 4000, (32, 48)).astype(np.uint16)
    path = tmp_path_factory.mktemp("raw") / "src.dng"
    write_dng(path, mosaic, cfa="GBRG", black=100)
    return path, mosaic


def test_tethered_camera_reads_each_new_raw_file(tmp_path, dng):
    """Each capture runs the command with {index}/{folder} filled in and returns the new raw
    file's mosaic (read by rawpy) with its CFA and levels and increasing frame ids; a list
    command runs without a shell."""
    src, mosaic = dng
    folder = tmp_path / "shots"
    folder.mkdir()
    (folder / "old.dng").write_bytes(src.read_bytes())  # there before: never returned
    cam = CheckedCamera(TetheredRawCamera(folder, f"cp '{src}' {{folder}}/shot_{{index}}.dng", stable_s=0.05))
    for i in range(2):
        f = cam.capture(index=i)
        np.testing.assert_array_equal(f.image, mosaic)
        assert (f.metadata["file"], f.metadata["frame_id"], f.metadata["cfa"]) == (f"shot_{i}.dng", i + 1, "GBRG")
        assert f.metadata["black_level"] == [100.0] * 4 and f.metadata["white_level"] == 4095
    cam2 = TetheredRawCamera(folder, ["cp", str(src), "{folder}/list_{index}.dng"], stable_s=0.05)
    assert cam2.capture(index=7).metadata["file"] == "list_7.dng"
    assert cam.camera.shape == (32, 48) and cam.camera.cfa == "GBRG"


def test_tethered_camera_waits_for_slow_and_partial_files(tmp_path, dng):
    """A command that returns before the file appears, and a file written in two parts with a
    pause, are both waited for and read whole."""
    src, mosaic = dng
    folder = tmp_path / "shots"
    folder.mkdir()
    half = src.stat().st_size // 2
    cmd = (
        f"(sleep 0.3; head -c {half} '{src}' > {{folder}}/p_{{index}}.dng; sleep 0.4; "
        f"tail -c +{half + 1} '{src}' >> {{folder}}/p_{{index}}.dng) > /dev/null 2>&1 &"
    )
    cam = TetheredRawCamera(folder, cmd, stable_s=0.1, timeout_s=10)
    f = cam.capture(index=0)
    np.testing.assert_array_equal(f.image, mosaic)


def test_tethered_camera_failures_are_retryable(tmp_path, dng):
    """A failing command, no file, or two new files (a late file of an earlier shot) are
    CaptureErrors; after the latter the next shot is accepted by CheckedCamera (the set-aside
    files count as discarded, not as a drop)."""
    src, mosaic = dng
    folder = tmp_path / "shots"
    folder.mkdir()
    with pytest.raises(CaptureError, match="exited 3: .*camera busy"):
        TetheredRawCamera(folder, "echo camera busy >&2; exit 3").capture(index=0)
    with pytest.raises(CaptureError, match="no new raw file appeared"):
        TetheredRawCamera(folder, "true", timeout_s=0.2).capture(index=0)
    flag = tmp_path / "twice"
    flag.write_text("")
    cmd = (
        f"cp '{src}' {{folder}}/a_{{index}}.dng; if [ -f '{flag}' ]; then cp '{src}' {{folder}}/b_{{index}}.dng; "
        f"rm '{flag}'; fi"
    )
    cam = CheckedCamera(TetheredRawCamera(folder, cmd, stable_s=0.05))
    with pytest.raises(CaptureError, match="2 new raw files appeared"):
        cam.capture(index=0)
    f = cam.capture(index=0)
    assert f.metadata["file"] == "a_0.dng" and f.metadata["discarded"] == 2
    f = cam.capture(index=1)
    assert f.metadata["discarded"] == 0 and cam.stats["dropped"] == 0
    with pytest.raises(CameraConfigError, match="does not exist"):
        TetheredRawCamera(tmp_path / "nope", "true")
