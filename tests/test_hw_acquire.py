"""`sssjax acquire` end to end (hw.acquire), rig files (hw.rigconfig), rig calibration.

Runs on the virtual rig file (experiments/rigs/virtual.yaml, copied and trimmed to a few dot
shifts): the session must equal `sssjax simulate`'s frame for frame (the trusted peer: same
scene, keys and plan), resume after a crash to the same session, refuse a changed rig, and
stop before capturing when the disk is too small. The virtual scene is built once per module
(``sim.build_scene`` memoised on its arguments, key included).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
import yaml

import hw.acquire as hw_acquire
from hw.acquire import DiskSpaceError, build_plan, check_disk_space, run_acquire
from hw.rigconfig import RigConfigError, load_rig_config, parse_rig_config, update_calibration
from hw.runner import AcquisitionAborted
from sssjax import sim
from sssjax.io import images
from sssjax.io.session import Session
from hw.simulate import sim_config, simulate

RIGS = Path(__file__).resolve().parent.parent / "experiments" / "rigs"


@pytest.fixture(scope="module", autouse=True)
def shared_scene():
    """Memoise sim.build_scene (for simulate() and the virtual rig alike) within this module."""
    cache = {}
    real = sim.build_scene

    def build(key, preset, view, config):
        k = (bytes(np.asarray(jax.random.key_data(key))), preset, view, config)
        if k not in cache:
            cache[k] = real(key, preset, view, config)
        return cache[k]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sim, "build_scene", build)
        yield


def rig_file(tmp_path: Path, **changes) -> Path:
    """virtual.yaml with two dot shifts and two relight patterns (and ``changes`` per section)."""
    data = yaml.safe_load((RIGS / "virtual.yaml").read_text())
    spacing = sim_config(data["virtual"]["size"])[1]
    data["plan"] = {"dot_shifts": [[0, 0], [spacing // 2, spacing // 2]], "relight": ["gradient", "red_white"]}
    for section, values in changes.items():
        data.setdefault(section, {}).update(values)
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def frames_of(session: Path) -> list[dict]:
    return [json.loads(l) for l in (session / "frames.jsonl").read_text().splitlines()]


def assert_same_frames(a: Path, b: Path) -> None:
    fa, fb = frames_of(a), frames_of(b)
    assert fa == fb
    for rec in fa:
        np.testing.assert_array_equal(
            images.read_image(a / rec["file"]), images.read_image(b / rec["file"]), err_msg=rec["file"]
        )


@pytest.fixture(scope="module")
def acquired(tmp_path_factory):
    """The paper plan captured on the virtual rig file, uninterrupted."""
    tmp = tmp_path_factory.mktemp("acq")
    rig = rig_file(tmp)
    res = run_acquire(rig, "paper", tmp / "session", progress=False)
    return rig, res


@pytest.mark.slow
def test_virtual_rig_session_equals_sssjax_simulate(acquired, tmp_path):
    """`acquire` on the virtual rig file writes a valid session identical, frame for frame, to
    `sssjax simulate` with the same object, seed and plan; session.json records the rig."""
    rig, res = acquired
    cfg = load_rig_config(rig)
    assert res.captured == res.total == len(frames_of(res.session))
    assert res.checks["stale"] == res.checks["dropped"] == res.checks["incomplete"] == 0
    ref = simulate(
        tmp_path / "sim",
        preset="soap",
        view="front",
        seed=0,
        size="smoke",
        cfa="RGGB",
        dot_shifts=cfg.plan.dot_shifts,
        relight=cfg.plan.relight,
        noise=True,
        progress=False,
    )
    assert_same_frames(ref, res.session)
    s = Session(res.session)
    counts = {q: len(s.select(q)) for q in ("black", "calib", "psp", "dots", "relight")}
    assert counts == {"black": 32, "calib": 4, "psp": len(s.select("psp")), "dots": 2, "relight": 2}
    rig_meta = s.meta["rig"]
    assert rig_meta["name"] == "virtual-smoke" and rig_meta["plan"] == "paper"
    assert rig_meta["rig_sha256"] == hashlib.sha256(rig.read_bytes()).hexdigest()
    assert rig_meta["lut"]["source"] == "virtual exact inverse" and len(rig_meta["lut"]["sha256"]) == 64
    assert rig_meta["versions"]["sssjax"]


def test_resume_after_a_crash_gives_the_same_session(acquired, tmp_path, monkeypatch):
    """A crash mid-acquisition aborts resumably; running the same command again captures only
    the missing frames and the session equals the uninterrupted one."""
    from hw.virtual import VirtualCamera

    rig, ref = acquired
    real = VirtualCamera.capture
    calls = {"n": 0}

    def crashing(self, *, index):
        calls["n"] += 1
        if calls["n"] > 11:
            raise OSError("camera unplugged")
        return real(self, index=index)

    monkeypatch.setattr(VirtualCamera, "capture", crashing)
    with pytest.raises(AcquisitionAborted, match="camera unplugged.*resumable"):
        run_acquire(rig, "paper", tmp_path / "s", progress=False)
    assert len(frames_of(tmp_path / "s")) == 11
    monkeypatch.setattr(VirtualCamera, "capture", real)
    res = run_acquire(rig, "paper", tmp_path / "s", progress=False)
    assert res.captured == ref.total - 11
    assert_same_frames(ref.session, tmp_path / "s")


def test_resume_refuses_a_changed_rig_or_no_resume(acquired, tmp_path):
    """Resuming into a session captured with another scene (or exposure, LUT...) is refused
    naming the setting; with resume=False an existing session is never touched."""
    rig, ref = acquired
    other = rig_file(tmp_path, virtual={"seed": 1})
    with pytest.raises(RigConfigError, match="captured with rig virtual=.*'seed': 0"):
        run_acquire(other, "paper", ref.session, progress=False)
    with pytest.raises(FileExistsError, match="already holds a session"):
        run_acquire(rig, "paper", ref.session, resume=False, progress=False)
    with pytest.raises(ValueError, match="unknown plan 'full'"):
        run_acquire(rig, "full", tmp_path / "x", progress=False)


def test_disk_space_is_checked_before_capturing(acquired, tmp_path, monkeypatch):
    """With less free space than the frames to capture need (plus margin), acquire stops before
    the first frame with an error giving both sizes."""
    rig, _ = acquired
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**12, 10**12 - 1000, 1000))
    with pytest.raises(DiskSpaceError, match=r"0.00 GiB free, but the frames still to capture take about"):
        run_acquire(rig, "paper", tmp_path / "s", progress=False)
    assert not (tmp_path / "s" / "frames.jsonl").exists()


def test_check_disk_space_margin(tmp_path, monkeypatch):
    """The check passes with needed * 1.1 + 64 MiB free and fails just below; a folder that does
    not exist yet is judged by its nearest existing parent."""
    need = 10 * 2**20
    want = int(need * 1.1) + 64 * 2**20
    for free, ok in ((want, True), (want - 1, False)):
        monkeypatch.setattr(shutil, "disk_usage", lambda p, f=free: shutil._ntuple_diskusage(f, 0, f))
        if ok:
            assert check_disk_space(tmp_path / "a" / "b", need) == free
        else:
            with pytest.raises(DiskSpaceError):
                check_disk_space(tmp_path / "a" / "b", need)


@pytest.mark.slow
def test_plans_from_the_paper_rig_file():
    """On the paper's rig (1920x1080): 'paper' is 2 black, 4 calibration, 54 PSP, 55 x 55 dots
    and 3 relight frames; 'view' the same without the dots; 'psp' only the 54 PSP; 'quick' 1
    black, 4 calib, 54 PSP, 4 dots, 1 relight; the relight patterns are projector-sized."""
    cfg = load_rig_config(RIGS / "example_rig.yaml")
    shape = cfg.projector.shape
    assert shape == (1080, 1920)

    def counts(plan):
        out = {}
        for r in plan:
            out[r["sequence"]] = out.get(r["sequence"], 0) + 1
        return out

    plan, pats = build_plan("paper", cfg, shape)
    assert counts(plan) == {"black": 32, "calib": 4, "psp": 54, "dots": 3025, "relight": 3}
    assert sorted(pats) == ["gradient", "green_white", "red_white"] and pats["gradient"].shape == (1080, 1920, 3)
    plan, pats = build_plan("view", cfg, shape)
    assert counts(plan) == {"black": 32, "calib": 4, "psp": 54, "relight": 3} and sorted(pats) == sorted(
        cfg.plan.relight
    )
    plan, pats = build_plan("psp", cfg, shape)
    assert counts(plan) == {"psp": 54} and pats == {}
    plan, pats = build_plan("quick", cfg, shape)
    assert counts(plan) == {"black": 1, "calib": 4, "psp": 54, "dots": 4, "relight": 1}
    assert [r["shift"] for r in plan if r["sequence"] == "dots"] == [[0, 0], [0, 27], [27, 0], [27, 27]]


# -- rig files -------------------------------------------------------------------------------------

GOOD = """
projector: {backend: pyglet, width: 1920, height: 1080, monitor: HDMI-1}
camera: {backend: harvesters, serial: 1234, pixel_format: BayerRG12p, exposure_us: 20000}
"""


@pytest.mark.parametrize(
    "text, message",
    [
        ("projector: {backend: dlp}\ncamera: {backend: virtual}", "projector.backend: must be one of"),
        ("projector: {backend: virtual}", "camera: is required"),
        (GOOD + "camra: {}", "camra: unknown key"),
        (GOOD.replace("exposure_us: 20000", "exposure_us: fast"), "camera.exposure_us: must be a number"),
        (GOOD.replace("exposure_us: 20000", "exposure: 20000"), "camera.exposure: unknown key"),
        (GOOD.replace("width: 1920, ", ""), "projector.width: is required for the pyglet projector"),
        (GOOD.replace("BayerRG12p", "YUV8"), "camera.pixel_format: pixel format 'YUV8' is not supported"),
        (
            GOOD.replace("monitor: HDMI-1", "monitor: {geometry: [0, 0, 10]}"),
            "projector.monitor.geometry: geometry must be",
        ),
        (GOOD.replace("harvesters", "virtual"), "use both virtual backends or neither"),
        (
            "projector: {backend: pyglet, width: 8, height: 8}\ncamera: {backend: tethered, command: 'true'}",
            "camera.folder: is required for the tethered camera",
        ),
        (GOOD + "acquisition: {retries: -1}", "acquisition.retries: must be >= 0"),
        (GOOD + "plan: {dot_spacing: 10, dot_shifts: [[0, 12]]}", "plan.dot_shifts: shift \\[0, 12\\] is outside"),
        (GOOD + "plan: {dot_shifts: [[0]]}", "plan.dot_shifts: must be a list of"),
        (GOOD + "plan: {steps: 100000}", "plan.steps: must be <= 32, got 100000"),
        (GOOD + "plan: {dot_spacing: 5000}", "plan.dot_spacing: must be <= 256"),
        (GOOD + "acquisition: {black_frames: 100000}", "acquisition.black_frames: must be <= 1024"),
        (
            "projector: {backend: virtual}\ncamera: {backend: virtual}\nvirtual: {object: teapot}",
            "virtual.object: must be one of",
        ),
        (GOOD + "virtual: {object: soap}", "virtual: only applies to the virtual backends"),
        ("projector: [1, 2]\ncamera: {backend: virtual}", "projector must be a mapping"),
        (GOOD + "calibration: {settle_s: -1}", "calibration.settle_s: must be >= 0"),
    ],
)
def test_bad_rig_files_name_the_key(tmp_path, text, message):
    """Each malformed rig file is a RigConfigError naming the file and the dotted key."""
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    with pytest.raises(RigConfigError, match=message) as e:
        load_rig_config(path)
    assert str(path) in str(e.value)


def test_rig_file_syntax_and_missing(tmp_path):
    """Broken YAML and a missing file are errors naming the file."""
    (tmp_path / "bad.yaml").write_text("projector: {backend: pyglet\n")
    with pytest.raises(RigConfigError, match="bad.yaml: not valid YAML"):
        load_rig_config(tmp_path / "bad.yaml")
    with pytest.raises(RigConfigError, match="rig file not found"):
        load_rig_config(tmp_path / "none.yaml")


def test_rig_file_values_and_defaults(tmp_path):
    """Values are converted (serials to strings, geometry strings to tuples, relative paths to
    the rig's folder), and settle time / black level fall back to the calibration block."""
    text = GOOD.replace("monitor: HDMI-1", "monitor: {name: HDMI-1, geometry: '1920x1080+1920+0'}, lut: l.npy")
    text += "calibration: {settle_s: 0.12, black: [{exposure_us: 20000, level: [1, 2, 3, 4]}]}\n"
    path = tmp_path / "r.yaml"
    path.write_text(text)
    cfg = load_rig_config(path)
    assert cfg.camera.serial == "1234" and cfg.projector.monitor_geometry == (1920, 0, 1920, 1080)
    assert cfg.projector.lut == tmp_path / "l.npy" and cfg.lut_path == tmp_path / "l.npy"
    assert cfg.settle_s == 0.12 and cfg.calibrated_black_level(20100.0) == [1.0, 2.0, 3.0, 4.0]
    assert cfg.calibrated_black_level(5000.0) is None and cfg.camera.trigger == "auto"
    assert parse_rig_config(yaml.safe_load(GOOD)).settle_s == 0.1  # uncalibrated real rig
    json.dumps(cfg.to_dict())


def test_update_calibration_rewrites_only_its_block(tmp_path):
    """update_calibration merges into the calibration block and keeps every other line and
    comment byte for byte, whether the block exists or not; an invalid value is refused and the
    file left as it was."""
    path = tmp_path / "rig.yaml"
    head = "# my rig\n" + GOOD.strip() + "  # the camera\n\n"
    tail = "# after the block\nacquisition:\n  retries: 3  # keep\n"
    path.write_text(head + tail)
    update_calibration(path, {"settle_s": 0.2, "black": [{"exposure_us": 20000.0, "level": np.array([1.5, 2.0])}]})
    text = path.read_text()
    assert text.startswith(head + tail)
    update_calibration(path, {"lut": "rig.lut.npy"})
    cfg = load_rig_config(path)
    assert cfg.calibration["settle_s"] == 0.2 and cfg.calibration["lut"] == "rig.lut.npy"
    assert cfg.acquisition.retries == 3 and path.read_text().startswith(head + tail)
    before = path.read_text()
    with pytest.raises(RigConfigError, match="calibration.settle_s"):
        update_calibration(path, {"settle_s": -1.0})
    assert path.read_text() == before
    # A block in the middle is replaced in place; what follows it stays.
    path.write_text(head + "calibration:\n  settle_s: 0.5\n  old: 1\n" + tail)
    update_calibration(path, {"settle_s": 0.3})
    text = path.read_text()
    assert text.startswith(head) and text.endswith(tail) and load_rig_config(path).calibration["old"] == 1


# -- calibration of the virtual rig -------------------------------------------------------------


def test_calibrate_the_virtual_rig_then_acquire_with_its_lut(tmp_path):
    """hw.calibrate on the virtual rig fits a LUT through the simulated scene (ambient light,
    cross-talk, sensor) that linearises the virtual projector within 2%, finds a zero settle
    time, black frames above the sensor's black level, stores all in the rig file; the next
    acquisition uses that LUT and records its hash and the calibration."""
    from hw.calibrate import run_calibrate
    from hw.projector import load_lut, lut_to_display

    rig = rig_file(tmp_path)
    res = run_calibrate(rig, levels=17, delays=(0.0, 0.001), repeats=1, steady_s=0.0, black_frames=2, progress=False)
    cfg = load_rig_config(rig)
    assert cfg.calibration["lut"] == "rig.lut.npy" and cfg.lut_path == tmp_path / "rig.lut.npy"
    assert cfg.settle_s == 0.0 and res["settle"]["settle_s"] == 0.0
    black = cfg.calibration["black"][0]["level"]
    assert len(black) == 4 and all(256 <= b < 300 for b in black)
    lut = load_lut(cfg.lut_path)
    sim_cfg, _ = sim_config("smoke")
    t = np.linspace(0, 1, 4096)
    light = np.asarray(sim_cfg.projector.emit(lut_to_display(np.repeat(t[:, None], 3, 1), lut)))
    for c in range(3):
        a, b = np.polyfit(t, light[:, c], 1)
        assert np.max(np.abs(light[:, c] - (a * t + b))) / a < 0.02
    out = run_acquire(rig, "psp", tmp_path / "s", progress=False)
    meta = Session(out.session).meta["rig"]
    assert meta["lut"]["sha256"] == hashlib.sha256(np.ascontiguousarray(lut).tobytes()).hexdigest()
    assert meta["calibration"]["settle_s"] == 0.0 and meta["plan"] == "psp"


# -- the CLI verb ----------------------------------------------------------------------------


def test_acquire_verb_parses_and_reports(tmp_path, monkeypatch, capsys):
    """add_acquire_parser adds `acquire --rig --plan --out`; its function runs run_acquire with
    those arguments and prints where the session went; errors exit with a message, and an
    aborted run says how to resume."""
    parser = argparse.ArgumentParser(prog="sssjax")
    hw_acquire.add_acquire_parser(parser.add_subparsers(dest="verb", required=True))
    args = parser.parse_args(["acquire", "--rig", "r.yaml", "--plan", "quick", "--out", str(tmp_path / "o")])
    seen = {}

    def fake(rig, plan, out, *, resume, progress):
        seen.update(rig=rig, plan=plan, out=out, resume=resume)
        return hw_acquire.AcquireResult(Path(out), 5, 7, {"stale": 1, "dropped": 0, "incomplete": 0})

    monkeypatch.setattr(hw_acquire, "run_acquire", fake)
    args.func(args)
    assert seen == {"rig": "r.yaml", "plan": "quick", "out": str(tmp_path / "o"), "resume": True}
    assert "acquired 5 frames now, 7 in the plan" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        parser.parse_args(["acquire", "--rig", "r", "--plan", "everything", "--out", "o"])

    def aborted(*a, **k):
        raise AcquisitionAborted("frame psp/0001.png failed")

    monkeypatch.setattr(hw_acquire, "run_acquire", aborted)
    with pytest.raises(SystemExit, match="rerun the same command to resume"):
        args.func(args)
