"""The sssjax-session/1 format: reading, validation, crash-safe writing (sssjax.io.session)."""

import json

import numpy as np
import pytest

from sssjax import plan as plans
from sssjax.io import images
from sssjax.io.session import Session, SessionError, SessionWriter

META = {
    "format": "sssjax-session/1",
    "camera": {"height": 8, "width": 10, "cfa": None, "black_level": 0, "white_level": 65535},
    "projector": {"height": 8, "width": 8},
    "rig": {"backend": "test", "extra": [1, 2]},
}


def make_session(root, *, periods=(4.0, 8.0), steps=3):
    w = SessionWriter(root, META)
    rng = np.random.default_rng(0)
    for i, rec in enumerate(r for r in plans.psp_records((8, 8), kind="classic") if r["period"] in periods):
        w.write_frame(rec, rng.integers(0, 65535, (8, 10, 3), dtype=np.uint16))
    return w


def test_roundtrip_keeps_values_and_unknown_keys(tmp_path):
    """Frames written by the writer read back normalised by the levels, and unknown keys in
    session.json and frames.jsonl survive."""
    w = SessionWriter(tmp_path / "s", META)
    img = np.arange(8 * 10 * 3, dtype=np.uint16).reshape(8, 10, 3) * 100
    w.write_frame({"sequence": "black", "file": "black/0000.png", "note": "kept"}, img)
    s = Session(tmp_path / "s")
    assert s.meta["rig"]["extra"] == [1, 2]
    assert s.frames[0]["note"] == "kept"
    np.testing.assert_allclose(s.read(s.frames[0]), img / 65535.0, atol=1e-7)
    assert not list((tmp_path / "s").rglob("*.partial.*"))


def test_torn_last_line_is_dropped_and_truncated_on_resume(tmp_path):
    """A crash mid-append leaves a torn last line: readers ignore it, and a resuming writer cuts
    it off before appending, so the file stays valid JSONL."""
    make_session(tmp_path / "s")
    fpath = tmp_path / "s" / "frames.jsonl"
    n = len(Session(tmp_path / "s").frames)
    with open(fpath, "a") as f:
        f.write('{"sequence": "black", "file": "bla')
    assert len(Session(tmp_path / "s").frames) == n
    w = SessionWriter(tmp_path / "s", META)
    w.write_frame({"sequence": "black", "file": "black/0000.png"}, np.zeros((8, 10, 3), np.uint16))
    lines = fpath.read_text().splitlines()
    assert len(lines) == n + 1 and all(json.loads(l) for l in lines)


def test_duplicate_frame_refused_and_damaged_frame_rewritten(tmp_path):
    """Writing a frame that is already recorded is an error (no duplicates); a frame whose file
    was damaged counts as not done and is rewritten without a second line."""
    w = make_session(tmp_path / "s")
    rec = plans.psp_records((8, 8), kind="classic")[0]
    with pytest.raises(SessionError, match="duplicate"):
        w.write_frame(rec, np.zeros((8, 10, 3), np.uint16))
    (tmp_path / "s" / rec["file"]).write_bytes(b"\x89PNG broken")
    w2 = SessionWriter(tmp_path / "s", META)
    assert not w2.has(rec["file"])
    w2.write_frame(rec, np.zeros((8, 10, 3), np.uint16))
    files = [json.loads(l)["file"] for l in (tmp_path / "s" / "frames.jsonl").read_text().splitlines()]
    assert files.count(rec["file"]) == 1


def test_writer_refuses_to_mix_sessions(tmp_path):
    """A writer opened on a folder holding a different camera refuses instead of overwriting."""
    make_session(tmp_path / "s")
    other = json.loads(json.dumps(META))
    other["camera"]["width"] = 12
    with pytest.raises(SessionError, match="refusing to mix"):
        SessionWriter(tmp_path / "s", other)
    assert json.loads((tmp_path / "s" / "session.json").read_text())["camera"]["width"] == 10


def test_missing_frame_file(tmp_path):
    """A frame listed in frames.jsonl whose file is gone is an error naming the file."""
    make_session(tmp_path / "s")
    (tmp_path / "s" / "psp" / "0001.png").unlink()
    with pytest.raises(SessionError, match="0001.png: missing"):
        Session(tmp_path / "s")


def test_incomplete_schedule(tmp_path):
    """A PSP period missing one of its steps is an inconsistent schedule, named in the error."""
    make_session(tmp_path / "s")
    lines = (tmp_path / "s" / "frames.jsonl").read_text().splitlines()
    (tmp_path / "s" / "frames.jsonl").write_text("\n".join(lines[1:]) + "\n")
    with pytest.raises(SessionError, match="period 4 has steps \\[1, 2\\]"):
        Session(tmp_path / "s")


def test_truncated_file(tmp_path):
    """A truncated image file is a clear error naming it."""
    make_session(tmp_path / "s")
    p = tmp_path / "s" / "psp" / "0000.png"
    p.write_bytes(p.read_bytes()[:60])
    s = Session(tmp_path / "s")
    with pytest.raises(ValueError, match="0000.png"):
        s.read(s.frames[0])


def test_wrong_shape(tmp_path):
    """A frame of a different shape than the camera is an error naming the file and shapes."""
    make_session(tmp_path / "s")
    images.write_image(tmp_path / "s" / "psp" / "0002.png", np.zeros((8, 9, 3), np.uint16))
    s = Session(tmp_path / "s")
    with pytest.raises(SessionError, match=r"0002.png: expected an RGB frame of shape \(8, 10, 3\), got \(8, 9, 3\)"):
        s.psp_stack("x")


def test_unknown_format_version(tmp_path):
    """An unknown format version is refused, naming session.json and the version."""
    make_session(tmp_path / "s")
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    meta["format"] = "sssjax-session/9"
    (tmp_path / "s" / "session.json").write_text(json.dumps(meta))
    with pytest.raises(SessionError, match="unknown format version 'sssjax-session/9'"):
        Session(tmp_path / "s")


def test_nan_pixels(tmp_path):
    """A float frame with NaN pixels is an error naming the file; the writer refuses to write one."""
    w = SessionWriter(tmp_path / "s", META)
    bad = np.zeros((8, 10, 3), np.float32)
    bad[1, 1, 1] = np.nan
    with pytest.raises(SessionError, match="NaN"):
        w.write_frame({"sequence": "black", "file": "black/0000.exr"}, bad)
    assert not (tmp_path / "s" / "black" / "0000.exr").exists()
    (tmp_path / "s" / "black").mkdir(exist_ok=True)
    images.write_image(tmp_path / "s" / "black" / "0001.exr", bad)
    with open(tmp_path / "s" / "frames.jsonl", "a") as f:
        f.write(json.dumps({"sequence": "black", "file": "black/0001.exr"}) + "\n")
    s = Session(tmp_path / "s")
    with pytest.raises(SessionError, match="0001.exr: frame has NaN"):
        s.read(s.frames[-1])


def test_bad_lines_and_paths(tmp_path):
    """A malformed line before the last, a line without keys its sequence needs, or a path
    escaping the session are errors naming the line."""
    make_session(tmp_path / "s")
    f = tmp_path / "s" / "frames.jsonl"
    good = f.read_text()
    f.write_text("not json\n" + good)
    with pytest.raises(SessionError, match="line 1 is not a JSON object"):
        Session(tmp_path / "s")
    f.write_text(good + json.dumps({"sequence": "dots", "file": "dots/a.png"}) + "\n")
    with pytest.raises(SessionError, match="lacks \\['spacing', 'shift'\\]"):
        Session(tmp_path / "s")
    f.write_text(good + json.dumps({"sequence": "black", "file": "../x.png"}) + "\n")
    with pytest.raises(SessionError, match="relative path inside"):
        Session(tmp_path / "s")


def test_raw_mosaic_session_and_rawpy_errors(tmp_path):
    """A cfa session reads 2-D mosaics through the raw pipeline into RGB; an unreadable camera
    raw file is a clear error naming it."""
    meta = json.loads(json.dumps(META))
    meta["camera"].update(cfa="RGGB", black_level=64, white_level=4095)
    w = SessionWriter(tmp_path / "s", meta)
    w.write_frame({"sequence": "black", "file": "black/0000.png"}, np.full((8, 10), 64 + 4031 // 2, np.uint16))
    s = Session(tmp_path / "s")
    rgb = s.read(s.frames[0])
    assert rgb.shape == (8, 10, 3)
    np.testing.assert_allclose(rgb, 2015 / 4031, atol=1e-4)
    (tmp_path / "bad.dng").write_bytes(b"not a raw file at all")
    with pytest.raises(images.ImageReadError, match="bad.dng: rawpy cannot read"):
        images.read_image(tmp_path / "bad.dng")


def test_black_above_white_refused(tmp_path):
    """black_level >= white_level in session.json is refused naming both."""
    meta = json.loads(json.dumps(META))
    meta["camera"].update(black_level=5000, white_level=4095)
    with pytest.raises(SessionError, match="black_level 5000 must be below white_level 4095"):
        SessionWriter(tmp_path / "s", meta)


def test_projector_pixels_are_bilinear_or_box(tmp_path):
    """session.json's projector.pixels is read back ("bilinear" when absent, "box" when said) and
    any other value is refused naming the key and the choices, before the folder is created."""
    meta = json.loads(json.dumps(META))
    assert Session(_write_empty(tmp_path / "a", meta)).projector_pixels == "bilinear"
    meta["projector"]["pixels"] = "box"
    assert Session(_write_empty(tmp_path / "b", meta)).projector_pixels == "box"
    meta["projector"]["pixels"] = "gaussian"
    with pytest.raises(SessionError, match=r"projector.pixels: expected one of \('bilinear', 'box'\), got 'gaussian'"):
        SessionWriter(tmp_path / "c", meta)
    assert not (tmp_path / "c").exists()


def _write_empty(root, meta):
    SessionWriter(root, meta)
    return root
