"""The projector layer (hw.projector) and the projector response calibration (hw.calibrate).

Monitor choice, geometry parsing and LUTs are tested as pure functions. The pyglet window is
tested on a virtual X server: the fixture starts ``Xvfb`` (OpenGL through Mesa's llvmpipe) with
``-fbdir``, so besides ``read_back`` (glReadPixels) the test reads the X server's own screen
memory and checks the pixels that would reach the projector. Skipped when Xvfb or pyglet is
missing (Debian: ``apt-get install xvfb libgl1-mesa-dri libglx-mesa0``; ``pip install pyglet``).
"""

from __future__ import annotations

import os
import select
import shutil
import struct
import subprocess
import time

import jax
import numpy as np
import pytest
from scipy.optimize import minimize

from hw import calibrate
from hw.devices import Frame
from hw.projector import (
    MonitorInfo,
    ProjectorSetupError,
    check_lut,
    identity_lut,
    load_lut,
    lut_to_display,
    parse_geometry,
    save_lut,
    select_monitor,
)
from sssjax import raw, sim
from hw.simulate import sim_config

MONITORS = [
    MonitorInfo("eDP-1", 0, 0, 2560, 1600),
    MonitorInfo("HDMI-1", 2560, 0, 1920, 1080),
    MonitorInfo("DP-2", 4480, 0, 1920, 1080),
]


# -- monitors and geometry -------------------------------------------------------------------


def test_select_monitor_by_name_geometry_or_both():
    """A name picks that output (case-insensitively if no exact match), a geometry the output
    at that desktop rectangle, both together the one output matching both."""
    assert select_monitor(MONITORS, name="HDMI-1") is MONITORS[1]
    assert select_monitor(MONITORS, name="dp-2") is MONITORS[2]
    assert select_monitor(MONITORS, geometry=(4480, 0, 1920, 1080)) is MONITORS[2]
    assert select_monitor(MONITORS, geometry="1920x1080+2560+0") is MONITORS[1]
    assert select_monitor(MONITORS, name="HDMI-1", geometry=[2560, 0, 1920, 1080]) is MONITORS[1]
    assert select_monitor(MONITORS[:1]) is MONITORS[0]


def test_select_monitor_errors_list_the_monitors():
    """No match, a name/geometry contradiction, several candidates or no monitors at all are
    errors that list the monitors there are."""
    with pytest.raises(ProjectorSetupError, match="no monitor named 'VGA-1'.*HDMI-1"):
        select_monitor(MONITORS, name="VGA-1")
    with pytest.raises(ProjectorSetupError, match="no monitor named 'HDMI-1' with geometry 1920x1080\\+4480\\+0"):
        select_monitor(MONITORS, name="HDMI-1", geometry=(4480, 0, 1920, 1080))
    with pytest.raises(ProjectorSetupError, match="several monitors and none chosen"):
        select_monitor(MONITORS)
    twins = [MonitorInfo("screen", 0, 0, 800, 600), MonitorInfo("screen", 800, 0, 800, 600)]
    with pytest.raises(ProjectorSetupError, match="several monitors match"):
        select_monitor(twins, name="screen")
    assert select_monitor(twins, name="screen", geometry=(800, 0, 800, 600)) is twins[1]
    with pytest.raises(ProjectorSetupError, match="no monitors found"):
        select_monitor([])


def test_parse_geometry_forms_and_errors():
    """Sequences, mappings and X11 strings give (x, y, w, h); malformed ones are ValueErrors."""
    assert parse_geometry([1, 2, 30, 40]) == (1, 2, 30, 40)
    assert parse_geometry({"x": 1920, "y": 0, "width": 1920, "height": 1080}) == (1920, 0, 1920, 1080)
    assert parse_geometry("1920x1080+1920+0") == (1920, 0, 1920, 1080)
    assert parse_geometry("800x600-800+0") == (-800, 0, 800, 600)
    for bad, msg in [
        ("1920x1080", "WIDTHxHEIGHT"),
        ([1, 2, 3], "x, y, width, height"),
        ([0, 0, 0, 10], "positive"),
        ([0, 0, 1.5, 2], "integers"),
        ({"x": 0}, "missing"),
    ]:
        with pytest.raises(ValueError, match=msg):
            parse_geometry(bad)


# -- LUTs --------------------------------------------------------------------------------------


def test_lut_to_display_matches_the_simulators_apply_lut():
    """The NumPy LUT lookup equals sssjax.sim.apply_lut (the virtual projector's) on random
    values, including out-of-range ones and exact half steps."""
    rng = np.random.default_rng(0)
    lut = rng.integers(0, 256, (4096, 3), dtype=np.uint8)
    x = np.concatenate([rng.uniform(-0.2, 1.2, (500, 3)), (np.arange(60)[:, None] + 0.5) / 4095 * np.ones(3)])
    x = x.astype(np.float32)
    np.testing.assert_array_equal(lut_to_display(x, lut), np.asarray(sim.apply_lut(x, lut)))
    ident = identity_lut()
    v = np.arange(256)[:, None] * np.ones(3)
    np.testing.assert_array_equal(lut_to_display(v / 255.0, ident), v.astype(np.uint8))


def test_check_lut_and_files(tmp_path):
    """LUTs must be (L, 3) 8-bit tables; .npy and .csv files round-trip; bad ones are errors."""
    lut = np.random.default_rng(1).integers(0, 256, (64, 3)).astype(np.uint8)
    save_lut(tmp_path / "a.npy", lut)
    np.testing.assert_array_equal(load_lut(tmp_path / "a.npy"), lut)
    np.savetxt(tmp_path / "b.csv", lut, fmt="%d", delimiter=",")
    np.testing.assert_array_equal(load_lut(tmp_path / "b.csv"), lut)
    with pytest.raises(ValueError, match=r"shape \(L, 3\)"):
        check_lut(np.zeros((16, 4), np.uint8))
    with pytest.raises(ValueError, match="8-bit display values"):
        check_lut(np.full((16, 3), 300))
    with pytest.raises(FileNotFoundError, match="LUT file not found"):
        load_lut(tmp_path / "missing.npy")


# -- projector response calibration ----------------------------------------------------------


class Photometer:
    """A camera looking at a diffuse white target lit by the whole projector: it sees the mean
    emitted light through the simulator's sensor model (shot and read noise, 12 bit, RGGB)."""

    cfa = "RGGB"

    def __init__(self, projector, config, *, noise=True):
        self.projector, self.key = projector, jax.random.key(3)
        sensor = config.sensor
        self.white_level = sensor.white_level
        self._expose = jax.jit(lambda k, irr: sim.expose(k, irr, sensor, noise=noise))

    def capture(self, *, index):
        light = np.asarray(self.projector.emitted).mean(axis=(0, 1))
        irr = np.broadcast_to(0.8 * light + 0.004, (16, 16, 3)).astype(np.float32)
        return Frame(np.asarray(self._expose(jax.random.fold_in(self.key, index), irr)), {"frame_id": index})

    def close(self):
        pass


@pytest.fixture(scope="module")
def measured_response():
    """The virtual projector's (gamma 2.2/2.1/2.3, black 0.002) response, measured."""
    from hw.virtual import VirtualProjector

    cfg, _ = sim_config("smoke")
    proj = VirtualProjector(cfg)
    cam = Photometer(proj, cfg)
    return cfg, calibrate.measure_response(proj, cam, levels=33, frames=2, white_level=cam.white_level)


def test_fitted_lut_linearises_the_virtual_projector(measured_response):
    """After the fitted LUT, the light the virtual projector emits is affine in the linear
    input within 1% of full scale on every channel (measured with sensor noise), and the LUT
    agrees within 1 code (above 2% light) with the ideal one: for each linear value the display
    code whose true normalised light (from the known gamma) is nearest, found by brute force."""
    cfg, resp = measured_response
    lut = calibrate.fit_lut(resp.levels, resp.response)
    assert lut.shape == (4096, 3) and lut.dtype == np.uint8
    assert np.all(np.diff(lut.astype(int), axis=0) >= 0)
    t = np.linspace(0.0, 1.0, 4096)
    emitted = np.asarray(cfg.projector.emit(lut_to_display(np.repeat(t[:, None], 3, 1), lut)))
    for c in range(3):
        a, b = np.polyfit(t, emitted[:, c], 1)
        assert np.max(np.abs(emitted[:, c] - (a * t + b))) / a < 0.01, f"channel {c}"
    light = np.asarray(cfg.projector.emit(np.repeat(np.arange(256)[:, None], 3, 1).astype(np.uint8)))
    light = (light - light[0]) / (light[-1] - light[0])
    ideal = np.argmin(np.abs(light[None, :, :] - t[:, None, None]), axis=1)
    bright = t > 0.02
    assert np.max(np.abs(lut.astype(int) - ideal)[bright]) <= 1
    assert calibrate.predicted_nonlinearity(resp.levels, resp.response, lut) < 0.01
    # Without the LUT (identity) the same projector is far from linear: the test can fail.
    raw_light = np.asarray(cfg.projector.emit(lut_to_display(np.repeat(t[:, None], 3, 1), identity_lut())))
    a, b = np.polyfit(t, raw_light[:, 0], 1)
    assert np.max(np.abs(raw_light[:, 0] - (a * t + b))) / a > 0.1


def test_measure_response_checks_saturation_and_levels(measured_response):
    """A white frame that clips the sensor and level lists that do not span 0..255 are errors."""
    from hw.virtual import VirtualProjector

    cfg, _ = measured_response
    proj = VirtualProjector(cfg)
    cam = Photometer(proj, cfg, noise=False)
    with pytest.raises(ValueError, match="saturates"):
        calibrate.measure_response(proj, cam, levels=3, white_level=1000)
    with pytest.raises(ValueError, match="from 0 to 255"):
        calibrate.measure_response(proj, cam, levels=[0, 128, 250])


def test_pav_is_the_least_squares_monotone_fit():
    """Pool adjacent violators equals a constrained least-squares solve of min ||f - y||^2 with
    f non-decreasing (SLSQP), on noisy samples with violations."""
    rng = np.random.default_rng(5)
    y = np.sort(rng.uniform(0, 1, 9)) + rng.normal(0, 0.15, 9)
    got = calibrate.pav(y)
    cons = [{"type": "ineq", "fun": (lambda f, i=i: f[i + 1] - f[i])} for i in range(len(y) - 1)]
    ref = minimize(
        lambda f: np.sum((f - y) ** 2),
        np.full_like(y, y.mean()),
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-12, "maxiter": 500},
    ).x
    assert np.all(np.diff(got) >= 0)
    np.testing.assert_allclose(got, ref, atol=1e-5)


def test_fit_lut_errors():
    """A flat channel (the camera sees no projector light) and levels not spanning 0..255 are
    errors naming the problem."""
    levels = np.array([0, 128, 255])
    resp = np.array([[1.0, 1.0, 1.0], [2.0, 1.0, 2.0], [3.0, 1.0, 3.0]])
    with pytest.raises(ValueError, match="channel G: the camera sees no more light"):
        calibrate.fit_lut(levels, resp)
    with pytest.raises(ValueError, match="from 0 to 255"):
        calibrate.fit_lut(np.array([0, 100, 200]), resp + np.arange(3)[:, None])


def test_bayer_planes_match_sssjax_raw():
    """The NumPy plane split equals sssjax.raw.split_bayer for every CFA layout."""
    m = np.random.default_rng(2).integers(0, 4096, (6, 8)).astype(np.uint16)
    for cfa in raw.CFA_LAYOUTS:
        np.testing.assert_array_equal(calibrate.bayer_planes(m, cfa), np.asarray(raw.split_bayer(m, cfa=cfa)))


# -- the pyglet window on a virtual X server --------------------------------------------------

SCREEN = (72, 128)  # (height, width) of the virtual screen


def read_xwd(path) -> np.ndarray:
    """The screen of an Xvfb ``-fbdir`` file (XWD, 24-bit TrueColor) as (H, W, 3) uint8."""
    data = open(path, "rb").read()
    f = struct.unpack(">25I", data[:100])
    header, width, height, byte_order, bpp, bpl, ncolors = f[0], f[4], f[5], f[7], f[11], f[12], f[19]
    masks = f[14:17]
    assert bpp == 32 and masks == (0xFF0000, 0x00FF00, 0x0000FF), (bpp, masks)
    px = np.frombuffer(data, np.uint8, count=height * bpl, offset=header + 12 * ncolors).reshape(height, bpl)
    px = px[:, : width * 4].reshape(height, width, 4)
    return px[..., [2, 1, 0]] if byte_order == 0 else px[..., [1, 2, 3]]


@pytest.fixture(scope="module")
def xserver(tmp_path_factory):
    """A virtual X server with one SCREEN-sized 24-bit screen whose memory is a file."""
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("Xvfb not installed (Debian: apt-get install xvfb libgl1-mesa-dri libglx-mesa0)")
    pytest.importorskip("pyglet", reason="pyglet not installed (pip install -e '.[hw]')")
    fbdir = tmp_path_factory.mktemp("xvfb")
    r, w = os.pipe()
    log = open(fbdir / "xvfb.log", "wb")
    proc = subprocess.Popen(
        [
            exe,
            "-displayfd",
            str(w),
            "-screen",
            "0",
            f"{SCREEN[1]}x{SCREEN[0]}x24",
            "-fbdir",
            str(fbdir),
            "-nolisten",
            "tcp",
        ],
        pass_fds=(w,),
        stdout=log,
        stderr=log,
    )
    os.close(w)
    number = b""
    deadline = time.monotonic() + 20
    while not number.endswith(b"\n") and time.monotonic() < deadline:
        ready, _, _ = select.select([r], [], [], 0.5)
        if ready:
            chunk = os.read(r, 16)
            if not chunk:
                break
            number += chunk
    os.close(r)
    if not number.strip():
        proc.kill()
        pytest.skip(f"Xvfb did not start: {(fbdir / 'xvfb.log').read_text()[-500:]}")
    yield {"display": f":{int(number)}", "screen": fbdir / "Xvfb_screen0"}
    proc.terminate()
    proc.wait(10)
    log.close()


@pytest.fixture(scope="module")
def projector(xserver):
    from hw.projector import PygletProjector, list_monitors

    mons = list_monitors(xserver["display"])
    assert len(mons) == 1 and (mons[0].height, mons[0].width) == SCREEN
    p = PygletProjector(SCREEN, geometry=mons[0].geometry, display=xserver["display"])
    yield p
    p.close()


def test_window_shows_random_frames_pixel_exact(projector, xserver):
    """Random 8-bit frames come back exactly from the framebuffer (glReadPixels) and appear
    exactly in the X server's screen memory: no scaling, filtering, dithering or row flip."""
    rng = np.random.default_rng(0)
    for _ in range(3):
        img = rng.integers(0, 256, SCREEN + (3,), dtype=np.uint8)
        projector.show_display(img)
        np.testing.assert_array_equal(projector.read_back(), img)
        np.testing.assert_array_equal(read_xwd(xserver["screen"]), img)


def test_window_applies_the_lut(projector, xserver):
    """show(linear) displays lut[round(v (L - 1)), c] per channel: the LUT is applied at
    display time, pixel for pixel."""
    rng = np.random.default_rng(1)
    lut = np.sort(rng.integers(0, 256, (4096, 3)), axis=0).astype(np.uint8)
    old, projector.lut = projector.lut, lut
    try:
        linear = rng.random(SCREEN + (3,), dtype=np.float32)
        projector.show(linear)
        want = lut_to_display(linear, lut)
        np.testing.assert_array_equal(projector.read_back(), want)
        np.testing.assert_array_equal(read_xwd(xserver["screen"]), want)
        with pytest.raises(ValueError, match="projector image must be"):
            projector.show(linear[:-1])
        with pytest.raises(ValueError, match="NaN"):
            projector.show(np.full(SCREEN + (3,), np.nan, np.float32))
    finally:
        projector.lut = old


def test_window_refuses_a_mismatched_monitor(xserver):
    """A projector shape other than the monitor's, or a monitor that is not there, is a clear
    error naming expected and actual sizes (no window is left open)."""
    from hw.projector import PygletProjector

    with pytest.raises(ProjectorSetupError, match=f"is {SCREEN[1]}x{SCREEN[0]} but the projector shape is 64x48"):
        PygletProjector((48, 64), display=xserver["display"])
    with pytest.raises(ProjectorSetupError, match="no monitor named 'HDMI-9'"):
        PygletProjector(SCREEN, name="HDMI-9", display=xserver["display"])
