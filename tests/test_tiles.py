"""Footprint extraction and datasets (sssjax.tiles, sssjax.io.dataset, sssjax extract)."""

import numpy as np
import pytest
import scipy.ndimage as ndi

from hw.virtual import VirtualProjector
from sssjax import patterns, tiles
from sssjax.io.dataset import (
    HELDOUT_OBJECT,
    HELDOUT_VIEW,
    TEST,
    DatasetError,
    FootprintDataset,
    SplitConfig,
    make_split,
)
from sssjax.io.session import Session, SessionError
from sssjax.jobs.extract import extract_session, run_extract
from hw.simulate import read_ground_truth, sim_config


def test_crop_tiles_matches_loop():
    """crop_tiles equals a brute-force loop with zero padding, for even and odd K."""
    rng = np.random.default_rng(0)
    img = rng.random((9, 11, 2)).astype(np.float32)
    centres = np.array([[0, 0], [4, 5], [8, 10], [2, 9]])
    for k in (4, 5):
        got = tiles.crop_tiles(img, centres, k)
        for n, (y, x) in enumerate(centres):
            for dy in range(k):
                for dx in range(k):
                    yy, xx = y + dy - k // 2, x + dx - k // 2
                    want = img[yy, xx] if 0 <= yy < 9 and 0 <= xx < 11 else 0
                    np.testing.assert_array_equal(got[n, dy, dx], want)


@pytest.mark.slow
def test_targets_equal_rendered_dot_response_exactly(rgb_session):
    """With the true correspondence and Jacobian, each target tile equals |det J| times the crop of
    the noiseless render of its dot (black frame subtracted) to 12-bit quantisation: the
    bookkeeping (owner dot, crop, scale, black) is exact."""
    gt = read_ground_truth(rgb_session)
    cfg, _ = sim_config("smoke", cfa=None)
    s = Session(rgb_session)
    dots = s.select("dots")
    black = np.mean([s.read(r) for r in s.select("black")], axis=0)
    part = tiles.extract_view(
        correspondence=gt["correspondence"],
        valid=gt["mask"],
        hf_frames=s.high_frequency_frames(),
        dot_frames=np.stack([s.read(r) for r in dots]),
        dot_shifts=np.array([r["shift"] for r in dots]),
        spacing=dots[0]["spacing"],
        k=cfg.k,
        black=black,
        jacobian_det=gt["jacobian"],
    )
    assert len(part["coords"]) > 10
    import jax.numpy as jnp
    from sssjax import splat

    vp = VirtualProjector(cfg)
    scene_f = jnp.asarray(np.asarray(gt["footprints"]))
    corr = jnp.asarray(gt["correspondence"])
    expected = {}
    for r in dots:
        d = patterns.dot_grid(*cfg.projector_shape, spacing=r["spacing"], shift=r["shift"])
        vp.show(np.repeat(d[..., None], 3, -1))
        emitted = vp.emitted - cfg.projector.black  # the black frame holds the leakage
        img = splat.splat(scene_f, splat.sample_projector(jnp.asarray(emitted), corr))
        expected[tuple(r["shift"])] = np.asarray(img @ jnp.asarray(cfg.crosstalk).T)
    owner = tiles.dot_shift_of(gt["correspondence"], spacing=dots[0]["spacing"])
    lsb = 1.0 / (cfg.sensor.white_level - cfg.sensor.black_level)
    for n, (y, x) in enumerate(part["coords"]):
        frame = expected[tuple(owner[y, x])]
        want = tiles.crop_tiles(frame, np.array([[y, x]]), cfg.k)[0] * gt["jacobian"][y, x]
        assert np.abs(part["targets"][n] - want).max() <= 1.5 * lsb


def test_targets_match_ground_truth_footprints(full_dots_session):
    """On a noisy raw session through the whole pipeline (decode, object mask, local Jacobian),
    targets of interior object pixels carry the ground-truth energy (median ratio 0.85-1.1 per
    channel, cross-talk applied) and peak within 1 px of the tile centre."""
    gt = read_ground_truth(full_dots_session)
    cfg, _ = sim_config("smoke")
    part = extract_session(Session(full_dots_session), k=cfg.k)
    c = part["coords"]
    inner = ndi.binary_erosion(gt["mask"], iterations=3)[c[:, 0], c[:, 1]]
    assert inner.sum() > 200
    t = part["targets"][inner]
    g = np.asarray(gt["footprints"])[c[inner, 0], c[inner, 1]] @ np.asarray(cfg.crosstalk).T
    ratio = t.sum((1, 2)) / g.sum((1, 2))
    med = np.median(ratio, axis=0)
    assert np.all((med > 0.85) & (med < 1.1)), med
    peak = np.array([np.unravel_index(np.argmax(tile.sum(-1)), tile.shape[:2]) for tile in t])
    assert np.mean(np.abs(peak - cfg.k // 2).max(1) <= 1) > 0.95


def test_dot_spacing_too_small_is_an_error():
    """Dots closer than K camera px would overlap in a target tile: a clear error with the fix."""
    det = np.full((8, 8), 0.5, np.float32)
    with pytest.raises(ValueError, match="dot spacing m=8 .* less than the footprint size K=16"):
        tiles.check_spacing(8, 16, det)
    assert tiles.check_spacing(12, 16, det) == pytest.approx(12 / np.sqrt(0.5))


def test_local_jacobian_of_affine_map_with_holes():
    """The plane-fit Jacobian of an affine correspondence is exact, also next to invalid pixels."""
    yy, xx = np.mgrid[0:20, 0:24].astype(np.float64)
    corr = np.stack([0.6 * xx + 0.1 * yy + 3, -0.2 * xx + 0.7 * yy], -1)
    valid = np.ones((20, 24), bool)
    valid[5:9, 5:9] = False
    det = tiles.local_jacobian_det(corr, valid)
    np.testing.assert_allclose(det[valid], 0.6 * 0.7 + 0.1 * 0.2, rtol=1e-5)
    assert np.all(np.isnan(det[~valid]))


def test_dataset_roundtrip_batches_and_splits(tmp_path, rgb_session):
    """run_extract writes a memory-mapped dataset whose rows match the extraction, batches are a
    pure function of (seed, epoch) and cover the split once per epoch, and splits honour the
    config: random ~15% test, blocked test pixels come in whole blocks, held-out views/objects."""
    ds_path = run_extract(
        [str(rgb_session)], str(tmp_path / "ds"), k=16, dtype="float32", targets="crop", progress=False
    )
    ds = FootprintDataset(ds_path)
    part = extract_session(Session(rgb_session), k=16)
    assert len(ds) == len(part["coords"])
    np.testing.assert_allclose(
        ds.take(np.arange(5))["targets"], part["targets"][:5] * ds.meta["target_scale"], rtol=1e-6
    )
    assert isinstance(ds.arrays["inputs"], np.memmap)
    idx = np.arange(len(ds))
    b1 = [b["targets"] for b in ds.batches(idx, 8, seed=1, epoch=0, names=("targets",))]
    b2 = [b["targets"] for b in ds.batches(idx, 8, seed=1, epoch=0, names=("targets",))]
    b3 = [b["targets"] for b in ds.batches(idx, 8, seed=1, epoch=1, names=("targets",))]
    assert all(np.array_equal(a, b) for a, b in zip(b1, b2))
    assert not np.array_equal(b1[0], b3[0])
    assert sum(len(b) for b in b1) == (len(ds) // 8) * 8

    meta = {"k": 4, "views": [{"name": "a/front"}, {"name": "b/front"}], "objects": ["a", "b"]}
    rng = np.random.default_rng(0)
    coords = rng.integers(0, 64, (4000, 2))
    view = rng.integers(0, 2, 4000)
    obj = view.copy()
    lab = make_split(meta, coords, view, obj, SplitConfig(kind="random", seed=0))
    assert 0.12 < np.mean(lab == TEST) < 0.18
    lab = make_split(meta, coords, view, obj, SplitConfig(kind="blocked", block=8, seed=0))
    block_key = view * 10000 + (coords[:, 0] // 8) * 100 + coords[:, 1] // 8
    for key in np.unique(block_key):
        assert len(np.unique(lab[block_key == key])) == 1
    lab = make_split(meta, coords, view, obj, SplitConfig(heldout_views=("a/front",), heldout_objects=("b",)))
    assert np.all(lab[view == 0] == HELDOUT_VIEW) and np.all(lab[obj == 1] == HELDOUT_OBJECT)
    with pytest.raises(DatasetError, match="held-out view 'c/back' is not in the dataset"):
        make_split(meta, coords, view, obj, SplitConfig(heldout_views=("c/back",)))


@pytest.mark.slow
def test_extract_errors(tmp_path, rgb_session):
    """A session without dots, a folder without dataset.json, a truncated array and an unknown
    target kind are clear errors naming the file or argument."""
    from hw.simulate import simulate

    nodots = simulate(
        tmp_path / "nodots", preset="soap", size="smoke", cfa=None, dots=False, relight=(), progress=False
    )
    with pytest.raises(SessionError, match="no dot captures"):
        extract_session(Session(nodots), k=16)
    with pytest.raises(DatasetError, match="dataset.json: missing"):
        FootprintDataset(tmp_path)
    ds = run_extract([str(rgb_session)], str(tmp_path / "ds"), k=16, targets="crop", progress=False)
    np.save(ds / "jacobian.npy", np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="targets must be one of"):
        run_extract([str(rgb_session)], str(tmp_path / "ds2"), k=16, targets="dots", progress=False)
    with pytest.raises(DatasetError, match="jacobian.npy: 3 rows"):
        FootprintDataset(ds)


@pytest.mark.slow
def test_consistent_dataset_stores_its_basis_and_fit_record(tmp_path, full_dots_session):
    """A consistent-target dataset (the default) records its target kind, stores the basis it was
    fitted in (orthonormal per channel) and each view's fit (residual below the starting one),
    and its targets are non-negative footprints of the same pixels as the crop targets."""
    ds_path = run_extract([str(full_dots_session)], str(tmp_path / "ds"), k=16, dtype="float32", progress=False)
    ds = FootprintDataset(ds_path)
    assert ds.meta["targets"] == "consistent"
    basis = np.load(ds_path / "basis.npy")
    flat = basis[..., 0].reshape(len(basis), -1)
    np.testing.assert_allclose(flat @ flat.T, np.eye(len(basis)), atol=1e-5)
    info = ds.meta["target_fit"]["views"]["soap/front"]
    assert 0 < info["dot_residual"] < info["dot_residual_start"]
    crop = extract_session(Session(full_dots_session), k=16)
    np.testing.assert_array_equal(np.asarray(ds.arrays["coords"]), crop["coords"])
    t = ds.take(np.arange(len(ds)), ("targets",))["targets"]
    assert np.all(t >= 0) and np.isfinite(t).all() and t.sum() > 0
