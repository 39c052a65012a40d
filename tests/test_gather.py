"""The gather form of the light transport (sssjax.gather): each pixel's transport row, its
features, the per-pixel refinement and relighting, against the splat (sssjax.lowrank) and
brute-force sums."""

import jax.numpy as jnp
import numpy as np
import pytest

from sssjax import gather, lowrank
from sssjax.splat import sample_projector

H, W, K, R1, C = 24, 28, 8, 5, 3


@pytest.fixture(scope="module")
def scene():
    """A small view: an orthonormal basis, an elliptical object mask, a smooth correspondence onto
    a 20 x 24 projector, and the white frame plus three-step x and y fringes of periods 4 and 5
    sampled at it (13 frames whose patterns span 9 dimensions)."""
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(K * K, R1)))
    basis = np.stack([q.T.reshape(R1, K, K)] * C, -1).astype(np.float32)  # (R', K, K, C), orthonormal
    yy, xx = np.mgrid[0:H, 0:W]
    mask = ((yy - 12) / 10.0) ** 2 + ((xx - 14) / 12.0) ** 2 < 1
    corr = np.stack([1 + 0.7 * xx + 0.02 * yy**1.5, 1 + 0.75 * yy + 0.03 * xx], -1).astype(np.float32)
    hp, wp = 20, 24
    py, px = np.mgrid[0:hp, 0:wp]
    pats = [np.ones((hp, wp))]
    for p in (4, 5):
        for coord in (px, py):
            pats += [0.5 + 0.5 * np.cos(2 * np.pi * coord / p + 2 * np.pi * s / 3) for s in range(3)]
    pats = np.repeat(np.stack(pats)[..., None], C, -1).astype(np.float32)
    weights = np.asarray(
        sample_projector(jnp.asarray(pats), jnp.asarray(np.where(mask[..., None], corr, np.nan)), fill=0.0)
    )
    return dict(basis=basis, mask=mask, corr=corr, pats=pats, weights=weights, rng=rng)


def constant_field(scene, scale=1.0):
    a = np.zeros((H, W, R1, C), np.float32)
    a[scene["mask"]] = scale * np.array([1.0, 0.4, -0.2, 0.1, 0.05])[:, None] * np.array([1.0, 0.8, 0.6])
    return a


def test_the_gather_of_a_constant_field_is_its_splat(scene):
    """Where every object pixel has the same footprint, each pixel's gather kernel is that footprint
    (G_y[t] = F[t] for the neighbours in the mask), so the gather form's captures equal the
    splat's (sssjax.lowrank.splat_lowrank) on every pixel, the object's rim included."""
    a = constant_field(scene)
    feats = gather.features(jnp.asarray(scene["basis"]), jnp.asarray(scene["weights"]), jnp.asarray(scene["mask"]))
    got = np.asarray(gather.render(jnp.asarray(a), feats))
    want = np.asarray(lowrank.splat_lowrank(jnp.asarray(a), jnp.asarray(scene["basis"]), jnp.asarray(scene["weights"])))
    m = scene["mask"]
    assert np.abs(got - want)[:, m].max() < 1e-5 * np.abs(want).max()
    relit = np.asarray(gather.relight_rows(jnp.asarray(a), jnp.asarray(scene["basis"]), jnp.asarray(scene["corr"]),
                                           jnp.asarray(m), jnp.asarray(scene["pats"][:3])))  # fmt: skip
    ref = np.asarray(lowrank.relight_lowrank(jnp.asarray(a), jnp.asarray(scene["basis"]), jnp.asarray(scene["corr"]),
                                             jnp.asarray(m), jnp.asarray(scene["pats"][:3])))  # fmt: skip
    assert np.abs(relit - ref)[:, m].max() < 1e-5 * np.abs(ref).max()


def test_transport_rows_gather_the_splat_of_the_masked_field(scene):
    """``transport_rows`` re-indexes a varying footprint field into receivers' rows: the sum
    ``C[y] = sum_t G_y[t] w[y - t + K//2]`` equals the brute-force splat ``sum_x (m F)_x[y - x +
    K//2] w[x]`` on every pixel, the image's edge included (no source off the image or the mask)."""
    rng = np.random.default_rng(3)
    f = rng.uniform(size=(H, W, K, K, C)).astype(np.float32)
    w = scene["weights"][1]
    m = scene["mask"]
    g = gather.transport_rows(f, m)
    want = np.zeros((H, W, C))
    for y in range(H):
        for x in range(W):
            if not m[y, x]:
                continue
            for ty in range(K):
                for tx in range(K):
                    ry, rx = y + ty - K // 2, x + tx - K // 2
                    if 0 <= ry < H and 0 <= rx < W:
                        want[ry, rx] += f[y, x, ty, tx] * w[y, x]
    pad = np.pad(w * m[..., None], ((K, K), (K, K), (0, 0)))
    got = np.zeros((H, W, C))
    for ty in range(K):
        for tx in range(K):
            got += g[:, :, ty, tx] * pad[K + K // 2 - ty : K + K // 2 - ty + H, K + K // 2 - tx : K + K // 2 - tx + W]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"footprints: expected \(H, W, K, K, C\)"):
        gather.transport_rows(f[..., 0], m)


def test_the_normal_equations_are_the_sums_over_the_frames(scene):
    """normal_equations' N and q equal sum_e Phi_e Phi_e^T and sum_e Phi_e E_e computed from every
    frame's features at once, brute force."""
    rng = scene["rng"]
    frames = rng.random((len(scene["weights"]), H, W, C)).astype(np.float32)
    b, wt, m = jnp.asarray(scene["basis"]), jnp.asarray(scene["weights"]), jnp.asarray(scene["mask"])
    n, q = gather.normal_equations(b, wt, jnp.asarray(frames), m)
    f = np.transpose(np.asarray(gather.features(b, wt, m)), (0, 3, 4, 2, 1)) * scene["mask"][None, :, :, None, None]
    full = np.einsum("ehwcr,ehwcs->chwrs", f, f)
    ii, jj = np.triu_indices(R1)  # the packed order: the upper triangle row by row
    np.testing.assert_allclose(np.asarray(n), np.moveaxis(full[..., ii, jj], -1, 1), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(q), np.einsum("ehwcr,ehwc->crhw", f, frames), rtol=1e-4, atol=1e-5)


def test_the_span_keeps_the_least_squares_and_drops_the_redundant_frames(scene):
    """The white frame and two periods' three-step fringes in x and y (13 frames) span 1 + 2 x 4 = 9
    pattern dimensions: span() keeps 9, and the refinement from the rotated frames equals the one
    from all 13."""
    rng = scene["rng"]
    frames = rng.random((len(scene["weights"]), H, W, C)).astype(np.float32)
    b, m = jnp.asarray(scene["basis"]), jnp.asarray(scene["mask"])
    ws, fs = gather.span(jnp.asarray(scene["weights"]), jnp.asarray(frames), m)
    assert ws.shape[0] == 9
    a = jnp.asarray(constant_field(scene))
    full = gather.refine_rows(a, b, jnp.asarray(scene["weights"]), jnp.asarray(frames), m)
    rot = gather.refine_rows(a, b, ws, fs, m)
    np.testing.assert_allclose(np.asarray(rot), np.asarray(full), rtol=2e-3, atol=2e-4)


def test_the_refinement_recovers_footprints_the_captures_fix(scene):
    """Captures rendered from a constant footprint field (where the gather form is exact) and a
    prior 30 % too bright with a wrong shape: the refined rows relight a held-out pattern (a random
    image, in no frame's span) at least 20x closer to the truth than the prior, and the gains alone
    already remove most of the energy error."""
    b, m = jnp.asarray(scene["basis"]), jnp.asarray(scene["mask"])
    truth = constant_field(scene)
    prior = truth * 1.3
    prior[scene["mask"], 2] += 0.15
    frames = np.asarray(lowrank.splat_lowrank(jnp.asarray(truth), b, jnp.asarray(scene["weights"])))
    test = jnp.asarray(scene["rng"].random((1, 20, 24, C)).astype(np.float32))
    corr = jnp.asarray(scene["corr"])

    def err(rows):
        out = np.asarray(gather.relight_rows(jnp.asarray(rows), b, corr, m, test))
        ref = np.asarray(lowrank.relight_lowrank(jnp.asarray(truth), b, corr, m, test))
        return float(np.sqrt(np.mean((out - ref)[:, scene["mask"]] ** 2)))

    kw = dict(gain_damping=1e-4, shape_damping=1e-4)
    refined = gather.refine_rows(jnp.asarray(prior), b, jnp.asarray(scene["weights"]), jnp.asarray(frames), m, **kw)
    gained = gather.refine_rows(jnp.asarray(prior), b, jnp.asarray(scene["weights"]), jnp.asarray(frames), m,
                                shapes=False, **kw)  # fmt: skip
    assert err(refined) < err(prior) / 20
    assert err(gained) < err(prior) / 2
    off = ~scene["mask"]
    np.testing.assert_array_equal(np.asarray(refined)[off], prior[off])  # nothing changes off the mask


def test_the_host_features_give_the_normal_equations_of_xla(scene):
    """normal_equations_host (the features' FFTs by scipy.fft on the host, batches of 4 frames with
    a short last batch of the 13) gives normal_equations' N and q on a band's window (crop K // 2),
    to float rounding; refine_banded with features="host" and "xla" give the same view; spectra
    made for another window, and any other ``features``, are refused, naming the argument."""
    rng = scene["rng"]
    b, m, wt = jnp.asarray(scene["basis"]), scene["mask"], scene["weights"]
    frames = rng.random((len(wt), H, W, C)).astype(np.float32)
    n, q = gather.normal_equations(b, jnp.asarray(wt), jnp.asarray(frames), jnp.asarray(m), crop=K // 2)
    nh, qh = gather.normal_equations_host(gather.host_spectra(b, H, W), wt, frames, m, crop=K // 2, batch=4)
    assert nh.shape == n.shape == (C, R1 * (R1 + 1) // 2, H - K, W) and qh.shape == q.shape
    np.testing.assert_allclose(np.asarray(nh), np.asarray(n), rtol=1e-5, atol=1e-5 * float(jnp.abs(n).max()))
    np.testing.assert_allclose(np.asarray(qh), np.asarray(q), rtol=1e-5, atol=1e-5 * float(jnp.abs(q).max()))
    a = (rng.random((H, W, R1, C)) * m[..., None, None]).astype(np.float32)

    def light(lo, hi):
        return wt[:, lo:hi], frames[:, lo:hi]

    host = gather.refine_banded(a, b, m, light, band_rows=5, features="host")
    xla = gather.refine_banded(a, b, m, light, band_rows=5, features="xla")
    np.testing.assert_allclose(host, xla, rtol=1e-3, atol=1e-4)
    assert np.abs(host - a).max() > 0.1  # the refinement moved the kernels
    with pytest.raises(ValueError, match="spectra: made for an FFT grid"):  # another window's spectra
        gather.normal_equations_host(gather.host_spectra(b, H + 6, W), wt, frames, m, crop=K // 2)
    with pytest.raises(ValueError, match="features: expected 'auto', 'host' or 'xla', got 'gpu'"):
        gather.refine_banded(a, b, m, light, band_rows=5, features="gpu")


def test_bands_equal_the_whole_view(scene):
    """refine_banded and relight_banded (bands of 5 rows, not dividing H) equal refine_rows and
    relight_rows of the whole view: the windows' K // 2 extra rows hold the features' reach."""
    rng = scene["rng"]
    b, m = jnp.asarray(scene["basis"]), scene["mask"]
    frames = rng.random((len(scene["weights"]), H, W, C)).astype(np.float32)
    a = (rng.random((H, W, R1, C)) * m[..., None, None]).astype(np.float32)
    whole = np.asarray(
        gather.refine_rows(jnp.asarray(a), b, jnp.asarray(scene["weights"]), jnp.asarray(frames), jnp.asarray(m))
    )
    done = []
    banded = gather.refine_banded(a, b, m, lambda lo, hi: (scene["weights"][:, lo:hi], frames[:, lo:hi]), band_rows=5,
                                  progress=lambda i, n: done.append((i, n)))  # fmt: skip
    np.testing.assert_allclose(banded, whole, rtol=1e-3, atol=1e-4)
    assert done[-1] == (H, H)
    pats = jnp.asarray(scene["pats"][:2])
    want = np.asarray(gather.relight_rows(jnp.asarray(whole), b, jnp.asarray(scene["corr"]), jnp.asarray(m), pats))
    got = gather.relight_banded(whole, b, scene["corr"], m, pats, band_rows=5)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_bands_compute_only_the_masks_part_and_equal_the_whole_view(scene):
    """refine_banded and relight_banded compute only the mask's part of a view: bands without a
    masked pixel are skipped (their light frames are never read) and each band's columns are its
    masked pixels' and their reach K // 2 (padded to a bucketed width). On a small object in a
    wide view (empty rows above and below, empty columns on both sides) they still equal
    refine_rows and relight_rows of the whole view: the prior off the mask, the light of the mask
    everywhere it lands."""
    rng = scene["rng"]
    b = jnp.asarray(scene["basis"])
    hh, ww = 40, 72  # the scene's 24 x 28 view in a larger image: its mask at rows 9-32, cols 30-57
    m = np.zeros((hh, ww), bool)
    m[9:33, 30:58] = scene["mask"]
    wts = np.zeros((len(scene["weights"]), hh, ww, C), np.float32)
    wts[:, 9:33, 30:58] = scene["weights"]
    wts[:, m] += 0.05  # light at the mask's own pixels only, some off the scene's fringes
    frames = rng.random((len(wts), hh, ww, C)).astype(np.float32)
    a = (rng.random((hh, ww, R1, C)) * m[..., None, None]).astype(np.float32) + 0.01
    whole = np.asarray(gather.refine_rows(jnp.asarray(a), b, jnp.asarray(wts), jnp.asarray(frames), jnp.asarray(m)))
    read = []

    def light(lo, hi):
        read.append((lo, hi))
        return wts[:, lo:hi], frames[:, lo:hi]

    banded = gather.refine_banded(a, b, m, light, band_rows=4)
    np.testing.assert_allclose(banded, whole, rtol=1e-3, atol=1e-4)
    np.testing.assert_array_equal(banded[~m], a[~m])  # the prior off the mask
    lit = sorted({int(r) // 4 for r in np.flatnonzero(m.any(axis=1))})  # the bands holding masked rows
    want_read = [(4 * i - K // 2, 4 * i + 4 + K // 2) for i in lit]  # two bands at a time: any order
    assert sorted(read) == want_read and len(read) == len(lit) <= hh // 8  # of 10 bands
    corr = np.full((hh, ww, 2), np.nan, np.float32)
    corr[9:33, 30:58] = scene["corr"]
    pats = jnp.asarray(scene["pats"][:2])
    want = np.asarray(gather.relight_rows(jnp.asarray(whole), b, jnp.asarray(corr), jnp.asarray(m), pats))
    got = gather.relight_banded(whole, b, corr, m, pats, band_rows=4)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * np.abs(want).max())
    assert np.abs(want).max() > 0.1 and not got[:, :4].any() and not got[:, 37:].any()  # no light lands there


def test_bands_in_flight_at_once_give_the_same_view_as_one_at_a_time(scene):
    """refine_banded and relight_banded with several bands at a time on threads (``workers``)
    give bit for bit the view of one band at a time, every band written once, and their progress
    counts every row once, up to ``(H, H)``; with ``inplace`` the same view is written into the
    caller's array. ``workers`` below 1, and ``inplace`` on an array that cannot be written, are
    refused, naming the argument; a band's error (its light frames unreadable) reaches the caller."""
    rng = scene["rng"]
    b, m = jnp.asarray(scene["basis"]), scene["mask"]
    frames = rng.random((len(scene["weights"]), H, W, C)).astype(np.float32)
    a = (rng.random((H, W, R1, C)) * m[..., None, None]).astype(np.float32)

    def light(lo, hi):
        return scene["weights"][:, lo:hi], frames[:, lo:hi]

    one = gather.refine_banded(a, b, m, light, band_rows=5, workers=1)
    done = []
    three = gather.refine_banded(a, b, m, light, band_rows=5, workers=3, progress=lambda i, n: done.append((i, n)))
    np.testing.assert_array_equal(three, one)
    assert [i for i, _ in done] == sorted(i for i, _ in done) and done[-1] == (H, H) and len(done) == -(-H // 5)
    pats = jnp.asarray(scene["pats"][:2])
    want = gather.relight_banded(one, b, scene["corr"], m, pats, band_rows=5, workers=1)
    np.testing.assert_array_equal(gather.relight_banded(one, b, scene["corr"], m, pats, band_rows=5, workers=3), want)
    with pytest.raises(ValueError, match="workers"):
        gather.refine_banded(a, b, m, light, band_rows=5, workers=0)
    own = a.copy()
    assert gather.refine_banded(own, b, m, light, band_rows=5, workers=3, inplace=True) is own
    np.testing.assert_array_equal(own, one)  # written into the caller's array, the same view
    with pytest.raises(ValueError, match="coeffs: inplace=True needs a writable float32 numpy array"):
        gather.refine_banded(jnp.asarray(a), b, m, light, band_rows=5, inplace=True)

    def broken(lo, hi):
        if lo > 0:
            raise OSError(f"frames of rows {lo}-{hi}: unreadable")
        return light(lo, hi)

    with pytest.raises(OSError, match="unreadable"):  # a band's error reaches the caller, no hang
        gather.refine_banded(a, b, m, broken, band_rows=5, workers=3)


def test_solve_rows_from_two_threads_at_once_finishes():
    """Two threads solving large batches of pixels at once (the evaluation's views in threads)
    finish, with each thread's answer equal to the same solve alone. jaxlib's batched CPU
    Cholesky deadlocks when two calls of more than a few thousand systems run at once, so
    :func:`sssjax.gather.solve_rows` runs one call at a time; without that this child process
    hangs and is killed (checked: its rows of 6144 systems hang without the lock, and rows of 288
    would not). The native kernels are switched off: they solve on the calling thread, no lock."""
    import os
    import subprocess
    import sys

    script = """
import threading
import jax.numpy as jnp, numpy as np
from sssjax import gather
rng = np.random.default_rng(0)
h, w, r1, c = 2, 2048, 6, 3  # a row of 6144 systems: solve_rows solves a row at a time
npair = r1 * (r1 + 1) // 2
a = rng.standard_normal((h, w, r1, c)).astype(np.float32)
f = rng.standard_normal((c, r1, 8, h, w)).astype(np.float32)
ii, jj = gather._pair_index(r1)
normal = jnp.asarray(np.einsum("crehw,crehw->crhw", f[:, ii], f[:, jj]) + 8.0 * (ii == jj)[None, :, None, None])
rhs = jnp.asarray(f.sum(2))
mask = jnp.ones((h, w), bool)
alone = np.asarray(gather.solve_rows(jnp.asarray(a), normal, rhs, mask))
out = [None, None]
def run(i):
    for _ in range(4):
        out[i] = np.asarray(gather.solve_rows(jnp.asarray(a), normal, rhs, mask))
threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
[t.start() for t in threads]
[t.join() for t in threads]
assert all(np.array_equal(o, alone) for o in out)
print("finished", npair)
"""
    env = {**os.environ, "SSSJAX_NATIVE_KERNELS": "0"}  # the LAPACK path (the native solve needs no lock)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0 and "finished" in res.stdout, res.stderr[-2000:]


def test_the_local_relighter_of_a_tall_view_relights_band_by_band_as_the_whole_view(scene):
    """sssjax.jobs.relight.gather_relighter relights a view of more rows than its band band by
    band (gather.relight_banded: a full-resolution view's features of a pattern never exist at
    once) and gives the whole view's relit images (gather.relight_rows) to float rounding, with
    bilinear and with box projector pixels (the view's extent)."""
    from sssjax.jobs.relight import gather_relighter
    from sssjax.splat import pixel_extent

    b = jnp.asarray(scene["basis"])
    rows = constant_field(scene) * (1 + 0.2 * scene["rng"].standard_normal((H, W, R1, C))).astype(np.float32)
    pats = scene["pats"][:3]
    for extent in (None, pixel_extent(scene["corr"], scene["mask"])):
        view = {"correspondence": scene["corr"], "mask": scene["mask"], "extent": extent}
        whole = gather_relighter(jnp.asarray(rows), b, view, scale=2.0, chunk=2, band_rows=H)(pats)
        banded = gather_relighter(jnp.asarray(rows), b, view, scale=2.0, chunk=2, band_rows=7)(pats)
        assert banded.shape == whole.shape == (3, H, W, C)
        np.testing.assert_allclose(banded, whole, rtol=1e-4, atol=1e-5 * np.abs(whole).max())
        assert np.abs(whole).max() > 0.1
