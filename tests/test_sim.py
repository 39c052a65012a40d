"""The virtual rig: ground truth, rendering through splat, decoding accuracy, resume, determinism."""

import filecmp
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hw.runner import AcquisitionAborted
from sssjax import patterns, sim, splat
from sssjax.io.session import Session
from sssjax.jobs.decode import decode_session
from hw.simulate import read_ground_truth, sim_config, simulate

from conftest import SMOKE_SHIFTS


def test_dot_frames_equal_splat_of_dot_pattern(rgb_session):
    """A dot frame captured by the runner (noiseless) equals splat of the emitted dot pattern
    through the ground-truth footprints, plus ambient and cross-talk, to 12-bit quantisation."""
    gt = read_ground_truth(rgb_session)
    cfg, _ = sim_config("smoke", cfa=None)
    s = Session(rgb_session)
    rec = s.select("dots")[1]
    dots = patterns.dot_grid(*cfg.projector_shape, spacing=rec["spacing"], shift=rec["shift"])
    proj = np.repeat(dots[..., None], 3, -1)
    from hw.virtual import VirtualProjector

    vp = VirtualProjector(cfg)
    vp.show(proj)
    weights = splat.sample_projector(jnp.asarray(vp.emitted), jnp.asarray(gt["correspondence"]), fill=0.0)
    tiles = jnp.asarray(np.asarray(gt["footprints"]))
    img = splat.splat(tiles, weights) + cfg.ambient * jnp.asarray(gt["albedo"])
    img = np.asarray(img @ jnp.asarray(cfg.crosstalk).T)
    got = s.read(rec)
    lsb = 1.0 / (cfg.sensor.white_level - cfg.sensor.black_level)
    assert np.abs(got - np.clip(img, 0, None)).max() <= 0.6 * lsb


def test_ground_truth_footprints_conserve_energy(rgb_session):
    """Each lit pixel's footprint sums per channel to E * albedo (energy conservation of the
    model), unlit pixels have zero footprints."""
    gt = read_ground_truth(rgb_session)
    cfg, _ = sim_config("smoke", cfa=None)
    f = np.asarray(gt["footprints"])
    sums = f.sum(axis=(2, 3))
    energy = np.where(gt["lit"], gt["jacobian"], 0) * cfg.exposure_gain / cfg.projector_density
    np.testing.assert_allclose(sums, energy[..., None] * gt["albedo"], rtol=1e-4, atol=1e-6)
    assert np.all(f[~gt["lit"]] == 0)


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_silhouette_cuts_the_subsurface_light_outside_the_object():
    """With ``SimConfig.silhouette``, no object pixel's light lands 3 px or more outside the
    object (6 % of it does without), no footprint gains light, and the table's footprints are
    unchanged."""
    import dataclasses

    from scipy import ndimage

    from sssjax.sim.footprints import exit_mask

    cfg, _ = sim_config("smoke", cfa=None)
    f = {}
    for cut in (False, True):
        scene = sim.build_scene(jax.random.key(0), "soap", "front", dataclasses.replace(cfg, silhouette=cut))
        f[cut], m = np.asarray(scene.footprints), np.asarray(scene.object_mask)
    far = np.asarray(exit_mask(jnp.asarray(~ndimage.binary_dilation(m, iterations=3)), f[True].shape[0]))

    def far_fraction(fp):
        return (fp * far[..., None]).sum((0, 1, 4))[m].sum() / fp.sum((0, 1, 4))[m].sum()

    assert far_fraction(f[False]) > 0.03 and far_fraction(f[True]) < 1e-6
    assert np.all(f[True] <= f[False] + 1e-9)
    np.testing.assert_array_equal(f[True][:, :, ~m], f[False][:, :, ~m])


@pytest.mark.slow
def _dense_transport(fp_om: np.ndarray) -> np.ndarray:
    """Brute force: the ``(C, H W, H W)`` matrix ``T[y, x]`` of offset-major footprints, entry
    by entry (``y = x + t - K//2``, dropped past the image)."""
    k, _, h, w, c = fp_om.shape
    t = np.zeros((c, h * w, h * w))
    for ty in range(k):
        for tx in range(k):
            for y in range(h):
                ry = y + ty - k // 2
                if not 0 <= ry < h:
                    continue
                for x in range(w):
                    rx = x + tx - k // 2
                    if 0 <= rx < w:
                        t[:, ry * w + rx, y * w + x] += fp_om[ty, tx, y, x]
    return t


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_the_reciprocal_transport_is_symmetric_per_unit_entering_light():
    """With ``SimConfig.reciprocal``, the transport per unit entering light, ``S = T D_e^-1``, is
    symmetric between lit pixels (``S[y, x] = S[x, y]``, the brute-force matrix of the
    footprints), the view sends out about the light of the default's (``E`` times the albedo,
    within 25 %), and the default transport (each footprint from its own material) is far from symmetric there."""
    import dataclasses

    cfg, _ = sim_config("smoke", cfa=None)
    cfg = dataclasses.replace(cfg, camera_shape=(24, 24), projector_shape=(24, 24))
    energy = None
    asym = {}
    for rec in (False, True):
        scene = sim.build_scene(jax.random.key(0), "printed", "front", dataclasses.replace(cfg, reciprocal=rec))
        lit = np.asarray(scene.lit).ravel()
        energy = np.where(lit, np.asarray(scene.jacobian).ravel(), 0) * cfg.exposure_gain / cfg.projector_density
        t = _dense_transport(np.asarray(scene.footprints))
        s = t[:, lit][:, :, lit] / energy[lit][None, None, :]
        asym[rec] = np.linalg.norm(s - np.swapaxes(s, 1, 2)) / np.linalg.norm(s)
        if rec:
            np.testing.assert_allclose(s, np.swapaxes(s, 1, 2), rtol=1e-5, atol=1e-6 * s.max())
            sent = (energy[:, None] * np.asarray(scene.albedo).reshape(-1, 3)).sum()  # the default's light
            assert 0.8 < t.sum() / sent < 1.25, t.sum() / sent
    assert asym[False] > 0.05 and asym[True] < 1e-5


def test_an_unknown_transport_is_refused(tmp_path):
    """``simulate(transport=...)`` and ``config sim.transport`` outside ``TRANSPORTS``, and a
    ``config sim.silhouette`` that is not a bool, are refused with an error naming the argument and
    what it expects, before a session folder is written."""
    import ml_collections

    from hw.simulate import simulate_views

    with pytest.raises(ValueError, match=r"transport='rows': expected one of \['columns', 'reciprocal'\]"):
        simulate(tmp_path / "s", preset="soap", size="smoke", transport="rows")
    config = ml_collections.ConfigDict({"sim": {"transport": "rows", "dot_stride": 1, "size": "smoke"}})
    with pytest.raises(ValueError, match=r"config sim.transport='rows': expected one of"):
        simulate_views(config, tmp_path / "v", views=["soap/front"])
    config.sim.transport, config.sim.silhouette = "columns", "yes"
    with pytest.raises(ValueError, match=r"config sim.silhouette='yes': expected true or false"):
        simulate_views(config, tmp_path / "v", views=["soap/front"])
    assert not (tmp_path / "s").exists() and not (tmp_path / "v").exists()


@pytest.mark.parametrize("preset", sorted(sim.PRESETS))
def test_decoding_recovers_ground_truth_correspondence(preset, tmp_path):
    """For every preset (noisy RGB capture, no dots), decoding recovers the simulator's
    correspondence: RMS under 0.35 projector px on the object and 90% of valid pixels under
    0.5 px (the strongly scattering marble and the printed part's depth edges are the hardest),
    and the decoded mask covers most of the lit object."""
    out = simulate(
        tmp_path / preset, preset=preset, view="front", size="smoke", cfa=None, dots=False, relight=(), progress=False
    )
    gt = read_ground_truth(out)
    dec = decode_session(Session(out))
    both = dec.mask & gt["lit"]
    err = np.hypot(*(dec.correspondence - gt["correspondence"])[both].T)
    on_obj = np.hypot(*(dec.correspondence - gt["correspondence"])[both & gt["mask"]].T)
    rms = float(np.sqrt(np.mean(on_obj**2)))
    frac = float(np.mean(err < 0.5))
    print(f"{preset}: rms {rms:.3f} px on the object, {100 * frac:.1f}% < 0.5 px, valid {dec.mask.mean():.3f}")
    assert rms < 0.35
    assert frac > 0.90
    assert (dec.mask & gt["mask"]).sum() > 0.8 * gt["mask"].sum()
    assert not np.any(dec.mask & ~gt["lit"] & gt["mask"])


@pytest.mark.slow
def test_presets_differ():
    """The presets' footprints differ: mean tail fraction (light outside the central 3x3) and
    red/blue spread are distinct between materials."""
    cfg, _ = sim_config("smoke", cfa=None)
    stats = {}
    for name in ("soap", "orange", "leaf", "printed"):
        scene = sim.build_scene(jax.random.key(0), name, "front", cfg)
        f = np.asarray(scene.footprints)  # (K, K, H, W, 3)
        obj = np.asarray(scene.object_mask)
        k = f.shape[0] // 2
        core = f[k - 1 : k + 2, k - 1 : k + 2].sum((0, 1))[obj]
        total = f.sum((0, 1))[obj]
        stats[name] = 1 - (core / np.maximum(total, 1e-9)).mean(axis=0)  # tail fraction per channel
    assert stats["orange"][0] > stats["orange"][2] + 0.1  # red scatters further than blue
    assert stats["soap"].mean() > stats["printed"].mean() + 0.05
    assert len({round(float(v.mean()), 3) for v in stats.values()}) == 4


def _session_files(root):
    """The captured files (not the decode kept in decoded/ by whichever test decoded it first)."""
    return sorted(
        p.relative_to(root) for p in root.rglob("*") if p.is_file() and "decoded" not in p.relative_to(root).parts
    )


@pytest.mark.slow
def test_resume_equals_uninterrupted_and_is_deterministic(tmp_path, rgb_session):
    """An acquisition whose camera fails after 20 frames aborts resumably; rerunning it yields a
    session identical byte for byte to an uninterrupted one (same seed), with no duplicate line
    and no partial file. Two uninterrupted runs are byte-identical too (determinism)."""
    kwargs = dict(
        preset="soap", view="front", size="smoke", cfa=None, noise=False, dot_shifts=SMOKE_SHIFTS, progress=False
    )
    with pytest.raises(AcquisitionAborted, match="resumable"):
        simulate(tmp_path / "b", fail_after=20, **kwargs)
    lines = (tmp_path / "b" / "frames.jsonl").read_text().splitlines()
    assert len(lines) == 20
    simulate(tmp_path / "b", **kwargs)
    a, b = rgb_session, tmp_path / "b"
    assert _session_files(a) == _session_files(b)
    for rel in _session_files(a):
        assert filecmp.cmp(a / rel, b / rel, shallow=False), rel
    files = [json.loads(l)["file"] for l in (b / "frames.jsonl").read_text().splitlines()]
    assert len(files) == len(set(files))
    assert not list(b.rglob("*.partial.*"))


@pytest.mark.slow
def test_noisy_runs_are_deterministic(tmp_path):
    """With sensor noise on, the same seed gives byte-identical frames; another seed does not."""
    kw = dict(preset="leaf", view="back", size="smoke", cfa="RGGB", dots=False, relight=(), progress=False)
    a = simulate(tmp_path / "a", seed=3, **kw)
    b = simulate(tmp_path / "b", seed=3, **kw)
    c = simulate(tmp_path / "c", seed=4, **kw)
    f = "psp/0000.png"
    assert filecmp.cmp(a / f, b / f, shallow=False)
    assert not filecmp.cmp(a / f, c / f, shallow=False)


@pytest.mark.slow
def test_raw_session_is_mosaiced_12_bit():
    """Raw frames are single-channel uint16 mosaics within the 12-bit range with the black level
    as floor (shot + read noise around it)."""
    key = jax.random.key(0)
    cfg, _ = sim_config("smoke")
    raw = np.asarray(sim.expose(key, jnp.zeros((8, 8, 3)), cfg.sensor))
    assert raw.shape == (8, 8) and raw.dtype == np.uint16
    assert abs(raw.mean() - cfg.sensor.black_level) < 2
    sat = np.asarray(sim.expose(key, jnp.full((8, 8, 3), 5.0), cfg.sensor))
    assert np.all(sat == cfg.sensor.white_level)


def test_unknown_preset_and_view():
    """Unknown object presets and views are clear errors listing the valid ones."""
    with pytest.raises(ValueError, match="unknown object preset 'wax'"):
        simulate("unused", preset="wax")
    with pytest.raises(ValueError, match="unknown view 'side'"):
        simulate("unused", preset="soap", view="side")


def test_noiseless_ground_truth_equals_a_noiseless_capture(rgb_session):
    """gt/expected/NAME - gt/expected/black equals a --noiseless RGB capture of NAME minus its
    black frame to the sensor's quantisation (1 DN of 3839 per frame), for every relight pattern
    and every flat calibration frame; and the plan took 32 black frames."""
    import numpy as np

    from hw.simulate import read_ground_truth
    from sssjax.io.session import Session

    s = Session(rgb_session)
    gt = read_ground_truth(rgb_session)
    assert len(s.select("black")) == 32
    black = s.black_frame()
    exp_black = gt["expected"]["black"]
    recs = [(r["pattern"].split("/")[-1].split(".")[0], r) for r in s.select("relight")]
    recs += [(r["file"].split("/")[-1].split(".")[0], r) for r in s.select("calib")]
    assert {n for n, _ in recs} >= {"red", "green", "blue", "white", "red_white", "gradient"}
    for name, rec in recs:
        diff = (s.read(rec) - black) - (gt["expected"][name] - exp_black)
        assert np.abs(diff).max() < 2.5 / 3839, (name, np.abs(diff).max())
