"""Faults during acquisition: stale, dropped and incomplete frames, crashes; the settle time.

The virtual rig (hw.virtual) is wrapped by faulty devices that misbehave the way real cameras
do; the runner (hw.runner.acquire) with hw.camera.CheckedCamera must end every run in a session
that equals an uninterrupted one frame for frame (the virtual camera is a pure function of the
plan position, so equality is exact). measure_settle_time is checked against a projector whose
light lags a known time behind show(), on a fake clock.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from hw.calibrate import measure_settle_time
from hw.camera import CheckedCamera
from hw.devices import Frame
from hw.runner import AcquisitionAborted, Rig, acquire
from hw.virtual import VirtualCamera, VirtualProjector
from sssjax import plan as plans, sim
from sssjax.io import images
from sssjax.io.session import Session, SessionWriter
from hw.simulate import relight_pattern_images, session_meta, sim_config


@pytest.fixture(scope="module")
def world():
    """A smoke-size noiseless scene, a short paper plan (2 dot shifts, 1 relight pattern)."""
    cfg, spacing = sim_config("smoke")
    scene = sim.build_scene(jax.random.key(0), "soap", "front", cfg)
    plan = plans.paper_plan(
        cfg.projector_shape, dot_spacing=spacing, dot_shifts=[(0, 0), (spacing // 2,) * 2], relight=["gradient"]
    )
    meta = session_meta(cfg, rig={})
    return {
        "cfg": cfg,
        "scene": scene,
        "plan": plan,
        "meta": meta,
        "patterns": relight_pattern_images(["gradient"], cfg.projector_shape),
    }


def virtual_rig(world, *, fail_after=None):
    proj = VirtualProjector(world["cfg"])
    cam = VirtualCamera(world["scene"], proj, world["cfg"], key=jax.random.key(1), noise=False, fail_after=fail_after)
    return proj, cam


def run(world, out, camera_wrapper=lambda c: c, *, fail_after=None, retries=2):
    proj, cam = virtual_rig(world, fail_after=fail_after)
    checked = CheckedCamera(camera_wrapper(DeviceIds(cam)))
    n = acquire(
        Rig(proj, checked),
        world["plan"],
        SessionWriter(out, world["meta"]),
        pattern_images=world["patterns"],
        retries=retries,
        progress=False,
    )
    return n, checked


def assert_same_session(a, b):
    """Same frame lines in the same order, and identical pixels in every frame file."""
    fa = (a / "frames.jsonl").read_text().splitlines()
    fb = (b / "frames.jsonl").read_text().splitlines()
    assert [json.loads(x) for x in fa] == [json.loads(x) for x in fb]
    for line in fa:
        rel = json.loads(line)["file"]
        np.testing.assert_array_equal(images.read_image(a / rel), images.read_image(b / rel), err_msg=rel)
    assert not list(b.rglob("*.partial.*"))
    Session(b)  # opens and validates


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "session"
    n, checked = run(world, out)
    assert n == len(world["plan"]) and checked.stats["ok"] == n
    return out


# -- faulty devices -------------------------------------------------------------------------


class DeviceIds:
    """Gives the virtual camera a device's frame counter (one id per frame it sends)."""

    def __init__(self, camera):
        self.camera, self.sent = camera, 0

    def capture(self, *, index):
        f = self.camera.capture(index=index)
        self.sent += 1
        return Frame(f.image, {**f.metadata, "frame_id": self.sent, "discarded": 0})

    def close(self):
        self.camera.close()


class Faulty:
    """Misbehaves on chosen calls (0-based): 'stale' hands the previous frame over again,
    'drop' loses a frame in transport (the id jumps), 'short' delivers a truncated image,
    'flag' a frame the camera marked incomplete."""

    def __init__(self, camera, faults):
        self.camera, self.faults, self.calls, self.last = camera, dict(faults), 0, None

    def capture(self, *, index):
        fault = self.faults.get(self.calls)
        self.calls += 1
        if fault == "stale" and self.last is not None:
            return self.last
        if fault == "drop":
            self.camera.sent += 1  # the device sent a frame that never arrived
        f = self.camera.capture(index=index)
        if fault == "short":
            f = Frame(f.image[: f.image.shape[0] // 2], f.metadata)
        elif fault == "flag":
            f = Frame(np.zeros_like(f.image), {**f.metadata, "incomplete": True, "incomplete_reason": "test"})
        self.last = f
        return f

    def close(self):
        self.camera.close()


@pytest.mark.slow
def test_each_fault_kind_is_retried_to_an_identical_session(world, reference, tmp_path):
    """Stale, dropped, truncated and flagged-incomplete frames, alone and right after another
    fault's retry, are each detected and retried, and the session equals the uninterrupted one
    frame for frame."""
    at = {3: "stale", 8: "drop", 9: "stale", 14: "short", 20: "flag", 21: "drop", 27: "short", 33: "stale"}
    n, checked = run(world, tmp_path / "s", lambda c: Faulty(c, at))
    assert n == len(world["plan"])
    assert checked.stats == {"ok": n, "stale": 3, "dropped": 2, "incomplete": 3}
    assert_same_session(reference, tmp_path / "s")


def test_persistent_fault_aborts_resumably(world, reference, tmp_path):
    """A fault that outlasts the retries aborts with a message naming the frame and saying the
    session is resumable; the frames before it are kept, and a healthy rerun completes it to
    the uninterrupted session."""
    bad = {k: "flag" for k in range(8, 11)}
    with pytest.raises(AcquisitionAborted, match=r"failed 3 times .*incomplete.* is resumable"):
        run(world, tmp_path / "s", lambda c: Faulty(c, bad))
    assert len((tmp_path / "s" / "frames.jsonl").read_text().splitlines()) == 8
    n, _ = run(world, tmp_path / "s")
    assert n == len(world["plan"]) - 8
    assert_same_session(reference, tmp_path / "s")


def test_crash_mid_sequence_resumes_to_an_identical_session(world, reference, tmp_path):
    """A camera crash mid-sequence (plus what a killed process leaves: a torn frames.jsonl line
    and a half-written temporary frame) aborts resumably; the rerun captures only the rest and
    the session equals the uninterrupted one."""
    with pytest.raises(AcquisitionAborted, match="injected failure.*resumable"):
        run(world, tmp_path / "s", fail_after=13)
    out = tmp_path / "s"
    with open(out / "frames.jsonl", "a") as f:
        f.write('{"file": "psp/00')
    nxt = world["plan"][13]["file"]
    (out / nxt).parent.mkdir(parents=True, exist_ok=True)
    (out / nxt).with_name("0000.partial.png").write_bytes(b"\x89PNG half")
    n, _ = run(world, out)
    assert n == len(world["plan"]) - 13
    (out / nxt).with_name("0000.partial.png").unlink()  # junk of the dead process is not the runner's
    assert_same_session(reference, out)


def test_mixed_faults_across_a_crash(world, reference, tmp_path):
    """Stale, dropped and incomplete frames before a crash and after the resume still give the
    uninterrupted session."""
    with pytest.raises(AcquisitionAborted):
        run(world, tmp_path / "s", lambda c: Faulty(c, {2: "stale", 4: "drop", 6: "short"}), fail_after=9)
    run(world, tmp_path / "s", lambda c: Faulty(c, {1: "drop", 2: "stale", 5: "flag"}))
    assert_same_session(reference, tmp_path / "s")


# -- settle time ---------------------------------------------------------------------------------


class Clock:
    def __init__(self):
        self.now = 0.0

    def sleep(self, s):
        self.now += s


class LaggyProjector:
    """Its light follows show() only ``lag`` seconds later (on the fake clock)."""

    def __init__(self, shape, clock, lag):
        self.shape, self.clock, self.lag = shape, clock, lag
        self.shown = [(-1e9, np.zeros(shape + (3,), np.uint8))]

    def show_display(self, values):
        self.shown.append((self.clock.now, np.asarray(values)))

    def light(self):
        return [v for t, v in self.shown if t + self.lag <= self.clock.now][-1]

    def close(self):
        pass


class LightMeter:
    """An RGB camera that sees the projector's current light with Gaussian noise."""

    cfa = None

    def __init__(self, projector, noise):
        self.projector, self.noise, self.rng = projector, noise, np.random.default_rng(0)

    def capture(self, *, index):
        light = self.projector.light()[:8, :8].astype(np.float64) / 255.0
        img = 200 + 3000 * light + self.rng.normal(0, self.noise, light.shape)
        return Frame(np.clip(np.round(img), 0, 4095).astype(np.uint16), {"frame_id": index})


@pytest.mark.parametrize("lag, noise, expected", [(0.0, 0.0, 0.0), (0.03, 2.0, 0.035), (0.12, 8.0, 0.15)])
def test_settle_time_is_the_first_delay_past_the_lag(lag, noise, expected):
    """With light lagging show() by ``lag``, the measured settle time is the smallest tried
    delay >= lag; noise sets the tolerance without causing false failures."""
    clock = Clock()
    proj = LaggyProjector((8, 8), clock, lag)
    st = measure_settle_time(proj, LightMeter(proj, noise), sleep=clock.sleep)
    assert st.settle_s == expected
    assert st.rise_error.shape == (len(st.delays), 3)


def test_settle_time_none_when_it_never_settles():
    """A lag longer than every delay tried gives None (and the errors show why)."""
    clock = Clock()
    proj = LaggyProjector((8, 8), clock, 1.0)
    st = measure_settle_time(proj, LightMeter(proj, 1.0), delays=(0.0, 0.1), steady_s=2.0, sleep=clock.sleep)
    assert st.settle_s is None and st.rise_error.min() > 0.9
    with pytest.raises(ValueError, match="non-negative"):
        measure_settle_time(proj, LightMeter(proj, 1.0), delays=(-0.1,), sleep=clock.sleep)
