"""Tests for sssjax.splat: the light-transport operator, its adjoint and projector sampling."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sssjax import splat as sp
from conftest import CHILD_TIMEOUT

H, W, C, P = 12, 10, 3, 3
KS = (5, 4)  # odd and even tiles


def _inputs(k: int, seed: int = 0):
    rng = np.random.default_rng(seed + k)
    f = rng.random((H, W, k, k, C), dtype=np.float32)
    w = rng.random((H, W, C), dtype=np.float32)
    wb = rng.random((P, H, W, C), dtype=np.float32)
    img = rng.standard_normal((H, W, C)).astype(np.float32)
    imgb = rng.standard_normal((P, H, W, C)).astype(np.float32)
    return f, w, wb, img, imgb


def _splat_add_at(f: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Brute-force scatter in float64: out[x + d - K//2] += F[x, d] * w[x], dropping light outside."""
    h, wd, k, _, c = f.shape
    ys, xs, dy, dx = np.meshgrid(np.arange(h), np.arange(wd), np.arange(k), np.arange(k), indexing="ij")
    ty, tx = ys + dy - k // 2, xs + dx - k // 2
    keep = (ty >= 0) & (ty < h) & (tx >= 0) & (tx < wd)
    vals = f.astype(np.float64) * w.astype(np.float64)[:, :, None, None, :]
    out = np.zeros((h, wd, c))
    np.add.at(out, (ty[keep], tx[keep]), vals[keep])
    return out


def _gather_loop(f: np.ndarray, img: np.ndarray) -> np.ndarray:
    """Brute-force adjoint: g[x] = sum_d F[x, d] * img[x + d - K//2], zero outside."""
    h, wd, k, _, c = f.shape
    g = np.zeros((h, wd, c))
    for y in range(h):
        for x in range(wd):
            for dy in range(k):
                for dx in range(k):
                    yy, xx = y + dy - k // 2, x + dx - k // 2
                    if 0 <= yy < h and 0 <= xx < wd:
                        g[y, x] += f[y, x, dy, dx].astype(np.float64) * img[yy, xx]
    return g


def _bilinear_loop(pattern: np.ndarray, corr: np.ndarray, fill: float) -> np.ndarray:
    """Brute-force bilinear sample with the documented border rule (inside [-0.5, size-0.5), clamped)."""
    hp, wp, c = pattern.shape
    out = np.full(corr.shape[:2] + (c,), fill, np.float64)
    for i in range(corr.shape[0]):
        for j in range(corr.shape[1]):
            x, y = float(corr[i, j, 0]), float(corr[i, j, 1])
            if not (np.isfinite(x) and np.isfinite(y) and -0.5 <= x < wp - 0.5 and -0.5 <= y < hp - 0.5):
                continue
            x, y = min(max(x, 0.0), wp - 1.0), min(max(y, 0.0), hp - 1.0)
            x0, y0 = int(np.floor(x)), int(np.floor(y))
            x1, y1 = min(x0 + 1, wp - 1), min(y0 + 1, hp - 1)
            ax, ay = x - x0, y - y0
            out[i, j] = (1 - ay) * ((1 - ax) * pattern[y0, x0] + ax * pattern[y0, x1]) + ay * (
                (1 - ax) * pattern[y1, x0] + ax * pattern[y1, x1]
            )
    return out


@pytest.fixture(scope="module")
def jitted():
    return {"splat": jax.jit(sp.splat), "gather": jax.jit(sp.gather)}


@pytest.mark.parametrize("k", KS)
def test_splat_matches_add_at_scatter(k):
    """splat equals a float64 np.add.at scatter, for one pattern and for a batch of patterns."""
    f, w, wb, _, _ = _inputs(k)
    np.testing.assert_allclose(np.asarray(sp.splat(f, w)), _splat_add_at(f, w), rtol=1e-5, atol=1e-5)
    got = np.asarray(sp.splat(f, wb))
    assert got.shape == (P, H, W, C)
    for i in range(P):
        np.testing.assert_allclose(got[i], _splat_add_at(f, wb[i]), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("k", KS)
def test_gather_matches_loop(k):
    """gather equals a brute-force loop over pixels and offsets (zero outside the image)."""
    f, _, _, img, imgb = _inputs(k)
    np.testing.assert_allclose(np.asarray(sp.gather(f, img)), _gather_loop(f, img), rtol=1e-5, atol=1e-5)
    got = np.asarray(sp.gather(f, imgb))
    np.testing.assert_allclose(got[1], _gather_loop(f, imgb[1]), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("k", KS)
def test_adjoint_identity(k):
    """<splat(F, w), c> == <w, gather(F, c)> to float32 rounding, single and batched."""
    f, w, wb, img, imgb = _inputs(k)
    for ww, cc in ((w, img), (wb, imgb)):
        lhs = np.vdot(np.asarray(sp.splat(f, ww), np.float64), cc.astype(np.float64))
        rhs = np.vdot(ww.astype(np.float64), np.asarray(sp.gather(f, cc), np.float64))
        scale = np.vdot(np.abs(np.asarray(sp.splat(f, ww), np.float64)), np.abs(cc))
        assert abs(lhs - rhs) <= 1e-6 * scale


@pytest.mark.slow
def test_linear_in_pattern():
    """splat(F, a w1 + b w2) == a splat(F, w1) + b splat(F, w2); a batch equals its singles and
    jax.vmap over the patterns."""
    f, w, wb, _, _ = _inputs(5)
    a, b = 0.7, -1.3
    lhs = sp.splat(f, a * w + b * wb[0])
    rhs = a * sp.splat(f, w) + b * sp.splat(f, wb[0])
    np.testing.assert_allclose(np.asarray(lhs), np.asarray(rhs), rtol=1e-5, atol=1e-5)
    batch = sp.splat(f, wb)
    for i in range(P):
        np.testing.assert_allclose(np.asarray(batch[i]), np.asarray(sp.splat(f, wb[i])), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(jax.vmap(sp.splat, in_axes=(None, 0))(f, wb)), np.asarray(batch), rtol=1e-6, atol=1e-6
    )


@pytest.mark.parametrize("k", KS)
def test_offset_major_equals_public(k):
    """to_offset_major permutes axes as documented and the offset-major ops equal the public ones."""
    f, w, wb, img, _ = _inputs(k)
    fo = sp.to_offset_major(f)
    np.testing.assert_array_equal(np.asarray(fo), np.transpose(f, (2, 3, 0, 1, 4)))
    np.testing.assert_allclose(
        np.asarray(sp.splat_offset_major(fo, wb)), np.asarray(sp.splat(f, wb)), rtol=1e-6, atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(sp.gather_offset_major(fo, img)), np.asarray(sp.gather(f, img)), rtol=1e-6, atol=1e-6
    )


def test_jit_equals_eager(jitted):
    """The jitted public functions give the eager results."""
    f, w, wb, img, _ = _inputs(5)
    np.testing.assert_allclose(np.asarray(jitted["splat"](f, wb)), np.asarray(sp.splat(f, wb)), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(jitted["gather"](f, img)), np.asarray(sp.gather(f, img)), rtol=1e-6, atol=1e-6
    )


def test_ragged_row_blocks(monkeypatch):
    """With tiny cache budgets the rows split into blocks whose last one overlaps the previous:
    both layouts still equal the brute-force scatter and loop (no row splatted twice)."""
    k = 5
    f, _, wb, _, imgb = _inputs(k)
    row_bytes = P * (W + k - 1) * C * 4
    monkeypatch.setattr(sp, "_BLOCK_BYTES", row_bytes * (sp._MIN_BLOCK_ROWS + k - 1))
    monkeypatch.setattr(sp, "_HW_BLOCK_BYTES", W * k * C * 4 * 5)
    assert H % sp._om_rows(H, W, k, C, P) != 0 and H % sp._hw_rows(H, W, k, C) != 0
    fo = sp.to_offset_major(f)
    for got_s, got_g in (
        (sp.splat(f, wb), sp.gather(f, imgb)),
        (sp.splat_offset_major(fo, wb), sp.gather_offset_major(fo, imgb)),
    ):
        np.testing.assert_allclose(np.asarray(got_s)[2], _splat_add_at(f, wb[2]), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(got_g)[2], _gather_loop(f, imgb[2]), rtol=1e-5, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("k", KS)
def test_gradients_are_the_analytic_ones(k):
    """grad_w <splat(F, w), c> = gather(F, c); grad_F = c[x + d - K//2] w[x]; grad_c <gather(F, c), w>
    = splat(F, w); all finite. Batched weights, offset-major and public layouts."""
    f, _, wb, _, imgb = _inputs(k)
    loss = lambda f_, w_: jnp.vdot(sp.splat(f_, w_), imgb)
    g_f, g_w = jax.grad(loss, argnums=(0, 1))(jnp.asarray(f), jnp.asarray(wb))
    assert np.all(np.isfinite(np.asarray(g_f))) and np.all(np.isfinite(np.asarray(g_w)))
    np.testing.assert_allclose(np.asarray(g_w), np.asarray(sp.gather(f, imgb)), rtol=1e-6, atol=1e-6)
    lo, hi = k // 2, k - 1 - k // 2
    c_pad = np.pad(imgb.astype(np.float64), ((0, 0), (lo, hi), (lo, hi), (0, 0)))
    ref = np.zeros((H, W, k, k, C))
    for dy in range(k):
        for dx in range(k):
            ref[:, :, dy, dx] = np.sum(c_pad[:, dy : dy + H, dx : dx + W] * wb, axis=0)
    np.testing.assert_allclose(np.asarray(g_f), ref, rtol=1e-5, atol=1e-5)
    fo = sp.to_offset_major(f)
    g_img = jax.grad(lambda c_: jnp.vdot(sp.gather_offset_major(fo, c_), wb))(jnp.asarray(imgb))
    np.testing.assert_allclose(np.asarray(g_img), np.asarray(sp.splat_offset_major(fo, wb)), rtol=1e-6, atol=1e-6)
    g_fo = jax.grad(lambda fo_: jnp.vdot(sp.gather_offset_major(fo_, imgb), wb))(fo)
    np.testing.assert_allclose(np.asarray(g_fo), np.transpose(ref, (2, 3, 0, 1, 4)), rtol=1e-5, atol=1e-5)


def test_float16_footprints_promote():
    """float16 footprints with float32 weights give the float32 result of the rounded footprints."""
    f, w, _, _, _ = _inputs(4)
    f16 = f.astype(np.float16)
    out = sp.splat(f16, w)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out), _splat_add_at(f16.astype(np.float32), w), rtol=1e-5, atol=1e-5)


def _correspondence(rng: np.random.Generator, hp: int, wp: int) -> np.ndarray:
    corr = np.stack([rng.uniform(-0.5, wp - 0.5, (H, W)), rng.uniform(-0.5, hp - 0.5, (H, W))], -1)
    corr = corr.astype(np.float32)
    corr[0, 0] = (np.nan, 2.0)  # invalid
    corr[0, 1] = (-0.6, 1.0)  # just left of the projector
    corr[0, 2] = (wp - 0.5, 1.0)  # right edge is exclusive
    corr[0, 3] = (1.0, hp + 3.0)  # below
    corr[0, 4] = (-0.5, -0.5)  # the inclusive corner: clamps to pixel (0, 0)
    corr[0, 5] = (wp - 0.51, hp - 0.51)
    return corr


def test_sample_projector_matches_bilinear_loop_and_cv2():
    """sample_projector equals a brute-force bilinear loop at random sub-pixel coordinates, and
    cv2.remap(INTER_LINEAR, BORDER_REPLICATE) inside the projector to its 1/32-pixel weight
    quantisation; NaN and outside coordinates give fill; a batch equals its singles."""
    rng = np.random.default_rng(3)
    hp, wp = 7, 9
    pattern = rng.random((hp, wp, C), dtype=np.float32)
    corr = _correspondence(rng, hp, wp)
    got = np.asarray(sp.sample_projector(pattern, corr, fill=-1.0))
    np.testing.assert_allclose(got, _bilinear_loop(pattern, corr, -1.0), rtol=1e-6, atol=1e-6)
    assert np.all(got[0, :4] == -1.0)
    np.testing.assert_allclose(got[0, 4], pattern[0, 0], atol=1e-7)
    np.testing.assert_allclose(got[0, 5], pattern[hp - 1, wp - 1], atol=1e-7)
    ref = cv2.remap(pattern, corr[..., 0], corr[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = got[..., 0] != -1.0
    np.testing.assert_allclose(got[inside], ref[inside], atol=1.0 / 32)
    batch = np.stack([pattern, 1.0 - pattern])
    got_b = np.asarray(sp.sample_projector(batch, corr, fill=-1.0))
    assert got_b.shape == (2, H, W, C)
    np.testing.assert_allclose(got_b[0], got, atol=1e-7)
    np.testing.assert_allclose(got_b[1][inside], 1.0 - got[inside], atol=1e-6)


def test_sample_projector_gradient():
    """The pattern gradient of <sample_projector(P, corr), c> is the bilinear weights scattered
    back (brute force), finite, and zero for invalid pixels."""
    rng = np.random.default_rng(4)
    hp, wp = 7, 9
    pattern = rng.random((hp, wp, C), dtype=np.float32)
    corr = _correspondence(rng, hp, wp)
    cot = rng.standard_normal((H, W, C)).astype(np.float32)
    g = np.asarray(jax.grad(lambda p_: jnp.vdot(sp.sample_projector(p_, corr), cot))(jnp.asarray(pattern)))
    # Linear in the pattern: the gradient at basis pattern e_(i, j, ch) is the loop's response.
    ref = np.zeros((hp, wp, C))
    for i in range(hp):
        for j in range(wp):
            e = np.zeros((hp, wp, 1))
            e[i, j] = 1.0
            ref[i, j] = np.sum(_bilinear_loop(e, corr, 0.0) * cot, axis=(0, 1))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, ref, rtol=1e-5, atol=1e-5)


_SHARDED_CHECK = textwrap.dedent("""
    import numpy as np, jax, jax.numpy as jnp
    from jax.sharding import Mesh
    from sssjax import splat as sp
    assert len(jax.devices()) == 4, jax.devices()
    rng = np.random.default_rng(0)
    h, w, c, p = 16, 10, 3, 2
    line = Mesh(np.array(jax.devices()), ("rows",))
    grid = Mesh(np.array(jax.devices()).reshape(2, 2), ("a", "b"))

    def everything(fo, f_hw, wb, img, mesh):
        # Forward ops in both layouts, and the gradients of a splat and a gather loss.
        out = [sp.splat_offset_major(fo, wb, mesh=mesh), sp.splat_offset_major(fo, wb[0], mesh=mesh),
               sp.gather_offset_major(fo, img, mesh=mesh), sp.splat(f_hw, wb, mesh=mesh),
               sp.gather(f_hw, img, mesh=mesh)]
        out += jax.grad(lambda f_, w_: jnp.vdot(sp.splat_offset_major(f_, w_, mesh=mesh), img[None] * wb),
                        argnums=(0, 1))(fo, wb)
        out += jax.grad(lambda f_, c_: jnp.vdot(sp.gather(f_, c_, mesh=mesh), wb), argnums=(0, 1))(f_hw, img + wb)
        return out

    for k in (5, 4):
        fo = jnp.asarray(rng.random((k, k, h, w, c), dtype=np.float32))
        f_hw = jnp.transpose(fo, (2, 3, 0, 1, 4))
        wb = jnp.asarray(rng.random((p, h, w, c), dtype=np.float32))
        img = jnp.asarray(rng.standard_normal((h, w, c)).astype(np.float32))
        ref = jax.jit(everything, static_argnums=4)(fo, f_hw, wb, img, None)
        fs = jax.device_put(fo, sp.offset_major_sharding(line))
        fs_hw = jax.device_put(f_hw, sp.pixel_major_sharding(line))
        got = jax.jit(everything, static_argnums=4)(fs, fs_hw, wb, img, line)
        for i, (a, b) in enumerate(zip(ref, got)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-5, err_msg=f"k={k} #{i}")
    # A 2x2 mesh splits the rows over both axes; eager calls move committed arrays onto the mesh.
    fg = jax.device_put(fo, sp.offset_major_sharding(grid))
    np.testing.assert_allclose(np.asarray(sp.splat_offset_major(fg, wb, mesh=grid)), np.asarray(ref[0]),
                               rtol=1e-5, atol=1e-5)
    eager = sp.splat_offset_major(jax.device_put(fo, jax.devices()[1]), jax.device_put(wb, jax.devices()[0]),
                                  mesh=line)
    np.testing.assert_allclose(np.asarray(eager), np.asarray(ref[0]), rtol=1e-5, atol=1e-5)
    try:
        sp.splat_offset_major(fo[:, :, :8], wb[:, :8], mesh=line)
    except ValueError as e:
        assert "mesh" in str(e), e
    else:
        raise AssertionError("2 rows per device with K = 4 must raise")
    print("SHARDED-OK")
""")


@pytest.mark.slow
def test_sharded_equals_unsharded():
    """On 4 fake XLA host devices (1-D and 2x2 meshes) the row-sharded splat, gather and their
    gradients equal the single-device results, in both layouts; too few rows per device for the
    halo raises."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    res = subprocess.run(
        [sys.executable, "-c", _SHARDED_CHECK], env=env, capture_output=True, text=True, timeout=CHILD_TIMEOUT
    )
    assert res.returncode == 0 and "SHARDED-OK" in res.stdout, res.stdout + res.stderr


_F5 = np.zeros((H, W, 5, 5, C), np.float32)
_W = np.zeros((H, W, C), np.float32)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: sp.splat(_F5[0], _W), "footprints: expected a rank-5"),
        (lambda: sp.splat(np.zeros((H, W, 5, 4, C), np.float32), _W), "footprints: footprint tiles must be square"),
        (lambda: sp.splat(_F5, _W[:-1]), "weights: spatial size"),
        (lambda: sp.splat(_F5, _W[..., :2]), "weights: spatial size and channels"),
        (lambda: sp.splat(_F5, _W[0]), "weights: expected"),
        (lambda: sp.splat(_F5, np.zeros((H, W, C), np.int32)), "weights: expected a floating dtype"),
        (lambda: sp.gather(_F5, _W[None, None]), "image: expected"),
        (lambda: sp.gather(_F5, _W[:, :-1]), "image: spatial size"),
        (lambda: sp.splat_offset_major(_F5, _W), "footprints_om: footprint tiles must be square"),
        (lambda: sp.gather_offset_major(np.zeros((5, 5, H, W, C), np.float32), _W[:-2]), "image: spatial"),
        (lambda: sp.splat_offset_major(np.zeros((5, 5, H, W, C), np.float32), _W, mesh="cpu"), "mesh: expected"),
        (lambda: sp.to_offset_major(np.zeros((5, 5, H, W), np.float32)), "footprints: expected a rank-5"),
        (lambda: sp.sample_projector(np.zeros((4, 4), np.float32), np.zeros((H, W, 2))), "pattern: expected"),
        (lambda: sp.sample_projector(np.zeros((4, 4, 3), np.float32), np.zeros((H, W, 3))), "correspondence: expected"),
    ],
)
def test_bad_shapes_raise(call, match):
    """Wrong ranks, non-square tiles, mismatched sizes, dtypes and meshes raise ValueError naming the argument."""
    with pytest.raises(ValueError, match=match):
        call()


def test_splat_rows_keeps_the_light_leaving_the_rows():
    """splat_rows' rows K//2 .. K//2 + H equal splat, and every row it adds holds the light the
    footprints send above or below the image: its total equals the brute-force sum of every
    footprint value that lands inside the image's columns."""
    rng = np.random.default_rng(7)
    h, w, k, c = 6, 9, 5, 3
    f = rng.random((h, w, k, k, c)).astype(np.float32)
    wts = rng.random((2, h, w, c)).astype(np.float32)
    got = np.asarray(sp.splat_rows(jnp.asarray(f), jnp.asarray(wts)))
    assert got.shape == (2, h + k - 1, w, c)
    np.testing.assert_allclose(
        got[:, k // 2 : k // 2 + h], np.asarray(sp.splat(jnp.asarray(f), jnp.asarray(wts))), rtol=1e-5
    )
    want = np.zeros((2, h + k - 1, w, c))
    for y in range(h):
        for x in range(w):
            for dy in range(k):
                for dx in range(k):
                    col = x + dx - k // 2
                    if 0 <= col < w:
                        want[:, y + dy, col] += f[y, x, dy, dx] * wts[:, y, x]
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_box_pixel_sampling_is_the_mean_of_the_box_pixels_over_the_camera_pixel():
    """sample_projector_box equals a brute-force mean of the piecewise-constant projector image
    (pixel j covers [j - 1/2, j + 1/2), edges replicated) over a square of side ``extent`` around
    each correspondence, 201 x 201 points; at extent 1 it is the bilinear sample_projector."""
    from sssjax.splat import sample_projector, sample_projector_box

    rng = np.random.default_rng(3)
    pat = rng.uniform(size=(6, 7, 3)).astype(np.float32)
    corr = np.stack([rng.uniform(-0.5, 6.49, (4, 5)), rng.uniform(-0.5, 5.49, (4, 5))], -1).astype(np.float32)
    ext = rng.uniform(0.2, 1.0, (4, 5)).astype(np.float32)
    got = np.asarray(sample_projector_box(jnp.asarray(pat), jnp.asarray(corr), jnp.asarray(ext)))
    t = (np.arange(201) / 200.0 - 0.5)[:, None]
    for y in range(4):
        for x in range(5):
            xs = corr[y, x, 0] + ext[y, x] * t
            ys = corr[y, x, 1] + ext[y, x] * t
            ix = np.clip(np.floor(xs + 0.5).astype(int), 0, 6)[:, 0]
            iy = np.clip(np.floor(ys + 0.5).astype(int), 0, 5)[:, 0]
            want = pat[iy][:, ix].mean((0, 1))
            np.testing.assert_allclose(got[y, x], want, atol=6e-3)
    bil = np.asarray(sample_projector(jnp.asarray(pat), jnp.asarray(corr)))
    np.testing.assert_allclose(
        np.asarray(sample_projector_box(jnp.asarray(pat), jnp.asarray(corr), 1.0)), bil, atol=1e-6
    )


def test_pixel_extent_is_the_square_root_of_the_jacobian_away_from_depth_edges():
    """pixel_extent of an affine correspondence x_p = A x + b is sqrt|det A| at every pixel; with a
    jump (another object's surface over half the view, a different A), each side keeps its own
    value two pixels from the edge: the window's median does not mix the sides."""
    from sssjax.splat import pixel_extent

    yy, xx = np.mgrid[:32, :40].astype(np.float32)
    a1, a2 = np.array([[0.5, 0.1], [0.0, 0.45]]), np.array([[0.3, 0.0], [0.05, 0.35]])
    c1 = np.stack([a1[0, 0] * xx + a1[0, 1] * yy, a1[1, 0] * xx + a1[1, 1] * yy], -1) + 3.0
    c2 = np.stack([a2[0, 0] * xx + a2[0, 1] * yy, a2[1, 0] * xx + a2[1, 1] * yy], -1) + 11.0
    corr = np.where((xx < 20)[..., None], c1, c2).astype(np.float32)
    ext = pixel_extent(corr, np.ones((32, 40), bool))
    np.testing.assert_allclose(ext[:, :17], np.sqrt(abs(np.linalg.det(a1))), rtol=1e-4)
    np.testing.assert_allclose(ext[:, 23:], np.sqrt(abs(np.linalg.det(a2))), rtol=1e-4)
