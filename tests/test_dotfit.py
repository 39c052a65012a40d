"""Dot-consistent footprints (sssjax.dotfit, sssjax.basis) against the simulator's truth and the
dense splat (docs/fidelity.md)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sssjax import baselines, basis as basis_lib, dotfit, patterns, sim, splat, tiles as fpx
from sssjax.sim.scene import SimConfig

M = 10  # dot spacing of the smoke size


@pytest.fixture(scope="module")
def ideal_view():
    """A small noiseless view in an ideal world: the smoke soap's true footprints and geometry,
    dot frames rendered by the splat itself (no cross-talk, ambient or sensor)."""
    cfg = SimConfig(camera_shape=(64, 64), projector_shape=(48, 48), k=16, grid=128)
    scene = sim.build_scene(jax.random.key(3), "soap", "front", cfg)
    fp = np.asarray(sim.footprints.to_tiles(scene.footprints))
    corr = np.asarray(scene.correspondence)
    lit = np.asarray(scene.lit)
    shifts = np.array(patterns.dot_shifts(M))
    dots = np.stack([patterns.dot_grid(48, 48, spacing=M, shift=tuple(s)) for s in shifts])[..., None].repeat(3, -1)
    w = splat.sample_projector(jnp.asarray(dots), jnp.asarray(np.where(lit[..., None], corr, np.nan)))
    frames = np.asarray(splat.splat(jnp.asarray(fp * lit[..., None, None, None]), w))
    return dict(fp=fp, corr=corr, lit=lit, obj=np.asarray(scene.object_mask), shifts=shifts, frames=frames)


@pytest.fixture(scope="module")
def ideal_system(ideal_view):
    v = ideal_view
    return dotfit.dot_system(v["corr"], v["lit"], projector_shape=(48, 48), spacing=M, shifts=v["shifts"], k=16)


@pytest.mark.slow
def test_render_dots_equals_the_dense_splat(ideal_view, ideal_system):
    """The sparse dot operator equals sssjax.splat of every dot pattern (bilinear weights,
    projector border clamping, several patches per dot) to float32 rounding."""
    v, system = ideal_view, ideal_system
    got = np.asarray(
        dotfit.render_dots(
            jnp.asarray(v["fp"][system.pixels[:, 0], system.pixels[:, 1]]), **dotfit.system_arrays(system)
        )
    )
    np.testing.assert_allclose(got, v["frames"], atol=1e-6 * v["frames"].max())


@pytest.mark.slow
def test_render_dots_with_box_pixels_equals_the_dense_splat_of_box_sampled_dots(ideal_view):
    """With box projector pixels (a per-pixel extent, as sssjax.splat.pixel_extent gives) the
    sparse dot operator equals sssjax.splat of every dot pattern sampled by
    sssjax.splat.sample_projector_box (up to nine projector pixels per camera pixel)."""
    v = ideal_view
    extent = splat.pixel_extent(v["corr"], v["lit"])
    system = dotfit.dot_system(
        v["corr"], v["lit"], projector_shape=(48, 48), spacing=M, shifts=v["shifts"], k=16, extent=extent
    )
    dots = np.stack([patterns.dot_grid(48, 48, spacing=M, shift=tuple(s)) for s in v["shifts"]])[..., None].repeat(
        3, -1
    )
    corr = jnp.asarray(np.where(v["lit"][..., None], v["corr"], np.nan))
    w = splat.sample_projector_box(jnp.asarray(dots), corr, jnp.asarray(extent))
    want = np.asarray(splat.splat(jnp.asarray(v["fp"] * v["lit"][..., None, None, None]), w))
    got = np.asarray(
        dotfit.render_dots(
            jnp.asarray(v["fp"][system.pixels[:, 0], system.pixels[:, 1]]), **dotfit.system_arrays(system)
        )
    )
    np.testing.assert_allclose(got, want, atol=1e-6 * want.max())


@pytest.mark.slow
@pytest.mark.parametrize("pixels", ["bilinear", "box"])
def test_render_dots_adjoint_identity(ideal_view, ideal_system, pixels):
    """<A f, c> == <f, A^T c> for the dot operator's transpose, and the gather form CGLS uses
    (render_dots_adjoint: each pixel reads the windows of the frames its corners light, up to 4
    bilinear or 9 box corners) equals jax.linear_transpose of render_dots to float32 rounding, and
    the forward CGLS uses (render_dots_windows, from the same per-pixel table, also with its
    entries padded to 4 or 9 a pixel) equals render_dots. The background rows' operator
    (render_points: centre impulses) equals render_dots of impulse footprints, and
    render_points_adjoint is its transpose."""
    v = ideal_view
    system = ideal_system
    if pixels == "box":
        extent = splat.pixel_extent(v["corr"], v["lit"])
        system = dotfit.dot_system(
            v["corr"], v["lit"], projector_shape=(48, 48), spacing=M, shifts=v["shifts"], k=16, extent=extent
        )
    arr = dotfit.system_arrays(system)
    n = len(system.pixels)
    f = jax.random.normal(jax.random.key(0), (n, 16, 16, 3))
    c = jax.random.normal(jax.random.key(1), (system.frames, 64, 64, 3))
    fwd = lambda x: dotfit.render_dots(x, **arr)  # noqa: E731
    (adj,) = jax.linear_transpose(fwd, f)(c)
    np.testing.assert_allclose(float(jnp.vdot(fwd(f), c)), float(jnp.vdot(f, adj)), rtol=1e-4)
    table = dotfit.adjoint_arrays(system)
    assert 2 <= table["pixel_frame"].shape[1] <= (4 if pixels == "bilinear" else 9)
    gathered = dotfit.render_dots_adjoint(c, **table)
    np.testing.assert_allclose(np.asarray(gathered), np.asarray(adj), atol=1e-5 * float(jnp.abs(adj).max()))
    del table["k"]
    windows = dotfit.render_dots_windows(f, **table, frames=system.frames, shape=(64, 64))
    want = fwd(f)
    np.testing.assert_allclose(np.asarray(windows), np.asarray(want), atol=1e-5 * float(jnp.abs(want).max()))
    padded = dotfit._pixel_table(system)  # the solver's table: entries padded to 4 (9) a pixel
    assert padded[1].shape[1] == (4 if table["pixel_frame"].shape[1] <= 4 else 9)
    windows = dotfit.render_dots_windows(f, *padded, frames=system.frames, shape=(64, 64))
    np.testing.assert_allclose(np.asarray(windows), np.asarray(want), atol=1e-5 * float(jnp.abs(want).max()))
    vals = jax.random.normal(jax.random.key(2), (n, 3))
    impulses = jnp.zeros((n, 16, 16, 3)).at[:, 8, 8].set(vals)
    points = dotfit.render_points(vals, *padded, frames=system.frames, shape=(64, 64))
    want = fwd(impulses)
    np.testing.assert_allclose(np.asarray(points), np.asarray(want), atol=1e-5 * float(jnp.abs(want).max()))
    back = dotfit.render_points_adjoint(c, *padded)
    np.testing.assert_allclose(float(jnp.vdot(points, c)), float(jnp.vdot(vals, back)), rtol=1e-4)


@pytest.mark.slow
def test_padded_rows_change_no_fit_and_views_of_one_camera_share_the_compile(ideal_view, ideal_system, monkeypatch):
    """fit_footprints pads its pixel and neighbour-pair rows to buckets (sssjax.tiles.bucket_count): the fit
    equals the unpadded one to float32 rounding (the padded rows are held at zero), and a second
    view with another pixel count in the same bucket reuses the compiled solver."""
    v, system = ideal_view, ideal_system
    b = basis_lib.fit_basis(v["fp"][system.pixels[:, 0], system.pixels[:, 1]], 4, deltas=1)
    energy = np.asarray(v["frames"]).sum((0, 1, 2))[None].repeat(len(system.pixels), 0)
    white = np.asarray(v["frames"]).sum(0, keepdims=True)  # a light frame whose pattern lights every pixel
    kw = dict(iterations=5, coupling=1.0, channel_energy=energy, background=~v["obj"][tuple(system.pixels.T)])
    kw.update(extra_frames=white, extra_weights=np.ones_like(white))
    n = len(system.pixels)
    assert fpx.bucket_count(n, 64 * 64) > n  # this view is padded
    assert [fpx.bucket_count(m) for m in (1, 5, 8, 9, 100)] == [1, 6, 8, 12, 128]
    assert fpx.bucket_count(4090, 4096) == 4096 and fpx.bucket_count(5000, 4096) == 5000
    padded = dotfit.fit_footprints(v["frames"], system, b, **kw)
    compiled = dotfit._cgls._cache_size()
    lit = v["lit"].copy()
    lit[tuple(system.pixels[:40].T)] = False  # another view: 40 pixels fewer, the same bucket
    other = dotfit.dot_system(v["corr"], lit, projector_shape=(48, 48), spacing=M, shifts=v["shifts"], k=16)
    dotfit.fit_footprints(
        v["frames"], other, b, **dict(kw, channel_energy=energy[40:], background=kw["background"][40:])
    )
    assert dotfit._cgls._cache_size() == compiled
    monkeypatch.setattr(fpx, "bucket_count", lambda m, cap=None: m)
    plain = dotfit.fit_footprints(v["frames"], system, b, **kw)
    scale = float(jnp.abs(plain.coeffs).max())
    np.testing.assert_allclose(np.asarray(padded.coeffs), np.asarray(plain.coeffs), atol=1e-4 * scale)
    np.testing.assert_allclose(np.asarray(padded.residual), np.asarray(plain.residual), rtol=1e-4)


@pytest.mark.slow
def test_splat_basis_equals_splat_of_reconstructed_footprints(ideal_view, ideal_system):
    """The FFT form of the low-rank splat equals sssjax.splat on the reconstructed footprints."""
    v, system = ideal_view, ideal_system
    tiles = v["fp"][system.pixels[:, 0], system.pixels[:, 1]]
    b = basis_lib.fit_basis(tiles, 4)
    a = basis_lib.project(jnp.asarray(tiles), jnp.asarray(b))
    full = np.zeros_like(v["fp"])
    full[system.pixels[:, 0], system.pixels[:, 1]] = np.asarray(basis_lib.reconstruct(a, jnp.asarray(b)))
    w = jax.random.uniform(jax.random.key(2), (2, 64, 64, 3))
    ref = np.asarray(splat.splat(jnp.asarray(full), w))
    got = np.asarray(dotfit.splat_basis(a, jnp.asarray(system.pixels), w, jnp.asarray(b), shape=(64, 64)))
    np.testing.assert_allclose(got, ref, atol=1e-5 * np.abs(ref).max())


def test_basis_is_orthonormal_and_spans_the_mean():
    """fit_basis returns per-channel orthonormal tiles whose first one is the normalised mean."""
    tiles = np.random.default_rng(0).random((200, 8, 8, 3)).astype(np.float32)
    b = basis_lib.fit_basis(tiles, 5, deltas=5)
    assert b.shape == (11, 8, 8, 3)
    for c in range(3):
        flat = b[..., c].reshape(11, -1)
        np.testing.assert_allclose(flat @ flat.T, np.eye(11), atol=1e-5)
        mean = tiles[..., c].mean(0).ravel()
        np.testing.assert_allclose(flat[0], mean / np.linalg.norm(mean), atol=1e-5)
    with pytest.raises(ValueError, match="rank"):
        basis_lib.fit_basis(tiles, 64)


def _relight(fp, corr, mask, pattern):
    w = splat.sample_projector(jnp.asarray(pattern)[None], jnp.asarray(np.where(mask[..., None], corr, np.nan)))
    return np.asarray(splat.splat(jnp.asarray(fp * mask[..., None, None, None], jnp.float32), w))[0]


def _psnr(a, b, mask):
    return 10 * np.log10(np.percentile(b[mask], 99.9) ** 2 / np.mean((a[mask] - b[mask]) ** 2))


@pytest.mark.slow
def test_fit_reproduces_the_dot_frames_and_beats_crop_targets(ideal_view, ideal_system):
    """On a noiseless view whose footprints the basis holds, the fitted footprints reproduce every
    dot frame to 1e-3 relative error and relight a fine pattern (4 px stripes) more than 5 dB
    closer to the truth than the paper's crop targets."""
    v, system = ideal_view, ideal_system
    tiles = v["fp"][system.pixels[:, 0], system.pixels[:, 1]]
    b = basis_lib.fit_basis(tiles, 16)
    res = dotfit.fit_footprints(v["frames"], system, b, damping=1e-6, smoothness=0.0, iterations=150)
    assert float(res.residual[-1]) < 1e-3, np.asarray(res.residual)[::25]
    fitted = np.zeros_like(v["fp"])
    fitted[system.pixels[:, 0], system.pixels[:, 1]] = np.asarray(res.footprints)
    crop = fpx.extract_view(
        correspondence=v["corr"],
        valid=v["obj"],
        hf_frames=np.zeros((6, 64, 64, 3), np.float32),
        dot_frames=v["frames"],
        dot_shifts=v["shifts"],
        spacing=M,
        k=16,
    )
    cropped = np.zeros_like(v["fp"])
    cropped[crop["coords"][:, 0], crop["coords"][:, 1]] = crop["targets"]
    stripes = patterns.relight_test_patterns(48, 48)["stripes_4"]
    obj = v["obj"]
    truth = _relight(v["fp"], v["corr"], v["lit"], stripes)
    p_fit = _psnr(_relight(fitted, v["corr"], obj, stripes), truth, obj)
    p_crop = _psnr(_relight(cropped, v["corr"], obj, stripes), truth, obj)
    p_true = _psnr(_relight(v["fp"], v["corr"], obj, stripes), truth, obj)
    assert p_fit > p_crop + 5.0, (p_fit, p_crop, p_true)


@pytest.mark.slow
def test_fit_of_pure_noise_stays_near_zero(ideal_view, ideal_system):
    """Dot frames of pure noise (no light) give footprints near zero: the regularised fit does not
    turn noise at the virtual rig's dark-frame level into light (energy below 5 % of the real
    footprints')."""
    v, system = ideal_view, ideal_system
    tiles = v["fp"][system.pixels[:, 0], system.pixels[:, 1]]
    b = basis_lib.fit_basis(tiles, 8, deltas=9)
    sigma = 0.003 * float(v["frames"].max())  # the demo sessions' dark-frame noise (2 DN of a 0.17 peak)
    noise = sigma * np.random.default_rng(0).standard_normal(v["frames"].shape).astype(np.float32)
    res = dotfit.fit_footprints(noise, system, b, iterations=20)
    real = dotfit.fit_footprints(v["frames"], system, b, iterations=20)
    e_noise = float(np.abs(np.asarray(res.footprints).sum((1, 2))).mean())
    e_real = float(np.asarray(real.footprints).sum((1, 2)).mean())
    assert e_noise < 0.05 * e_real, (e_noise, e_real)


def test_crosstalk_estimate_recovers_the_mixing_up_to_column_scale():
    """Flat R/G/B captures of a mixing camera give M with unit diagonal: M_true / diag(M_true)."""
    rng = np.random.default_rng(1)
    m = np.array([[0.92, 0.06, 0.02], [0.05, 0.90, 0.05], [0.02, 0.08, 0.90]])
    energy = rng.random((16, 16, 3)) + 0.5
    flats = [energy[..., c : c + 1] * m[:, c] for c in range(3)]
    got = dotfit.crosstalk_estimate(*flats, np.ones((16, 16), bool))
    np.testing.assert_allclose(got, m / np.diag(m)[None], rtol=1e-5)


def test_light_transport_baseline_of_a_flat_pattern_is_the_white_splat(ideal_view):
    """sum_j P(j) D_j with a flat pattern is the sum of all dot frames: the splat of the all-ones
    pattern, exactly (the dot patterns tile the projector), on the object."""
    v = ideal_view
    flat = np.full((1, 48, 48, 3), 0.7, np.float32)
    got = baselines.light_transport_relight(v["frames"], v["shifts"], M, v["corr"], flat)[0]
    obj = v["obj"]  # away from the projector's border, where the nearest dot may lie outside it
    np.testing.assert_allclose(got[obj], 0.7 * v["frames"].sum(0)[obj], rtol=1e-5, atol=1e-7)


def test_dot_system_rejects_repeated_shifts(ideal_view):
    """Two dot frames with the same shift are an error naming the shift."""
    v = ideal_view
    with pytest.raises(ValueError, match=r"dot shift \(0, 0\) appears twice"):
        dotfit.dot_system(
            v["corr"], v["lit"], projector_shape=(48, 48), spacing=M, shifts=np.array([[0, 0], [0, 0]]), k=16
        )


@pytest.mark.slow
def test_energy_gains_restore_the_light_a_view_captured(ideal_view):
    """Footprints of the right shape but 30 % too little light (and 20 % too much on the right
    half) get gains that make them reproduce the view's white and fringe captures: the relit
    error of a held-out pattern (checker) drops by more than 10 dB."""
    from sssjax.inference import energy_gains

    v = ideal_view
    lit = v["lit"]
    corr = np.where(lit[..., None], v["corr"], np.nan)
    pats = patterns.relight_test_patterns(48, 48)
    fringes = [patterns.psp_fringe(48, 48, period=4.0, step=n, steps=3, direction=d) for d in "xy" for n in range(3)]
    fit_p = np.stack([np.ones((48, 48, 3), np.float32)] + [np.repeat(f[..., None], 3, -1) for f in fringes])
    w = splat.sample_projector(jnp.asarray(fit_p, jnp.float32), jnp.asarray(corr))
    truth = jnp.asarray(v["fp"] * lit[..., None, None, None])
    frames = splat.splat(truth, w)
    wrong = np.where(np.arange(64)[None, :, None] < 32, 0.7, 1.2) * np.ones((64, 64, 3))
    pred = truth * jnp.asarray(wrong, jnp.float32)[:, :, None, None, :]
    gains = np.asarray(energy_gains(pred, w, frames, jnp.asarray(lit)))
    test = jnp.asarray(pats["checker_8"])[None]
    wt = splat.sample_projector(test, jnp.asarray(corr))
    ref = np.asarray(splat.splat(truth, wt))[0]
    before = np.asarray(splat.splat(pred, wt))[0]
    after = np.asarray(splat.splat(pred * jnp.asarray(gains)[:, :, None, None, :], wt))[0]
    obj = v["obj"]
    assert _psnr(after, ref, obj) > _psnr(before, ref, obj) + 10.0, (_psnr(after, ref, obj), _psnr(before, ref, obj))


def test_masked_laplacian_is_the_neighbour_difference_normal_operator():
    """_masked_laplacian(x, m) equals G^T G x for G the 4-neighbour differences between pixels both
    in the mask, built by brute-force loops."""
    from sssjax.inference import _masked_laplacian

    rng = np.random.default_rng(4)
    x = rng.standard_normal((7, 9, 2)).astype(np.float32)
    m = rng.random((7, 9)) > 0.3
    ref = np.zeros_like(x)
    for i in range(7):
        for j in range(9):
            for di, dj in ((0, 1), (1, 0)):
                a, b = (i, j), (i + di, j + dj)
                if b[0] < 7 and b[1] < 9 and m[a] and m[b]:
                    d = x[b] - x[a]
                    ref[b] += d
                    ref[a] -= d
    got = np.asarray(_masked_laplacian(jnp.asarray(x), jnp.asarray(m[..., None], jnp.float32)))
    np.testing.assert_allclose(got, ref, atol=1e-5)


@pytest.mark.slow
def test_smooth_gains_average_the_noise_of_the_captures(ideal_view):
    """When the true energy error is smooth (a ramp) and the captures are noisy, the neighbour term
    makes the solved gains closer to the truth than per-pixel gains, which copy the noise."""
    from sssjax.inference import energy_gains

    v = ideal_view
    lit = v["lit"]
    corr = np.where(lit[..., None], v["corr"], np.nan)
    fringes = [patterns.psp_fringe(48, 48, period=4.0, step=n, steps=3, direction=d) for d in "xy" for n in range(3)]
    fit_p = np.stack([np.ones((48, 48, 3), np.float32)] + [np.repeat(f[..., None], 3, -1) for f in fringes])
    w = splat.sample_projector(jnp.asarray(fit_p, jnp.float32), jnp.asarray(corr))
    truth = jnp.asarray(v["fp"] * lit[..., None, None, None])
    frames = np.asarray(splat.splat(truth, w))
    frames = frames + 0.03 * frames.max() * np.random.default_rng(5).standard_normal(frames.shape).astype(np.float32)
    true_gain = np.broadcast_to(np.linspace(0.8, 1.25, 64)[None, :, None], (64, 64, 3)).astype(np.float32)
    pred = truth / jnp.asarray(true_gain)[:, :, None, None, :]
    obj = v["obj"]
    err = {}
    for mu in (0.0, 3.0):
        g = np.asarray(energy_gains(pred, w, jnp.asarray(frames), jnp.asarray(lit), smoothness=mu))
        err[mu] = float(np.sqrt(np.mean((g[obj] - true_gain[obj]) ** 2)))
    assert err[3.0] < 0.7 * err[0.0], err


@pytest.mark.slow
def test_mosaic_fit_reproduces_the_measured_samples_and_ignores_the_rest(ideal_view, ideal_system):
    """With ``sampling`` (an RGGB sensor's samples) and a colour mixing ``M``, the fit reproduces the
    measured samples of every dot frame to 1e-2 relative error, and what the data holds at the
    unmeasured samples (a demosaic's interpolation) does not change the fitted coefficients."""
    from sssjax import raw

    v, system = ideal_view, ideal_system
    tiles = v["fp"][system.pixels[:, 0], system.pixels[:, 1]]
    b = basis_lib.fit_basis(tiles, 8, deltas=9)
    mix = np.array([[1.0, 0.07, 0.02], [0.05, 1.0, 0.06], [0.02, 0.09, 1.0]], np.float32)
    sampling = np.asarray(raw.cfa_masks((64, 64), cfa="RGGB"), np.float32)
    mixed = v["frames"] @ mix.T
    kw = dict(damping=1e-4, smoothness=0.01, iterations=50, sampling=sampling, mixing=mix)
    res = dotfit.fit_footprints(mixed * sampling, system, b, **kw)
    assert float(res.residual[-1]) < 1e-2, np.asarray(res.residual)[::20]
    other = dotfit.fit_footprints(mixed, system, b, **kw)  # the unmeasured samples filled in
    np.testing.assert_allclose(
        np.asarray(other.coeffs), np.asarray(res.coeffs), atol=1e-5 * float(np.abs(res.coeffs).max())
    )


@pytest.mark.slow
def test_channel_coupling_lends_red_and_blue_the_green_shape(ideal_view, ideal_system):
    """The coupling prior at a large weight makes each pixel's red and blue footprint centre (3 x 3)
    the green one's shape scaled by the pixels' colour (relative difference below 5 %, against
    more than that without it), and it needs the pixels' channel energies."""
    v, system = ideal_view, ideal_system
    tiles = v["fp"][system.pixels[:, 0], system.pixels[:, 1]]
    b = basis_lib.fit_basis(tiles, 8, deltas=9)
    energy = tiles.sum((1, 2))  # (N, 3)

    def mismatch(res):
        win = np.asarray(basis_lib.reconstruct(res.coeffs, jnp.asarray(b)))[:, 7:10, 7:10]
        q = np.sqrt(energy[:, 0::2] / energy[:, 1:2])[:, None, None, :]
        diff = win[..., 0::2] / q - win[..., 1:2] * q
        return float(np.linalg.norm(diff) / np.linalg.norm(win[..., 1:2] * q))

    plain = dotfit.fit_footprints(v["frames"], system, b, iterations=20)
    coupled = dotfit.fit_footprints(
        v["frames"], system, b, iterations=20, coupling=1e4, coupling_window=3, channel_energy=energy
    )
    assert mismatch(coupled) < 0.05 < mismatch(plain), (mismatch(coupled), mismatch(plain))
    with pytest.raises(ValueError, match="channel_energy"):
        dotfit.fit_footprints(v["frames"], system, b, coupling=1.0)


def test_view_light_captures_takes_every_psp_frame_on_request(full_dots_session):
    """``frames="psp"`` returns every PSP capture (then the white frame) with its projector image,
    ``"hf"`` the six highest-frequency ones; another value is an error naming the choices."""
    from sssjax.io.session import Session
    from sssjax.jobs.extract import view_light_captures

    s = Session(full_dots_session)
    mask = np.ones(s.camera_shape, bool)
    hf, hf_p, _ = view_light_captures(s, 0.0, mask)
    allf, all_p, _ = view_light_captures(s, 0.0, mask, frames="psp")
    n_psp = len(s.select("psp"))
    assert len(hf) == 7 and len(allf) == n_psp + 1 > len(hf)
    np.testing.assert_array_equal(allf[-1], hf[-1])  # the white frame last in both
    recs = s.select("psp")
    np.testing.assert_array_equal(all_p[0], s.projected_pattern(recs[0]))
    with pytest.raises(ValueError, match="hf"):
        view_light_captures(s, 0.0, mask, frames="all")


def test_gain_captures_on_the_span_keep_every_least_squares(full_dots_session):
    """gain_captures' frames rotated onto their patterns' span (the smoke session's white + 24 PSP
    frames, three steps each, are 1 + 2 x 8 = 17) keep every least squares over the frames up to
    a constant: for any coefficient map, the low-rank splat's residual against the rotated
    captures is the residual against all of them minus the same constant (the captures' part
    outside the span)."""
    from sssjax.io.session import Session
    from sssjax.jobs.relight import gain_captures, view_inputs
    from sssjax.lowrank import splat_lowrank

    s = Session(full_dots_session)
    view = view_inputs(s)
    full = gain_captures(s, view, scale=1.0, frames="psp", span=False)
    rot = gain_captures(s, view, scale=1.0, frames="psp")
    n_psp = len(s.select("psp"))
    assert full[0].shape[0] == n_psp + 1 and rot[0].shape[0] == 1 + 2 * n_psp // 3 < n_psp
    m = np.asarray(view["mask"])[None, :, :, None]
    rng = np.random.default_rng(0)
    b = jnp.asarray(basis_lib.fit_basis(rng.random((64, 16, 16, 3)).astype(np.float32), 3))
    a = rng.random((64, 64) + tuple(b.shape[:1]) + (3,)).astype(np.float32)
    a *= float(np.linalg.norm(full[0])) / float(np.linalg.norm(splat_lowrank(jnp.asarray(a), b, full[1])))
    gaps, total = [], float(np.sum(m * np.asarray(full[0], np.float64) ** 2))
    for x in (0.0 * a, a, 2.0 * a, a * rng.random(a.shape).astype(np.float32)):  # models as large as the captures
        sq = [
            float(
                np.sum(
                    m * (np.asarray(c, np.float64) - np.asarray(splat_lowrank(jnp.asarray(x), b, w), np.float64)) ** 2
                )
            )
            for c, w in (full, rot)
        ]
        gaps.append(sq[0] - sq[1])
    assert gaps[0] > 0  # the captures' part outside the span (their noise there)
    np.testing.assert_allclose(gaps[1:], gaps[0], atol=1e-6 * total)  # a dropped direction: about total / 17


def test_view_light_captures_demosaic_again_by_constant_hue(full_dots_session, rgb_session):
    """``demosaic="constant_hue"`` re-demosaics the PSP and white frames of a Bayer session from
    their measured samples: each equals :func:`sssjax.raw.demosaic_constant_hue` of its mosaic,
    keeps every measured sample of the session's frame, and differs from it elsewhere; the
    cross-talk (from the flats) is unchanged, an RGB session's frames too, and another value is an
    error naming the argument, or the config key through the target fit."""
    from sssjax import raw
    from sssjax.io.session import Session
    from sssjax.jobs.extract import fit_consistent, view_light_captures

    s = Session(full_dots_session)
    mask = np.ones(s.camera_shape, bool)
    own, pats, m_own = view_light_captures(s, 0.0, mask)
    hue, pats_h, m_hue = view_light_captures(s, 0.0, mask, demosaic="constant_hue")
    sites = np.asarray(raw.cfa_masks(s.camera_shape, cfa=s.cfa), np.float32)
    np.testing.assert_array_equal(hue * sites, own * sites)
    np.testing.assert_allclose(
        hue[-1],
        np.asarray(raw.demosaic_constant_hue((own[-1] * sites).sum(-1), cfa=s.cfa, seed=s.pipeline.demosaic)),
        atol=1e-6,
    )
    assert np.abs(hue - own).max() > 1e-3
    np.testing.assert_array_equal(pats_h, pats)
    np.testing.assert_array_equal(m_hue, m_own)
    r = Session(rgb_session)
    a, _, _ = view_light_captures(r, 0.0, mask)
    b, _, _ = view_light_captures(r, 0.0, mask, demosaic="constant_hue")
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match=r"demosaic='malvar2004': expected ''"):
        view_light_captures(s, 0.0, mask, demosaic="malvar2004")
    with pytest.raises(ValueError, match=r"data\.target_fit\.light_demosaic='hue'"):
        fit_consistent(s, {}, np.zeros((1, 16, 16, 3)), k=16, config=dotfit.TargetFitConfig(light_demosaic="hue"))


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_background_pixels_get_delta_footprints_and_leave_the_object_its_light(ideal_view, ideal_system):
    """With ``background`` set (the lit pixels outside the object), those pixels' fitted
    footprints are exactly their centre impulse times an energy, the neighbour term never couples
    them to the object, and the object's own fitted footprints, relit alone through the object
    mask, come closer to the truth (every lit pixel's true footprints) than a fit that lets the
    background hold the whole basis: the rim's light stays with the object. The solver renders
    background rows as one value per dot frame entry (dotfit.render_points), not a K x K window:
    its reported dot residual is the reference operator's (render_dots) on the fitted coefficients."""
    v, system = ideal_view, ideal_system
    tiles = v["fp"][system.pixels[:, 0], system.pixels[:, 1]]
    obj_rows = v["obj"][system.pixels[:, 0], system.pixels[:, 1]]
    b = basis_lib.fit_basis(tiles[obj_rows], 8, deltas=9)
    free = dotfit.fit_footprints(v["frames"], system, b, iterations=40)
    delta = dotfit.fit_footprints(v["frames"], system, b, iterations=40, background=~obj_rows)
    bg = np.asarray(delta.footprints)[~obj_rows]
    assert bg.sum() > 0
    off_centre = bg.copy()
    off_centre[:, 8, 8] = 0.0
    assert np.abs(off_centre).max() < 1e-5 * np.abs(bg).max()
    for res in (free, delta):
        fp = basis_lib.reconstruct(jnp.asarray(res.coeffs), jnp.asarray(b))
        ref = dotfit.render_dots(fp, **dotfit.system_arrays(system))
        d = np.asarray(v["frames"])
        np.testing.assert_allclose(np.linalg.norm(np.asarray(ref) - d) / np.linalg.norm(d), res.residual[-1], rtol=1e-3)
    pattern = patterns.relight_test_patterns(48, 48)["stripes_4"]
    obj = v["obj"]
    truth = _relight(v["fp"], v["corr"], v["lit"], pattern)
    scores = {}
    for name, res in (("free", free), ("delta", delta)):
        fitted = np.zeros_like(v["fp"])
        fitted[system.pixels[:, 0], system.pixels[:, 1]] = np.asarray(res.footprints)
        scores[name] = _psnr(_relight(fitted, v["corr"], obj, pattern), truth, obj)
    assert scores["delta"] > scores["free"] + 0.5, scores


def test_background_needs_a_basis_with_the_centre_impulse(ideal_view, ideal_system):
    """A background without the centre impulse in the basis, or of the wrong length, is an error
    that says what to change."""
    v, system = ideal_view, ideal_system
    tiles = v["fp"][system.pixels[:, 0], system.pixels[:, 1]]
    n = len(system.pixels)
    with pytest.raises(ValueError, match="does not span the centre impulse.*deltas >= 1"):
        dotfit.fit_footprints(
            v["frames"], system, basis_lib.fit_basis(tiles, 4), iterations=1, background=np.zeros(n, bool)
        )
    with pytest.raises(ValueError, match=rf"background: expected \({n},\) bool"):
        dotfit.fit_footprints(
            v["frames"], system, basis_lib.fit_basis(tiles, 4, deltas=1), iterations=1, background=np.zeros(3, bool)
        )


def test_target_fit_config_rejects_unknown_background_and_gain_residual(ideal_view):
    """data.target_fit.background / gain_residual outside their choices are errors naming the key,
    raised before any fitting; 'delta' without an object mask says it needs one."""
    v = ideal_view
    kw = dict(
        dot_frames=v["frames"],
        dot_shifts=v["shifts"],
        spacing=M,
        correspondence=v["corr"],
        fit_mask=v["lit"],
        coords=np.argwhere(v["obj"]),
        basis=basis_lib.fit_basis(v["fp"][v["obj"]], 4, deltas=9),
        projector_shape=(48, 48),
        k=16,
    )
    with pytest.raises(ValueError, match=r"data\.target_fit\.background='opaque'"):
        dotfit.view_targets(**kw, config=dotfit.TargetFitConfig(background="opaque"), object_mask=v["obj"])
    with pytest.raises(ValueError, match=r"data\.target_fit\.gain_residual='mask'"):
        dotfit.view_targets(**kw, config=dotfit.TargetFitConfig(gain_residual="mask"), object_mask=v["obj"])
    with pytest.raises(ValueError, match="needs the object mask"):
        dotfit.view_targets(**kw, config=dotfit.TargetFitConfig(background="delta"))


def test_energy_gains_compared_inside_the_object_ignore_the_backgrounds_light(ideal_view):
    """Captures holding the background's own light (the lit pixels outside the object, which no
    object footprint explains): gains compared only inside the object mask (``where``) recover
    the object's true gains (30 % too little light predicted: gains 1/0.7) to 5 % at the object's
    rim (the background's blur still reaches it) and relight a checker closer to the truth;
    compared everywhere, the rim's gains copy the background's light and miss by over three times
    as much."""
    from sssjax.inference import energy_gains

    v = ideal_view
    lit, obj = v["lit"], v["obj"]
    corr = np.where(lit[..., None], v["corr"], np.nan)
    fringes = [patterns.psp_fringe(48, 48, period=4.0, step=n, steps=3, direction=d) for d in "xy" for n in range(3)]
    fit_p = np.stack([np.ones((48, 48, 3), np.float32)] + [np.repeat(f[..., None], 3, -1) for f in fringes])
    w = splat.sample_projector(jnp.asarray(fit_p, jnp.float32), jnp.asarray(corr))
    everything = jnp.asarray(v["fp"] * lit[..., None, None, None])
    frames = splat.splat(everything, w)  # the captures: object and background light
    obj_fp = jnp.asarray(v["fp"] * obj[..., None, None, None])
    pred = 0.7 * obj_fp
    m = jnp.asarray(obj)
    w_obj = w * m[None, ..., None]
    g_obj = np.asarray(energy_gains(pred, w_obj, frames, m, where=m))
    g_all = np.asarray(energy_gains(pred, w_obj, frames, m))
    import scipy.ndimage as ndi

    rim = obj & ~ndi.binary_erosion(obj, iterations=2)
    err_obj = np.abs(g_obj[rim] * 0.7 - 1).mean()
    err_all = np.abs(g_all[rim] * 0.7 - 1).mean()
    assert err_obj < 0.05 and err_all > 3 * err_obj, (err_obj, err_all)
    test = jnp.asarray(patterns.relight_test_patterns(48, 48)["checker_8"])[None]
    wt = splat.sample_projector(test, jnp.asarray(corr))
    ref = np.asarray(splat.splat(everything, wt))[0]
    got = {
        n: np.asarray(splat.splat(pred * jnp.asarray(g)[:, :, None, None, :], wt * m[None, ..., None]))[0]
        for n, g in (("obj", g_obj), ("all", g_all))
    }
    assert _psnr(got["obj"], ref, obj) > _psnr(got["all"], ref, obj), {n: _psnr(x, ref, obj) for n, x in got.items()}


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_shape_refinement_recovers_footprints_from_the_views_psp_captures(ideal_view):
    """Coefficients of the right energy but the wrong shape (the principal components' share
    perturbed by 30 % noise, as a network's prediction), refined from the view's white and PSP
    captures of three periods (:func:`sssjax.inference.refine_coefficients_lowrank`): a held-out
    checker relights more than 3 dB closer to the truth (66.8 -> 72.4 dB) while the coefficient
    error does not grow (much of the perturbation is a split no capture sees); a prediction that
    already reproduces the captures stays put, and pixels off the mask are not touched."""
    from sssjax.inference import refine_coefficients_lowrank

    v = ideal_view
    obj = v["obj"]
    corr = np.where(obj[..., None], v["corr"], np.nan)
    tiles = v["fp"][obj]
    b = jnp.asarray(basis_lib.fit_basis(tiles, 8, deltas=9))
    truth = np.zeros((64, 64) + tuple(b.shape[:1]) + (3,), np.float32)
    truth[obj] = np.asarray(basis_lib.project(jnp.asarray(tiles), b))
    fringes = [
        patterns.psp_fringe(48, 48, period=p, step=n, steps=3, direction=d)
        for p in (4.0, 8.0, 16.0)
        for d in "xy"
        for n in range(3)
    ]
    fit_p = np.stack([np.ones((48, 48, 3), np.float32)] + [np.repeat(f[..., None], 3, -1) for f in fringes])
    w = splat.sample_projector(jnp.asarray(fit_p, jnp.float32), jnp.asarray(corr))
    from sssjax.lowrank import splat_lowrank

    frames = splat_lowrank(jnp.asarray(truth), b, w)
    rng = np.random.default_rng(0)
    wrong = truth.copy()
    wrong[:, :, 1:9] *= 1 + 0.3 * rng.standard_normal(wrong[:, :, 1:9].shape).astype(np.float32)
    wrong[~obj] = 5.0  # off the mask: must come back unchanged
    m = jnp.asarray(obj)
    got = np.asarray(refine_coefficients_lowrank(jnp.asarray(wrong), b, w, frames, m))
    np.testing.assert_array_equal(got[~obj], wrong[~obj])
    err_before = np.linalg.norm(wrong[obj] - truth[obj])
    err_after = np.linalg.norm(got[obj] - truth[obj])
    assert err_after < err_before, (err_after, err_before)  # it moves only what the captures see
    test = jnp.asarray(patterns.relight_test_patterns(48, 48)["checker_8"])[None]
    wt = splat.sample_projector(test, jnp.asarray(corr))
    ref = np.asarray(splat_lowrank(jnp.asarray(truth), b, wt))[0]
    before = np.asarray(splat_lowrank(jnp.asarray(np.where(obj[..., None, None], wrong, 0)), b, wt))[0]
    after = np.asarray(splat_lowrank(jnp.asarray(np.where(obj[..., None, None], got, 0)), b, wt))[0]
    assert _psnr(after, ref, obj) > _psnr(before, ref, obj) + 3.0, (_psnr(after, ref, obj), _psnr(before, ref, obj))
    same = np.asarray(refine_coefficients_lowrank(jnp.asarray(truth), b, w, frames, m))
    np.testing.assert_allclose(same[obj], truth[obj], atol=1e-4 * np.abs(truth).max())


def test_support_box_holds_the_mask_and_its_margin_in_few_shapes():
    """inference.support_box: the box holds every mask pixel grown by the margin (clipped to the
    image), each side is a multiple of 16 or the image's side, the box lies inside the image, and an
    empty mask gives the whole image."""
    from sssjax.inference import support_box

    rng = np.random.default_rng(5)
    for _ in range(40):
        h, w = rng.integers(20, 90, 2)
        m = np.zeros((h, w), bool)
        y0, x0 = rng.integers(0, h), rng.integers(0, w)
        m[y0 : y0 + rng.integers(1, 30), x0 : x0 + rng.integers(1, 30)] = rng.random() < 2
        margin = int(rng.integers(0, 9))
        rows, cols = support_box(m, margin=margin)
        for sl, n in ((rows, h), (cols, w)):
            assert 0 <= sl.start < sl.stop <= n
            assert (sl.stop - sl.start) % 16 == 0 or sl.stop - sl.start == n
        grown = np.zeros_like(m)
        ys, xs = np.nonzero(m)
        for y, x in zip(ys, xs):
            grown[max(y - margin, 0) : y + margin + 1, max(x - margin, 0) : x + margin + 1] = True
        inside = np.zeros_like(m)
        inside[rows, cols] = True
        assert not (grown & ~inside).any()
    assert support_box(np.zeros((30, 50), bool)) == (slice(0, 30), slice(0, 50))


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_the_solves_on_the_masks_box_equal_the_whole_image(ideal_view):
    """The energy gains (the splat form and the low-rank form) and the shape refinement solved on
    the mask's box (inference.support_box; margin K // 2 where every pixel's residual counts) give
    the whole image's answer on the mask to float32 rounding, with the box a third of the image:
    the solves read and write only the mask's pixels and their light lands within K // 2."""
    from sssjax.inference import energy_gains, energy_gains_lowrank, refine_coefficients_lowrank, support_box
    from sssjax.lowrank import splat_lowrank

    v = ideal_view
    obj = v["obj"].copy()
    obj[:, 40:] = False
    obj[:14] = False
    corr = np.where(obj[..., None], v["corr"], np.nan)
    b = jnp.asarray(basis_lib.fit_basis(v["fp"][v["obj"]], 6, deltas=9))
    coeffs = np.zeros((64, 64) + tuple(b.shape[:1]) + (3,), np.float32)
    coeffs[obj] = np.asarray(basis_lib.project(jnp.asarray(v["fp"][obj]), b))
    fringes = [
        patterns.psp_fringe(48, 48, period=p, step=n, steps=3, direction="x") for p in (4.0, 8.0) for n in range(3)
    ]
    pats = np.stack([np.ones((48, 48, 3), np.float32)] + [np.repeat(f[..., None], 3, -1) for f in fringes])
    w = splat.sample_projector(jnp.asarray(pats), jnp.asarray(corr))
    rng = np.random.default_rng(2)
    frames = splat_lowrank(jnp.asarray(coeffs), b, w) * jnp.asarray(
        rng.uniform(0.9, 1.1, (len(pats), 64, 64, 3)), jnp.float32
    )
    prior = jnp.asarray(coeffs * rng.uniform(0.7, 1.3, coeffs.shape).astype(np.float32))
    m = jnp.asarray(obj)
    fp = jnp.asarray(np.where(obj[..., None, None, None], v["fp"], 0.0).astype(np.float32))
    # the low-rank gains compared inside the mask (inference's default), the splat form's gains
    # compared on every pixel (the light leaving the mask: margin K // 2)
    for gains, prior_, margin, where in ((energy_gains_lowrank, prior, 0, m), (energy_gains, fp, 8, None)):
        rows, cols = support_box(obj, margin=margin)
        assert (rows.stop - rows.start) * (cols.stop - cols.start) <= 0.6 * 64 * 64
        mb, wb, fb = m[rows, cols], w[:, rows, cols], frames[:, rows, cols]
        args = (b,) if gains is energy_gains_lowrank else ()
        whole = gains(prior_, *args, w, frames, m, where=where)
        boxed = gains(prior_[rows, cols], *args, wb, fb, mb, where=None if where is None else mb)
        np.testing.assert_allclose(np.asarray(boxed)[obj[rows, cols]], np.asarray(whole)[obj], rtol=1e-4, atol=1e-5)
    rows, cols = support_box(obj)
    whole = np.asarray(refine_coefficients_lowrank(prior, b, w, frames, m))
    boxed = np.asarray(
        refine_coefficients_lowrank(prior[rows, cols], b, w[:, rows, cols], frames[:, rows, cols], m[rows, cols])
    )
    scale = np.abs(whole[obj]).max()
    np.testing.assert_allclose(boxed[obj[rows, cols]], whole[obj], rtol=1e-3, atol=1e-4 * scale)
    assert np.abs(whole[obj] - np.asarray(prior)[obj]).max() > 100 * 1e-4 * scale  # the solve moved them


_FRAME_SPLIT_CHECK = """
import jax, jax.numpy as jnp, numpy as np
from sssjax import inference as I
rng = np.random.default_rng(0)
h, w, r, k, e = 24, 28, 5, 8, 7  # 7 frames over 3 devices: the last device's third frame is padding
c = jnp.asarray(rng.random((h, w, r, 3)) * 0.1, jnp.float32)
b = jnp.asarray(rng.standard_normal((r, k, k, 3)) * 0.1, jnp.float32)
wt = jnp.asarray(rng.random((e, h, w, 3)), jnp.float32)
f = jnp.asarray(rng.random((e, h, w, 3)), jnp.float32)
m = jnp.asarray(rng.random((h, w)) > 0.2)
mesh = I.frame_mesh(3)
on = I.on_mesh(mesh, c, b, wt, f, m)
for solver in ("pcg", "cg"):
    for where in (None, m):
        one = I.energy_gains_lowrank(c, b, wt, f, m, where=where, solver=solver, iterations=6)
        region = None if where is None else on[-1]
        split = I.energy_gains_lowrank(*on, where=region, solver=solver, iterations=6, mesh=mesh)
        np.testing.assert_allclose(np.asarray(split), np.asarray(one), rtol=1e-4, atol=1e-5)
        assert float(jnp.abs(one - 1).max()) > 0.1  # the gains moved
    one = I.refine_coefficients_lowrank(c, b, wt, f, m, solver=solver, iterations=6)
    split = I.refine_coefficients_lowrank(*on, solver=solver, iterations=6, mesh=mesh)
    np.testing.assert_allclose(np.asarray(split), np.asarray(one), rtol=1e-4, atol=1e-5 * float(jnp.abs(one).max()))
    assert float(jnp.abs(one - c).max()) > 0.01  # the coefficients moved
assert I.frame_mesh(1) is None
try:
    I.frame_mesh(4)
except ValueError as err:
    assert "devices=4: expected 1 to the 3 local devices" in str(err), err
else:
    raise AssertionError("4 devices of 3 must raise")
print("FRAME-SPLIT-OK")
"""


@pytest.mark.slow  # a child process of its own (three host devices): `make test-fast` leaves it out
def test_the_solves_with_their_frames_split_over_devices_equal_one_device():
    """On 3 fake XLA host devices the energy gains (both solvers, with and without a residual
    region) and the shape refinement (both solvers) with the captures split over the devices
    (inference.frame_mesh; 7 frames, so one device holds a padding frame) equal the one-device
    solves to float32 rounding; more devices than there are is an error naming them."""
    import os
    import subprocess
    import sys

    from conftest import CHILD_TIMEOUT

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=3", JAX_PLATFORMS="cpu")
    res = subprocess.run(
        [sys.executable, "-c", _FRAME_SPLIT_CHECK], env=env, capture_output=True, text=True, timeout=CHILD_TIMEOUT
    )
    assert res.returncode == 0 and "FRAME-SPLIT-OK" in res.stdout, res.stdout + res.stderr


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_the_preconditioned_solvers_agree_with_sixty_plain_cg_iterations(ideal_view):
    """The default solvers (``solver="pcg"``, 15 iterations: Jacobi for the energy gains, the
    fringes' stationary part for the shape refinement) land within 0.1 dB of the reference (plain
    CG, 60 iterations) on every test pattern's relit image, from noisy captures (1 % of the peak)
    and a prior 30 % off, on the white frame and every PSP frame of three periods; 15 plain CG
    iterations do not (the preconditioners are what buys the fourfold cut)."""
    from sssjax.lowrank import splat_lowrank
    from sssjax.inference import energy_gains_lowrank, refine_coefficients_lowrank

    v = ideal_view
    obj = v["obj"] & v["lit"]
    corr = np.where(obj[..., None], v["corr"], np.nan)
    tiles = v["fp"][obj]
    b = jnp.asarray(basis_lib.fit_basis(tiles, 8, deltas=9))
    truth = np.zeros((64, 64) + tuple(b.shape[:1]) + (3,), np.float32)
    truth[obj] = np.asarray(basis_lib.project(jnp.asarray(tiles), b))
    light = [np.ones((48, 48, 3), np.float32)] + [
        np.repeat(patterns.psp_fringe(48, 48, period=p, step=n, steps=3, direction=d)[..., None], 3, -1)
        for p in (4.0, 4.8, 6.0)
        for d in "xy"
        for n in range(3)
    ]
    w = splat.sample_projector(jnp.asarray(np.stack(light)), jnp.asarray(corr))
    full = jnp.asarray(v["fp"] * obj[..., None, None, None])
    clean = np.asarray(splat.splat(full, w))
    rng = np.random.default_rng(1)
    frames = jnp.asarray(clean + 0.01 * clean.max() * rng.standard_normal(clean.shape).astype(np.float32))
    m = jnp.asarray(obj)
    names = list(patterns.TEST_PATTERNS)
    tests = patterns.relight_test_patterns(48, 48)
    tw = splat.sample_projector(jnp.asarray(np.stack([tests[n] for n in names]), jnp.float32), jnp.asarray(corr))
    ref_img = np.asarray(splat.splat(full, tw))

    def scores(a):
        img = np.asarray(splat_lowrank(jnp.where(m[..., None, None], a, 0.0), b, tw))
        return np.array([_psnr(img[i], ref_img[i], obj) for i in range(len(names))])

    dim = jnp.asarray(truth * (1 + 0.3 * rng.standard_normal((64, 64, 1, 3))).astype(np.float32))
    wrong = jnp.asarray(truth * (1 + 0.3 * rng.standard_normal(truth.shape)).astype(np.float32))
    steps = {
        "gains": (dim, lambda a, **kw: a * energy_gains_lowrank(a, b, w, frames, m, where=m, **kw)[:, :, None]),
        "shapes": (wrong, lambda a, **kw: refine_coefficients_lowrank(a, b, w, frames, m, **kw)),
    }
    for name, (start, solve) in steps.items():
        ref = scores(solve(start, solver="cg", iterations=60))
        fast = scores(solve(start))  # the defaults
        plain = scores(solve(start, solver="cg", iterations=15))
        assert np.all(np.abs(fast - ref) < 0.1), (name, fast - ref)
        assert np.min(plain - ref) < np.min(fast - ref) - 0.05, (name, plain - ref, fast - ref)


@pytest.mark.slow  # over 30 s: `make test-fast` leaves it out
def test_the_light_frames_span_changes_no_solve(ideal_view, ideal_system):
    """The white frame and three periods' three-step fringes in x and y (19 frames) span 13 pattern
    dimensions. Rotated onto their patterns' span (sssjax.gather.pattern_span), they give the
    image-wide energy gains and shape refinement (PCG, the defaults) and the dot fit's light term
    (fit_footprints) the same solution as all 19 frames: the normal equations and the
    preconditioners are the same."""
    from sssjax import gather
    from sssjax.lowrank import splat_lowrank
    from sssjax.inference import energy_gains_lowrank, refine_coefficients_lowrank

    view, system = ideal_view, ideal_system
    obj = view["obj"] & view["lit"]
    corr = np.where(obj[..., None], view["corr"], np.nan)
    b = jnp.asarray(basis_lib.fit_basis(view["fp"][obj], 4, deltas=1))
    light = [np.ones((48, 48, 3), np.float32)] + [
        np.repeat(patterns.psp_fringe(48, 48, period=p, step=n, steps=3, direction=d)[..., None], 3, -1)
        for p in (4.0, 4.8, 6.0)
        for d in "xy"
        for n in range(3)
    ]
    w = splat.sample_projector(jnp.asarray(np.stack(light)), jnp.asarray(corr), fill=0.0)
    truth = np.zeros((64, 64) + tuple(b.shape[:1]) + (3,), np.float32)
    truth[obj] = np.asarray(basis_lib.project(jnp.asarray(view["fp"][obj]), b))
    rng = np.random.default_rng(2)
    frames = splat_lowrank(jnp.asarray(truth), b, w)
    frames = frames + 0.01 * float(frames.max()) * jnp.asarray(rng.standard_normal(frames.shape), jnp.float32)
    m = jnp.asarray(obj)
    v = gather.pattern_span(jnp.asarray(np.stack(light)))
    assert v.shape == (19, 13)
    ws, fs = gather.rotate(v, w, frames)
    start = jnp.asarray(truth * (1 + 0.3 * rng.standard_normal(truth.shape)).astype(np.float32))
    scale = float(jnp.abs(truth).max())
    for solve in (  # the same iterates, not only the converged solution: 3 iterations agree too
        lambda w_, f_, n: energy_gains_lowrank(start, b, w_, f_, m, where=m, iterations=n),
        lambda w_, f_, n: refine_coefficients_lowrank(start, b, w_, f_, m, iterations=n),
    ):
        for n in (3, 15):
            np.testing.assert_allclose(np.asarray(solve(ws, fs, n)), np.asarray(solve(w, frames, n)), atol=2e-3 * scale)
    kw = dict(iterations=10, extra_frames=np.asarray(frames), extra_weights=np.asarray(w), extra_weight=0.3)
    spanned = dotfit.fit_footprints(view["frames"], system, b, span=np.asarray(v), **kw)
    plain = dotfit.fit_footprints(view["frames"], system, b, **kw)
    scale = float(np.abs(plain.coeffs).max())
    np.testing.assert_allclose(spanned.coeffs, plain.coeffs, atol=1e-3 * scale)
    np.testing.assert_allclose(spanned.residual, plain.residual, rtol=1e-3)


def test_redemosaic_frames_keep_the_samples_and_recover_a_rendered_image():
    """Residual interpolation keeps every measured sample of the captures; around the image a
    Bayer sensor saw it returns that image exactly, around a zero render it is the plain demosaic
    (colour-demosaicing's Malvar, as sssjax.raw implements it)."""
    from sssjax import raw

    rng = np.random.default_rng(0)
    truth = rng.uniform(0.0, 1.0, (2, 16, 16, 3)).astype(np.float32)
    sampling = np.asarray(raw.cfa_masks((16, 16), cfa="RGGB"), np.float32)
    mosaic = (truth * sampling).sum(-1)
    frames = np.stack([np.asarray(raw.demosaic(m, cfa="RGGB", method="malvar2004")) for m in mosaic])
    other = rng.uniform(0.0, 1.0, truth.shape).astype(np.float32)
    out = np.asarray(dotfit.redemosaic_frames(frames, other, cfa="RGGB", method="bilinear"))
    np.testing.assert_allclose(out * sampling, frames * sampling, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(dotfit.redemosaic_frames(frames, truth, cfa="RGGB", method="malvar2004")), truth, atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(dotfit.redemosaic_frames(frames, np.zeros_like(truth), cfa="RGGB", method="malvar2004")),
        frames,
        atol=1e-5,
    )
    with pytest.raises(ValueError, match="expected the same"):
        dotfit.redemosaic_frames(frames, truth[:1], cfa="RGGB")


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_redemosaiced_fit_undoes_part_of_the_demosaics_error(ideal_view, ideal_system):
    """On an ideal view's dot frames seen through an RGGB sensor and demosaiced (Malvar), the fit
    with the frames demosaiced again around its render reproduces the true (unmosaiced) dot frames
    better than the demosaiced frames themselves do, and at least 5 % better than the plain fit
    given the same number of CGLS iterations."""
    from sssjax import raw

    v = ideal_view
    sampling = np.asarray(raw.cfa_masks((64, 64), cfa="RGGB"), np.float32)
    demosaic = jax.jit(jax.vmap(lambda m: raw.demosaic(m, cfa="RGGB", method="malvar2004")))
    seen = np.asarray(demosaic(jnp.asarray((v["frames"] * sampling).sum(-1))))
    coords = np.argwhere(v["lit"])
    kw = dict(
        dot_frames=seen,
        dot_shifts=v["shifts"],
        spacing=M,
        correspondence=v["corr"],
        fit_mask=v["lit"],
        coords=coords,
        basis=basis_lib.fit_basis(v["fp"][v["obj"]], 8, deltas=9),
        projector_shape=(48, 48),
        k=16,
        cfa="RGGB",
        object_mask=v["obj"],
    )
    px = ideal_system.pixels

    def error(t):  # the dot frames the targets render (tested equal to the dense splat above)
        full = np.zeros((64, 64) + t.shape[1:], np.float32)
        full[coords[:, 0], coords[:, 1]] = t
        out = np.asarray(
            dotfit.render_dots(jnp.asarray(full[px[:, 0], px[:, 1]]), **dotfit.system_arrays(ideal_system))
        )
        return float(np.linalg.norm(out - v["frames"]) / np.linalg.norm(v["frames"]))

    base = dict(damping=1e-3, smoothness=0.1)
    plain, _ = dotfit.view_targets(**kw, config=dotfit.TargetFitConfig(iterations=60, **base))
    redone, _ = dotfit.view_targets(**kw, config=dotfit.TargetFitConfig(iterations=30, redemosaic="malvar2004", **base))
    seen_error = float(np.linalg.norm(seen - v["frames"]) / np.linalg.norm(v["frames"]))
    assert error(redone) < seen_error, (error(redone), seen_error)
    assert error(redone) < 0.95 * error(plain), (error(redone), error(plain))
    with pytest.raises(ValueError, match=r"data\.target_fit\.redemosaic='malvar'"):
        dotfit.view_targets(**kw, config=dotfit.TargetFitConfig(redemosaic="malvar"))
    with pytest.raises(ValueError, match="needs mosaic=False"):
        dotfit.view_targets(**kw, config=dotfit.TargetFitConfig(redemosaic="bilinear", mosaic=True))
    with pytest.raises(ValueError, match="redemosaic_passes=0"):
        dotfit.view_targets(**kw, config=dotfit.TargetFitConfig(redemosaic="bilinear", redemosaic_passes=0))
