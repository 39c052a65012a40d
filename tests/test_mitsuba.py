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
from sssjax.io.ground_truth import read_ground_truth  # noqa: E402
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
    ],
)
def test_a_bad_scene_is_named_with_what_was_expected(tmp_path, monkeypatch, scene, message):
    """A scene that is not a known name, not a readable JSON file, names an unknown medium or key,
    or a boundary the path tracer cannot carry the projector's light through (smooth) fails with an
    error naming the file or key and what was expected, before anything is written."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.json").write_text("{objects: ")
    (tmp_path / "medium.json").write_text(json.dumps({"objects": [{"shape": "blob", "medium": "jelly"}]}))
    (tmp_path / "smooth.json").write_text(
        json.dumps({"objects": [{"shape": "blob", "medium": "skin1", "boundary": "smooth"}]})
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
