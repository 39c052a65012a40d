"""Relighting (sssjax.inference, sssjax.color, sssjax relight)."""

import numpy as np
import jax.numpy as jnp
import pytest

from hw.simulate import read_ground_truth
from sssjax import color, inference, metrics


def lookup_predict(table):
    """A 'model' that returns the footprint stored for the pixel whose (y, x) index the input
    tile's centre encodes: relighting with known footprints through the streamed path."""

    def predict(x_in, e_in, centres):
        k = x_in.shape[1]
        yx = np.rint(x_in[:, k // 2, k // 2, :2]).astype(int)
        valid = centres[:, 0] >= 0
        assert np.array_equal(yx[valid], centres[valid])  # the tiles are cut around their centres
        return table[yx[:, 0], yx[:, 1]]

    return predict


def index_image(h, w):
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([yy, xx], -1).astype(np.float32)


@pytest.mark.slow
def test_streamed_equals_unstreamed():
    """Relighting in bands (band height not dividing H, partial last batch) equals splatting all
    footprints at once through the public splat, to float tolerance."""
    rng = np.random.default_rng(0)
    h, w, k = 13, 11, 5
    table = rng.random((h, w, k, k, 3)).astype(np.float32)
    corr = np.stack(np.meshgrid(np.linspace(0, 9, w), np.linspace(0, 7, h)), -1).astype(np.float32)
    mask = rng.random((h, w)) > 0.3
    pats = rng.random((2, 8, 10, 3)).astype(np.float32)
    got = inference.relight_streamed(
        lookup_predict(table),
        inputs=index_image(h, w),
        energy=None,
        correspondence=corr,
        mask=mask,
        patterns=pats,
        k=k,
        band_rows=4,
        batch=7,
    )
    want = inference.relight_unstreamed(jnp.asarray(table), jnp.asarray(corr), jnp.asarray(mask), jnp.asarray(pats))
    np.testing.assert_allclose(got, np.asarray(want), atol=1e-5)


@pytest.mark.slow
def test_ground_truth_footprints_reproduce_simulator(rgb_session):
    """Relighting with the simulator's ground-truth footprints (streamed) reproduces its noiseless
    relit images of the test patterns: PSNR > 60 dB inside the lit area (measured ~ float32 exact)."""
    gt = read_ground_truth(rgb_session)
    from sssjax.io.session import Session

    s = Session(rgb_session)
    table = np.asarray(gt["footprints"])
    h, w = table.shape[:2]
    names = sorted(gt["relit"])
    pats = np.stack([s.projected_pattern({"sequence": "relight", "pattern": f"patterns/{n}.exr"}) for n in names])
    got = inference.relight_streamed(
        lookup_predict(table),
        inputs=index_image(h, w),
        energy=None,
        correspondence=np.nan_to_num(gt["correspondence"], nan=-10.0),
        mask=gt["lit"],
        patterns=pats,
        k=table.shape[2],
        band_rows=8,
        batch=256,
    )
    for n, img in zip(names, got):
        want = gt["relit"][n]
        psnr = float(metrics.psnr(img / want.max(), want / want.max()))
        print(n, f"{psnr:.1f} dB")
        assert psnr > 60


def test_color_matrix_recovers_known_crosstalk():
    """fit_color_matrix recovers a known 3x3 cross-talk matrix from noisy synthetic R/G/B/W
    pixels, and applying it removes the colour error."""
    rng = np.random.default_rng(0)
    x_true = np.array([[0.9, 0.05, 0.02], [0.07, 0.88, 0.1], [0.03, 0.07, 0.93]], np.float32)
    relit = rng.random((4000, 3)).astype(np.float32)
    captured = relit @ x_true + rng.normal(0, 1e-3, (4000, 3)).astype(np.float32)
    x = color.fit_color_matrix(relit, captured)
    np.testing.assert_allclose(x, x_true, atol=2e-3)
    assert np.abs(color.apply_color_matrix(relit, x) - captured).max() < 6e-3
    with pytest.raises(ValueError, match="must both be"):
        color.fit_color_matrix(relit[:, :2], captured)


def test_color_matrix_improves_relit_psnr_on_virtual_rig(rgb_session):
    """On a virtual-rig session, relighting the ground-truth (pre-cross-talk) footprints and
    fitting the colour matrix from the R/G/B/W captures raises relit PSNR against the noiseless
    expected captures of the test patterns."""
    from sssjax.io.session import Session

    gt = read_ground_truth(rgb_session)
    s = Session(rgb_session)
    table = jnp.asarray(np.asarray(gt["footprints"]))
    corr, lit = jnp.asarray(gt["correspondence"]), jnp.asarray(gt["lit"])
    calib = s.select("calib")
    black = np.mean([s.read(r) for r in s.select("black")], 0)
    relit_cal = np.asarray(
        inference.relight_unstreamed(table, corr, lit, jnp.asarray(np.stack([s.projected_pattern(r) for r in calib])))
    )
    cap_cal = np.stack([s.read(r) - black for r in calib])
    m = gt["mask"]
    x = color.fit_color_matrix(relit_cal[:, m].reshape(-1, 3), cap_cal[:, m].reshape(-1, 3))
    names = sorted(gt["relit"])
    for n in names:
        pat = s.projected_pattern({"sequence": "relight", "pattern": f"patterns/{n}.exr"})
        rel = np.asarray(inference.relight_unstreamed(table, corr, lit, jnp.asarray(pat[None])))[0]
        target = gt["expected"][n] - black
        before = float(metrics.psnr(rel, target, mask=m))
        after = float(metrics.psnr(color.apply_color_matrix(rel, x), target, mask=m))
        print(n, f"{before:.2f} -> {after:.2f} dB")
        assert after > before + 1.0


def test_tile_coefficient_map_equals_the_projection_of_host_cut_tiles_and_relights_as_their_splat():
    """tile_coefficient_map (crops, prediction and projection on the device, in chunks of 7 with a
    partial last one) equals projecting the predictions of the host-cut tiles
    (footprints.crop_tiles, the trusted NumPy cropper) onto the basis at every masked pixel, zero
    elsewhere; relit by FFT (relight_lowrank) the map gives the splat of the projected footprints
    to 1e-5, and only the off-basis part of the raw footprints is lost."""
    from sssjax import basis as basis_lib
    from sssjax import tiles as fp_extract
    from sssjax.lowrank import relight_lowrank

    rng = np.random.default_rng(1)
    h, w, k, r = 13, 11, 5, 4
    q = np.stack([np.linalg.qr(rng.normal(size=(k * k, r)))[0].T.reshape(r, k, k) for _ in range(3)], -1)
    basis = q.astype(np.float32)  # (R', K, K, C), orthonormal per channel
    inputs = rng.random((h, w, 4)).astype(np.float32)
    energy = rng.random((h, w, 3)).astype(np.float32)

    def predict(params, crops, e):  # a "model": its footprint is made from the tile and the energy
        return params * crops[..., :3] + 0.1 * e[:, None, None, :]

    corr = np.stack(np.meshgrid(np.linspace(0, 9, w), np.linspace(0, 7, h)), -1).astype(np.float32)
    mask = rng.random((h, w)) > 0.3
    pats = rng.random((2, 8, 10, 3)).astype(np.float32)
    got = np.asarray(
        inference.tile_coefficient_map(
            predict, jnp.float32(2.0), basis, inputs=inputs, energy=energy, mask=mask, k=k, batch=7
        )
    )
    yx = np.argwhere(mask)
    table = np.zeros((h, w, k, k, 3), np.float32)
    table[yx[:, 0], yx[:, 1]] = 2.0 * fp_extract.crop_tiles(inputs, yx, k)[..., :3] + 0.1 * energy[mask][:, None, None]
    want = np.einsum("hwijc,rijc->hwrc", table, basis)
    np.testing.assert_allclose(got, want, atol=1e-5)
    projected = np.asarray(basis_lib.reconstruct(jnp.asarray(got), jnp.asarray(basis)))
    args = (jnp.asarray(corr), jnp.asarray(mask), jnp.asarray(pats))
    relit = relight_lowrank(jnp.asarray(got), jnp.asarray(basis), *args)
    np.testing.assert_allclose(
        np.asarray(relit), np.asarray(inference.relight_unstreamed(jnp.asarray(projected), *args)), atol=1e-5
    )
    raw = inference.relight_unstreamed(jnp.asarray(table), *args)
    assert float(np.abs(np.asarray(raw) - np.asarray(relit)).max()) > 1e-3  # the off-basis part is what differs
