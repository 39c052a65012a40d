"""The dense predictor (sssjax.models.dense): coefficient maps, its loss, its data and its training."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from conftest import smoke_train_config
from sssjax import basis as basis_lib
from sssjax.io.dataset import HELDOUT_VIEW, TEST, FootprintDataset, SplitConfig
from sssjax.models import dense as dense_lib, get_model
from sssjax.jobs.train import mean_footprint_baseline, train_and_evaluate
from sssjax.io.dataset import DenseData

# compile-bound: built with most XLA optimizations off (tests/conftest.py, _xla_optimizations)
XLA_UNOPTIMIZED = True

R, C, K = 5, 3, 8


@pytest.fixture(scope="module")
def net():
    model = get_model(
        "dense_attention_unet", features=(8, 16), norm="layer", out_channels=R * C, output_activation="none"
    )
    params = jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, 8, 8, 18)))["params"]
    return model, params


@pytest.mark.slow
def test_apply_dense_any_size_and_tile_centre(net) -> None:
    """apply_dense maps (B, H, W, Cin) images of sizes the U-Net cannot take directly (13 x 10) to
    (B, H, W, R', C) coefficients equal to the net's output on the zero-padded image; tile_predict
    is the footprint of the coefficients at each tile's centre pixel, clipped at 0."""
    model, params = net
    x = jax.random.uniform(jax.random.key(1), (2, 13, 10, 18))
    a = dense_lib.apply_dense(model, params, x, basis_size=R)
    assert a.shape == (2, 13, 10, R, C)
    padded = model.apply({"params": params}, jnp.pad(x, ((0, 0), (0, 1), (0, 0), (0, 0))))
    np.testing.assert_allclose(a, padded[:, :13, :10].reshape(2, 13, 10, R, C), rtol=1e-5, atol=1e-6)
    basis = basis_lib.fit_basis(np.random.default_rng(0).random((50, K, K, C)), R - 1)
    tiles = jax.random.uniform(jax.random.key(2), (3, K, K, 18))
    got = dense_lib.tile_predict(model, basis)(params, tiles, None)
    centre = dense_lib.apply_dense(model, params, tiles, basis_size=R)[:, K // 2, K // 2]
    np.testing.assert_allclose(got, np.maximum(basis_lib.reconstruct(centre, basis), 0), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_dense_model_is_local(net) -> None:
    """With a per-pixel norm the dense model's coefficients at a pixel depend only on the image
    near it: the same 24 x 24 patch inside two different 32 x 32 images gives the same output at
    the patch's centre pixel (what lets a model trained on crops predict whole views), and a
    GroupNorm dense model (statistics over the whole image) is refused."""
    model, params = net
    rng = np.random.default_rng(4)
    a, b = rng.random((2, 1, 32, 32, 18), np.float32)
    b[:, 4:28, 4:28] = a[:, 4:28, 4:28]
    ya = dense_lib.apply_dense(model, params, jnp.asarray(a), basis_size=R)
    yb = dense_lib.apply_dense(model, params, jnp.asarray(b), basis_size=R)
    np.testing.assert_allclose(ya[0, 16, 16], yb[0, 16, 16], rtol=1e-4, atol=1e-5)
    from sssjax.train import build_model

    with pytest.raises(ValueError, match="model.norm='group'"):
        build_model(
            {"name": "dense_attention_unet", "norm": "group", "features": (8, 16), "parameterisation": "raw"},
            basis_size=R,
        )


@pytest.mark.slow
def test_banded_pass_equals_the_whole_image(net) -> None:
    """apply_dense_banded (bands of 16 rows with 24 rows of context, a height that is not a
    multiple of the band) equals the whole-image pass of a per-pixel-norm model, light scaling
    included; its planar layout (R', C, H, W) is the same map transposed."""
    model, params = net
    x = jax.random.uniform(jax.random.key(5), (40, 20, 18))
    light = jax.random.uniform(jax.random.key(6), (40, 20, C))
    whole = dense_lib.apply_dense(model, params, x[None], basis_size=R, light=light[None])[0]
    banded = dense_lib.apply_dense_banded(model, params, x, basis_size=R, band_rows=16, halo=24, light=light)
    assert banded.shape == (40, 20, R, C)
    np.testing.assert_allclose(banded, whole, rtol=1e-4, atol=1e-5)
    planar = dense_lib.apply_dense_banded(
        model, params, x, basis_size=R, band_rows=16, halo=24, light=light, planar=True
    )
    np.testing.assert_array_equal(planar, np.transpose(np.asarray(banded), (2, 3, 0, 1)))


def test_dense_loss_is_the_footprint_mse() -> None:
    """With an orthonormal basis the weighted coefficient loss equals the mean squared error of the
    reconstructed K x K x C footprints over the weighted pixels (brute force in NumPy float64)."""
    rng = np.random.default_rng(3)
    basis = basis_lib.fit_basis(rng.random((60, K, K, C)), R - 1)
    p, t = rng.normal(size=(2, 4, 4, R, C)), rng.normal(size=(2, 4, 4, R, C))
    w = (rng.random((2, 4, 4)) > 0.4).astype(np.float64)
    got = float(dense_lib.dense_loss(jnp.asarray(p), jnp.asarray(t), jnp.asarray(w), tile_values=K * K * C))
    fp = lambda a: np.einsum("...rc,rijc->...ijc", a, basis.astype(np.float64))  # noqa: E731
    err = ((fp(p) - fp(t)) ** 2).mean(axis=(-3, -2, -1))
    np.testing.assert_allclose(got, (w * err).sum() / w.sum(), rtol=1e-4)


@pytest.mark.slow
def test_dense_data_respects_the_split(smoke_dataset) -> None:
    """The dense training data leaves out every block holding a test sample and keeps the other
    fitted pixels; a dataset whose every view is held out is a clear error; its crops are slices
    of the views' maps, the same for the same (seed, step); a margin leaves the crop's interior
    weights as they were and drops some near its edges."""
    ds = FootprintDataset(smoke_dataset)
    held = SplitConfig(kind="blocked", block=8, heldout_views=("soap/front",))
    with pytest.raises(ValueError, match="no training pixel"):
        DenseData(ds, ds.split(held), held, crop=16, seed=0)
    split = SplitConfig(kind="blocked", block=8, test_fraction=0.3)
    labels = ds.split(split)
    assert not np.any(labels == HELDOUT_VIEW)
    data = DenseData(ds, labels, split, crop=16, seed=0)
    dense = ds.dense()
    coords, view_id = np.asarray(ds.arrays["coords"]), np.asarray(ds.arrays["view_id"])
    test = coords[labels == TEST]
    tv = view_id[labels == TEST]
    assert len(test) and np.all(data.weight[tv, test[:, 0], test[:, 1]] == 0)
    for vi in range(len(ds.meta["views"])):
        blocks = {(y // 8, x // 8) for y, x in coords[(view_id == vi) & (labels == TEST)]}
        keep = np.argwhere(np.asarray(dense["dense_mask"][vi]))
        inside = [tuple(p) for p in keep if (p[0] // 8, p[1] // 8) in blocks]
        outside = [tuple(p) for p in keep if (p[0] // 8, p[1] // 8) not in blocks]
        assert len(outside) and all(data.weight[vi, y, x] == 1 for y, x in outside)
        assert all(data.weight[vi, y, x] == 0 for y, x in inside)
    b1, b2 = data.batch(7, 4), data.batch(7, 4)
    for key in b1:
        np.testing.assert_array_equal(b1[key], b2[key])
    assert b1["inputs"].shape == (4, 16, 16, 18) and b1["coeffs"].shape[:3] == (4, 16, 16)
    assert b1["weight"].sum() > 0
    # every crop is a window of one view's arrays
    flat = np.asarray(dense["dense_inputs"], np.float32)

    def where(crop):
        for v in range(len(flat)):
            for y in range(flat.shape[1] - 15):
                for x in range(flat.shape[2] - 15):
                    if np.array_equal(flat[v, y : y + 16, x : x + 16], crop):
                        return v, y, x
        raise AssertionError("a crop is no window of the views")

    for i in range(4):
        v, y, x = where(b1["inputs"][i])
        np.testing.assert_array_equal(b1["weight"][i], data.weight[v, y : y + 16, x : x + 16])
    # With a margin, pixels within it of a crop edge that cuts the image are not supervised.
    edged = DenseData(ds, labels, split, crop=16, seed=0, margin=4).batch(7, 4)
    h, w = data.weight.shape[1:]
    for i in range(4):
        v, y, x = where(edged["inputs"][i])
        want = data.weight[v, y : y + 16, x : x + 16].copy()
        if y > 0:
            want[:4] = 0
        if y + 16 < h:
            want[12:] = 0
        if x > 0:
            want[:, :4] = 0
        if x + 16 < w:
            want[:, 12:] = 0
        np.testing.assert_array_equal(edged["weight"][i], want)


def test_consistent_dense_maps_match_the_targets(smoke_dataset) -> None:
    """The dataset's dense coefficient map holds the consistent targets: reconstructed at the
    samples' pixels (and clipped at 0) it equals the stored targets to float16 storage rounding, and
    its mask is exactly the samples the fit reached."""
    ds = FootprintDataset(smoke_dataset)
    dense, basis = ds.dense(), ds.basis()
    vid = np.asarray(ds.arrays["view_id"])
    idx = np.flatnonzero(vid == 0)
    d = ds.take(idx, ("targets", "coords"))
    fp = np.asarray(dense_lib.footprints_at(jnp.asarray(dense["dense_coeffs"][0]), jnp.asarray(d["coords"]), basis))
    ok = d["targets"].sum(axis=(1, 2, 3)) > 0
    rel = np.linalg.norm(fp[ok] - d["targets"][ok]) / np.linalg.norm(d["targets"][ok])
    assert rel < 2e-3, rel
    mask = np.zeros(dense["dense_mask"].shape[1:], bool)
    mask[d["coords"][ok, 0], d["coords"][ok, 1]] = True
    np.testing.assert_array_equal(np.asarray(dense["dense_mask"][0]), mask)


@pytest.mark.slow
def test_dense_training_beats_mean_footprint(tmp_path, smoke_dataset) -> None:
    """A short dense training (300 steps on 16 x 16 crops, the paper's random split) brings the
    test samples' footprint MSE, predicted from whole views, under 0.7x that of the training mean
    footprint (measured 0.45x; the tile U-Net reaches 0.74x in the same test); the run keeps its
    basis, and relighting's view predictor gives finite, non-negative footprints, zero for padding."""
    from sssjax.jobs.relight import view_inputs
    from sssjax.io.run import load_run
    from sssjax.io.session import Session
    from sssjax.io.dataset import TRAIN

    config = smoke_train_config(smoke_dataset, train__steps=300, train__eval_every=300)
    config.model.name = "dense_attention_unet"
    config.model.norm = "layer"
    config.data.split.kind = "random"
    res = train_and_evaluate(config, tmp_path / "run", progress=False)
    ds = FootprintDataset(smoke_dataset)
    labels = ds.split(SplitConfig(**config.data.split.to_dict()))
    base = mean_footprint_baseline(ds, np.flatnonzero(labels == TRAIN), np.flatnonzero(labels == TEST))
    print("dense test mse", res["test"]["mse"], "mean-footprint mse", base["mse"])
    assert res["test"]["mse"] < 0.7 * base["mse"]
    np.testing.assert_array_equal(np.load(tmp_path / "run" / "basis.npy"), ds.basis())
    cfg, _, params, predict, _ = load_run(tmp_path / "run")
    session = Session(ds.meta["views"][0]["session"])
    view = view_inputs(session)
    fn = predict.pixel_fn(params, view, scale=float(ds.meta["target_scale"]))
    idx = np.flatnonzero(np.asarray(ds.arrays["view_id"]) == 0)[:5]
    centres = np.concatenate([np.asarray(ds.arrays["coords"])[idx], -np.ones((1, 2), np.int64)])
    got = np.asarray(fn(None, None, centres))
    assert got.shape == (6, ds.k, ds.k, 3) and np.all(got[-1] == 0) and np.all(got[:-1] >= 0)
    assert got[:-1].sum() > 0


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_lowrank_relight_and_gains_equal_the_splat_path() -> None:
    """For a coefficient map whose footprints are non-negative (a non-negative basis, positive
    coefficients), the dense run's relighting operator (FFT convolutions of the map) equals
    relight_streamed of the same footprints read per pixel, and energy_gains_lowrank equals
    energy_gains on those footprints (the low-rank path changes the cost, not the answer)."""
    from sssjax.jobs.relight import lowrank_relighter
    from sssjax.predictors.base import coefficient_predictor
    from sssjax.inference import energy_gains, energy_gains_lowrank, predict_footprints, relight_streamed
    from sssjax import splat as splat_lib

    rng = np.random.default_rng(7)
    h = w = 24
    k = 8
    basis = rng.random((2, k, k, C)).astype(np.float32)
    coeffs = jnp.asarray(rng.random((h, w, 2, C)).astype(np.float32))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    view = {
        "correspondence": np.stack([xx * 0.6 + 0.3, yy * 0.6 + 0.2], -1),
        "mask": rng.random((h, w)) < 0.7,
        "inputs": np.zeros((h, w, 18), np.float32),
    }
    pats = rng.random((3, 16, 16, C)).astype(np.float32)
    fast = lowrank_relighter(coeffs, jnp.asarray(basis), view, scale=2.0, chunk=2)(pats)
    fn = coefficient_predictor(coeffs, jnp.asarray(basis))
    slow = relight_streamed(
        fn,
        inputs=view["inputs"],
        energy=None,
        correspondence=view["correspondence"],
        mask=view["mask"],
        patterns=pats,
        k=k,
        band_rows=8,
        batch=64,
    )
    np.testing.assert_allclose(fast, slow / 2.0, rtol=1e-4, atol=1e-5 * float(np.abs(slow).max()))
    fp = predict_footprints(fn, inputs=view["inputs"], energy=None, mask=view["mask"], k=k, batch=64)
    corr = np.where(view["mask"][..., None], view["correspondence"], np.nan)
    wts = splat_lib.sample_projector(jnp.asarray(pats), jnp.asarray(corr, jnp.float32))
    frames = jnp.asarray(np.asarray(splat_lib.splat(jnp.asarray(fp), wts)) * rng.uniform(0.8, 1.2, (3, h, w, C)))
    mask = jnp.asarray(view["mask"])
    # The same plain CG iterations on both forms of the operator (the default Jacobi preconditioner
    # reads each form's own diagonal, which differ for this non-orthonormal random basis).
    cg = dict(iterations=20, solver="cg")
    g1 = energy_gains(jnp.asarray(fp), wts, frames, mask, **cg)
    g2 = energy_gains_lowrank(coeffs, jnp.asarray(basis), wts, frames, mask, **cg)
    np.testing.assert_allclose(g2, g1, rtol=1e-3, atol=1e-4)
    # compared inside the mask only (the default at inference), the two forms still agree
    g3 = energy_gains(jnp.asarray(fp), wts, frames, mask, where=mask, **cg)
    g4 = energy_gains_lowrank(coeffs, jnp.asarray(basis), wts, frames, mask, where=mask, **cg)
    np.testing.assert_allclose(g4, g3, rtol=3e-3, atol=1e-4)  # float32 CG, fewer equations
    assert not np.allclose(g3, g1, atol=1e-4)  # light outside the mask did move the first gains


def test_bad_dense_settings_are_clear_errors(smoke_dataset, tmp_path) -> None:
    """A crop larger than the views or a margin of half the crop or more is an error naming the
    config key; paper.py refuses an unknown model or target fit (and ``fit=full`` sets the full
    fit's options, and a bad relight.light_frames is an error naming the key); a dense run folder
    without its basis names the missing file."""
    from sssjax.config import load_config
    from sssjax.io.run import run_basis

    ds = FootprintDataset(smoke_dataset)
    split = SplitConfig(kind="random")
    labels = ds.split(split)
    with pytest.raises(ValueError, match=r"data\.dense\.crop=65"):
        DenseData(ds, labels, split, crop=65, seed=0)
    with pytest.raises(ValueError, match=r"data\.dense\.margin=8"):
        DenseData(ds, labels, split, crop=16, seed=0, margin=8)
    with pytest.raises(ValueError, match="model='resnet'"):
        load_config("paper:model=resnet")
    with pytest.raises(ValueError, match="fit='best'"):
        load_config("paper:smoke,fit=best")
    full = load_config("paper:smoke,fit=full")
    assert (full.data.target_fit.light_frames, full.data.target_fit.mosaic, full.relight.light_frames) == (
        "psp",
        True,
        "psp",
    )
    assert load_config("paper:smoke").data.target_fit.light_frames == "hf"
    from sssjax.jobs.relight import gain_options

    assert gain_options(full) == {
        "frames": "psp",
        "residual": "object",
        "shapes": True,
        "demosaic": "constant_hue",
        "gain_damping": 0.01,
        "refine_damping": 0.03,
        "iterations": 8,
    }
    from sssjax.base_config import complete_config

    old = complete_config(
        dict(full.to_dict(), relight={k: v for k, v in full.relight.items() if k != "light_demosaic"})
    )
    # a run configured before the key reads its one default (the base config's), not a second one
    assert gain_options(old)["demosaic"] == "constant_hue"
    bad = ml_collections.ConfigDict(dict(full.to_dict(), relight=dict(full.relight.to_dict(), light_demosaic="vng")))
    with pytest.raises(ValueError, match=r"relight\.light_demosaic='vng'.*constant_hue"):
        gain_options(bad)
    bad = ml_collections.ConfigDict(dict(full.to_dict(), relight=dict(full.relight.to_dict(), refine_shapes="yes")))
    with pytest.raises(ValueError, match=r"relight\.refine_shapes='yes'"):
        gain_options(bad)  # a run's config.json can hold any type
    full.relight.gain_residual = "outside"
    with pytest.raises(ValueError, match=r"relight\.gain_residual='outside'"):
        gain_options(full)
    full.relight.gain_residual = "all"
    full.relight.light_frames = "every"
    with pytest.raises(ValueError, match=r"relight\.light_frames='every'"):
        gain_options(full)
    with pytest.raises(FileNotFoundError, match="basis.npy: missing"):
        run_basis(tmp_path)
