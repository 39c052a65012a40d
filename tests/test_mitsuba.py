"""The physically based rig (hw/mitsuba_rig.py): sessions from Mitsuba 3 renders, checked against
the renderer's own geometry and against sssjax's decoder. Tiny renders (few samples per pixel)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("mitsuba")

from hw import mitsuba_rig as mr  # noqa: E402
from hw.simulate import sim_config  # noqa: E402
from sssjax.io import images  # noqa: E402
from sssjax.io.ground_truth import read_ground_truth, read_noiseless_frames  # noqa: E402
from sssjax.jobs.decode import run_decode  # noqa: E402


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A smoke-size Mitsuba session of the ``pair`` scene without dots, at 8 spp (seconds)."""
    out = tmp_path_factory.mktemp("mitsuba") / "pair-front"
    mr.simulate_mitsuba(
        out, scene="pair", size="smoke", dots=False, relight=["gradient"], spp=8, truth_spp=8, progress=False
    )
    return out


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_decoded_correspondence_matches_the_renderers_first_hits(session, tmp_path):
    """Decoding the rendered PSP frames gives the correspondence that ``gt/`` computes from the
    renderer's own camera rays projected into the projector (no bias above 0.05 projector px,
    median error < 0.15 px, 95 % of the pixels both call valid within 0.5 px, at 8 spp): the
    projector's pixel grid and orientation in gt/ are Mitsuba's."""
    run_decode(str(session), str(tmp_path / "dec"))
    dec = images.read_image(tmp_path / "dec" / "correspondence.exr")
    valid = images.read_image(tmp_path / "dec" / "mask.png") > 127
    gt = read_ground_truth(session)
    both = valid & gt["lit"]
    assert both.sum() > 0.5 * gt["lit"].sum()
    signed = dec[both] - gt["correspondence"][both]
    err = np.abs(signed)
    assert np.all(np.abs(np.median(signed, 0)) < 0.05)
    assert np.median(err) < 0.15
    assert np.mean(err.max(-1) < 0.5) > 0.95


def test_ground_truth_masks_are_consistent(session):
    """``gt/mask`` (an object's shape id at the first hit, and lit) lies inside ``gt/lit``; both
    objects of the scene are in view and the table around them is lit; the correspondence is
    finite exactly where lit. The footprints are not known to a path tracer: absent."""
    gt = read_ground_truth(session)
    assert not np.any(gt["mask"] & ~gt["lit"])
    assert 0.1 < gt["mask"].mean() < 0.6 and gt["lit"].mean() > 0.8
    assert np.array_equal(np.isfinite(gt["correspondence"][..., 0]), gt["lit"])
    assert gt["footprints"] is None and gt["jacobian"] is None
    assert {"red", "green", "blue", "white", "black", "gradient"} <= set(gt["expected"])


def test_flat_frames_from_one_white_render_equal_direct_renders(session):
    """gt/ builds the red, green and blue expected frames from one white render by the channels'
    independence and linearity; a direct render of the red flat frame agrees with it within the
    Monte Carlo noise (mean over the lit pixels within 3 %, per channel)."""
    info = json.loads((session / "gt" / "gt.json").read_text())
    name, spec = mr.scene_spec("pair")
    cfg, _ = sim_config("smoke")
    renderer = mr.MitsubaRenderer(
        spec, sorted((session / "gt" / "scene").glob("*.ply")), cfg.camera_shape, cfg.projector_shape
    )
    proj = mr.VirtualProjector(cfg)
    import jax

    camera = mr.MitsubaCamera(renderer, proj, cfg, key=jax.random.key(0), gain=info["exposure_gain"], spp=2)
    gt = read_ground_truth(session)
    lit = gt["lit"]
    for name in ("red", "green"):
        col = {"red": (1.0, 0.0, 0.0), "green": (0.0, 1.0, 0.0)}[name]
        proj.show(np.broadcast_to(np.asarray(col, np.float32), tuple(cfg.projector_shape) + (3,)).copy())
        direct = camera.irradiance(proj.emitted, spp=64, seed=7)
        want = gt["expected"][name]
        big = want[lit].mean(0) > 0.02
        rel = np.abs(direct[lit].mean(0) - want[lit].mean(0)) / want[lit].mean(0)
        assert np.all(rel[big] < 0.03), (name, rel)


def test_common_paths_make_every_render_one_linear_map(session):
    """With ``paths = "common"`` every render of a view traces the same light paths, whatever
    seed and sample count it is asked for: renders of two projector images sum to the render of
    their sum (to 1e-5 of the peak), so each capture and ``gt/expected`` sample one fixed transport.
    With independent paths the same sum misses by the Monte Carlo noise (over 1 % of the peak)."""
    cfg, _ = sim_config("smoke")
    meshes = sorted((session / "gt" / "scene").glob("*.ply"))
    rng = np.random.default_rng(0)
    shape = tuple(cfg.projector_shape) + (3,)
    a, b = rng.random(shape, np.float32), (rng.random(shape) > 0.8).astype(np.float32)
    for paths, most in (("common", 1e-5), ("independent", None)):
        _, spec = mr.scene_spec("pair", spp=4, paths=paths)
        r = mr.MitsubaRenderer(spec, meshes, cfg.camera_shape, cfg.projector_shape)
        both = r.render(a + b, spp=4, seed=1)
        err = np.abs(r.render(a, spp=4, seed=2) + r.render(b, spp=16, seed=3) - both).max() / both.max()
        assert err < most if most else err > 1e-2, (paths, err)


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_with_common_paths_a_noiseless_capture_is_the_ground_truth(tmp_path, monkeypatch):
    """A session rendered with common paths and a noiseless RGB sensor: every relight and flat
    frame minus the black frame equals ``gt/expected`` to the sensor's quantisation (1 DN a frame),
    so the truth columns score against the very transport the captures sampled; so does every PSP
    frame against ``gt/noiseless_frames`` (the oracle's input, read from the captures' own renders
    in ``gt/renders``: written again on a resume, they need no render and come out the same);
    ``gt.json`` records the paths and a truth sample count equal to the captures'."""
    from sssjax.io.session import Session

    out = tmp_path / "duo-side"
    kw = dict(scene="duo", view="side", size="smoke", cfa=None, dots=False, noise=False, relight=["checker_8"],
              spp=4, truth_spp=64, paths="common", progress=False, noiseless_frames=True)  # fmt: skip
    mr.simulate_mitsuba(out, **kw)
    first = (out / "gt" / "noiseless_frames.npy").read_bytes()
    (out / "gt" / "noiseless_frames.json").unlink()

    def refuse(*a, **k):
        raise AssertionError("rendered again")

    monkeypatch.setattr(mr.load_mitsuba(), "render", refuse)
    mr.simulate_mitsuba(out, **kw)  # resumed: every frame is there, the noiseless ones come from gt/renders
    assert (out / "gt" / "noiseless_frames.npy").read_bytes() == first
    info = json.loads((out / "gt" / "gt.json").read_text())
    assert info["scene"]["paths"] == "common" and info["scene"]["truth_spp"] == 4
    s, gt = Session(out), read_ground_truth(out)
    black, white = s.black_frame(), s.meta["camera"]["white_level"] - s.meta["camera"]["black_level"]
    recs = [(r["pattern"].split("/")[-1].split(".")[0], r) for r in s.select("relight")]
    recs += [(r["file"].split("/")[-1].split(".")[0], r) for r in s.select("calib")]
    assert {n for n, _ in recs} >= {"red", "green", "blue", "white", "checker_8"}
    noiseless = read_noiseless_frames(out)
    assert sorted(noiseless) == sorted(r["file"] for r in s.select("psp"))
    recs += [(None, r) for r in s.select("psp")]
    for name, rec in recs:
        if name is None:  # a PSP frame against gt/noiseless_frames, black included
            unclipped = noiseless[rec["file"]].max(-1) < 0.99
            diff = s.read(rec) - noiseless[rec["file"]]
            assert np.abs(diff[unclipped]).max() < 1.5 / white, (rec["file"], np.abs(diff[unclipped]).max() * white)
            continue
        unclipped = gt["expected"][name].max(-1) < 0.99  # 4 spp: a few fireflies saturate the sensor
        assert unclipped.mean() > 0.95
        diff = (s.read(rec) - black) - (gt["expected"][name] - gt["expected"]["black"])
        assert np.abs(diff[unclipped]).max() < 2.5 / white, (name, np.abs(diff[unclipped]).max() * white)


def test_projector_pixels_are_boxes(tmp_path):
    """One projector pixel on, seen on the diffuse table: camera pixels whose true correspondence
    lies well inside that pixel's box get its light, those more than a pixel outside get none (the
    projector texture is looked up nearest, not bilinearly)."""
    scene = dict(mr.SCENES["pair"], spp=16)
    scene["objects"] = [dict(shape="sphere", medium="skin1", center=(25, 25), radii=(3, 3, 3))]
    path = tmp_path / "table.json"
    path.write_text(json.dumps(scene))
    _, spec = mr.scene_spec(str(path))
    cfg, _ = sim_config("smoke")
    meshes = mr.write_meshes(tmp_path / "gt", spec, "front")
    r = mr.MitsubaRenderer(spec, meshes, cfg.camera_shape, cfg.projector_shape)
    corr = r.first_hits()["correspondence"]
    img = np.zeros(tuple(cfg.projector_shape) + (3,), np.float32)
    img[20, 30] = 1.0
    out = r.render(img, spp=64, seed=1).mean(-1)
    white = r.render(np.ones_like(img), spp=16, seed=2).mean(-1)
    dx, dy = np.abs(corr[..., 0] - 30), np.abs(corr[..., 1] - 20)
    inside = (dx < 0.4) & (dy < 0.4)
    outside = np.isfinite(dx) & ((dx > 1.5) | (dy > 1.5))
    assert inside.sum() >= 1
    assert np.all(out[inside] > 0.5 * white[inside])
    assert np.all(out[outside] < 0.02 * white[outside] + 1e-6)


@pytest.mark.parametrize(
    "scene, message",
    [
        ("nosuch", "unknown Mitsuba scene 'nosuch'"),
        ("missing.json", "missing.json: no such scene file"),
        ("bad.json", "bad.json: not JSON"),
        ("medium.json", "objects[0].medium: expected one of"),
        ("keys.json", "unknown keys ['colour']"),
        ("smooth.json", "objects[0].boundary: 'smooth' cannot be rendered"),
        ("paths.json", "paths.paths: expected one of .'independent', 'common'., got 'shared'"),
    ],
)
def test_a_bad_scene_is_named_with_what_was_expected(tmp_path, monkeypatch, scene, message):
    """A scene that is not a known name, not a readable JSON file, names an unknown medium or key,
    a boundary the path tracer cannot carry the projector's light through (smooth) or unknown
    ``paths`` fails with an
    error naming the file or key and what was expected, before anything is written."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.json").write_text("{objects: ")
    (tmp_path / "medium.json").write_text(json.dumps({"objects": [{"shape": "blob", "medium": "jelly"}]}))
    (tmp_path / "smooth.json").write_text(
        json.dumps({"objects": [{"shape": "blob", "medium": "skin1", "boundary": "smooth"}]})
    )
    (tmp_path / "paths.json").write_text(
        json.dumps({"objects": [{"shape": "blob", "medium": "skin1"}], "paths": "shared"})
    )
    (tmp_path / "keys.json").write_text(json.dumps({"objects": [{"shape": "blob", "medium": "skin1"}], "colour": 1}))
    with pytest.raises((ValueError, FileNotFoundError), match=message.replace("[", r"\[").replace("]", r"\]")):
        mr.simulate_mitsuba(tmp_path / "out", scene=scene, size="smoke", progress=False)
    assert not (tmp_path / "out").exists()


def test_resuming_with_another_scene_is_refused(session):
    """Rerunning into a session rendered from another scene stops with an error naming gt/gt.json,
    and leaves the session's files as they were."""
    before = {p: p.read_bytes() for p in session.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match=r"gt.json: this session was rendered from another scene \(objects differ\)"):
        mr.simulate_mitsuba(
            session, scene="duo", size="smoke", dots=False, relight=["gradient"], spp=8, truth_spp=8, progress=False
        )
    after = {p: p.read_bytes() for p in session.rglob("*") if p.is_file()}
    assert before == after


def test_noiseless_frames_of_independent_paths_are_refused_before_anything_is_written(tmp_path):
    """Independent paths give no noiseless PSP or dot frames (each capture is its own Monte Carlo
    estimate): asking for them is an error naming ``noiseless_frames`` and the paths, and no
    session folder is made."""
    with pytest.raises(ValueError, match=r"noiseless_frames: .* only known with paths='common' .*'independent'"):
        mr.simulate_mitsuba(tmp_path / "out", scene="pair", size="smoke", noiseless_frames=True, progress=False)
    assert not (tmp_path / "out").exists()


def test_a_session_rendered_before_scenes_had_paths_resumes(session, tmp_path):
    """A session whose ``gt/gt.json`` scene has no ``paths`` (rendered before the field existed)
    drew independent paths: rerunning it with the same scene resumes (no frame is rewritten)
    instead of being refused as another scene."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(session, old)
    info_path = old / "gt" / "gt.json"
    info = json.loads(info_path.read_text())
    del info["scene"]["paths"]
    info_path.write_text(json.dumps(info))
    frames = {p: p.read_bytes() for p in (old / "psp").rglob("*") if p.is_file()}
    mr.simulate_mitsuba(
        old, scene="pair", size="smoke", dots=False, relight=["gradient"], spp=8, truth_spp=8, progress=False
    )
    assert frames and frames == {p: p.read_bytes() for p in (old / "psp").rglob("*") if p.is_file()}


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_a_single_captures_error_splits_into_the_cameras_noise_and_its_demosaic(tmp_path):
    """``experiments/mitsuba_scenes.py``'s floor table on a common-paths RGGB session: the
    capture's squared error against ``gt/expected`` is the sum of the sensor's noise alone and the
    demosaic alone (within 25 %: the two are independent) where the sensor does not saturate, and
    neither part is worse than the whole capture."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import mitsuba_scenes

    mr.simulate_mitsuba(tmp_path / "sessions" / "pair-front", scene="pair", size="smoke", dots=False,
                        relight=["gradient", "checker_8"], spp=16, paths="common", progress=False)  # fmt: skip
    rows = [r for r in mitsuba_scenes.floor_table(tmp_path).splitlines() if r.startswith("| pair/front")]
    assert len(rows) == 2
    for row in rows:
        capture, noise, demosaic = (float(x) for x in row.strip("| ").split(" | ")[3:])
        mse = [10 ** (-db / 10) for db in (capture, noise, demosaic)]
        assert abs(mse[1] + mse[2] - mse[0]) < 0.25 * mse[0], row
        assert min(noise, demosaic) > capture - 0.1, row


def test_a_second_session_of_the_same_view_renders_nothing_from_the_render_cache(tmp_path, monkeypatch):
    """Common-path renders kept in a ``render_cache``: a second session of the same view with
    another sensor (RGB instead of RGGB) renders nothing (Mitsuba's ``render`` would raise), and
    its ``gt/expected`` equals the first session's to the bit. A scene that differs (another
    sample count) does not hit the cache."""
    cache = tmp_path / "cache"
    kw = dict(scene="pair", size="smoke", dots=False, relight=["gradient"], spp=4, paths="common", progress=False)
    mr.simulate_mitsuba(tmp_path / "a", render_cache=cache, **kw)
    mi = mr.load_mitsuba()

    def refuse(*a, **k):
        raise AssertionError("rendered although the cache holds it")

    monkeypatch.setattr(mi, "render", refuse)
    mr.simulate_mitsuba(tmp_path / "b", render_cache=cache, cfa=None, **kw)
    a, b = read_ground_truth(tmp_path / "a")["expected"], read_ground_truth(tmp_path / "b")["expected"]
    assert sorted(a) == sorted(b) and all(np.array_equal(a[n], b[n]) for n in a)
    with pytest.raises(AssertionError, match="rendered although"):
        mr.simulate_mitsuba(tmp_path / "c", render_cache=cache, **{**kw, "spp": 5})
