"""Low-rank relighting by FFT (sssjax.lowrank) against the splat of the reconstructed footprints."""

from __future__ import annotations

import pytest

import jax
import jax.numpy as jnp
import numpy as np

from sssjax import basis as basis_lib, lowrank, splat

H, W, K, R1, C = 24, 20, 8, 5, 3


def _case(seed=0):
    rng = np.random.default_rng(seed)
    b = jnp.asarray(rng.standard_normal((R1, K, K, C)), jnp.float32)
    a = jnp.asarray(rng.standard_normal((H, W, R1, C)), jnp.float32)
    w = jnp.asarray(rng.random((2, H, W, C)), jnp.float32)
    return a, b, w


def test_equals_the_splat_of_reconstructed_footprints():
    """splat_lowrank(a, B, w) == splat(reconstruct(a, B), w) to float32 rounding, light leaving
    the image dropped in both."""
    a, b, w = _case()
    ref = np.asarray(splat.splat(basis_lib.reconstruct(a.reshape(-1, R1, C), b).reshape(H, W, K, K, C), w))
    got = np.asarray(lowrank.splat_lowrank(a, b, w))
    np.testing.assert_allclose(got, ref, atol=2e-5 * np.abs(ref).max())


@pytest.mark.slow
def test_gradients_equal_those_through_the_splat():
    """d<out, c>/da and d<out, c>/dw through the FFTs equal those through the dense splat."""
    a, b, w = _case(1)
    c = jax.random.normal(jax.random.key(0), (2, H, W, C))

    def dense(a, w):
        f = basis_lib.reconstruct(a.reshape(-1, R1, C), b).reshape(H, W, K, K, C)
        return jnp.vdot(splat.splat(f, w), c)

    def fft(a, w):
        return jnp.vdot(lowrank.splat_lowrank(a, b, w), c)

    for i in (0, 1):
        g_ref = np.asarray(jax.grad(dense, argnums=i)(a, w))
        g = np.asarray(jax.grad(fft, argnums=i)(a, w))
        np.testing.assert_allclose(g, g_ref, atol=5e-5 * np.abs(g_ref).max())


@pytest.mark.slow
def test_relight_lowrank_samples_the_patterns_through_the_mask():
    """relight_lowrank equals splat_lowrank of the masked coefficients with the patterns sampled
    at the correspondence (sssjax.splat.sample_projector), and a zero mask relights nothing."""
    a, b, _ = _case(2)
    rng = np.random.default_rng(3)
    corr = jnp.asarray(np.stack([rng.uniform(0, 15, (H, W)), rng.uniform(0, 11, (H, W))], -1), jnp.float32)
    mask = jnp.asarray(rng.random((H, W)) > 0.3)
    pats = jnp.asarray(rng.random((3, 12, 16, C)), jnp.float32)
    got = np.asarray(lowrank.relight_lowrank(a, b, corr, mask, pats))
    w = splat.sample_projector(pats, jnp.where(mask[..., None], corr, jnp.nan))
    ref = np.asarray(lowrank.splat_lowrank(jnp.where(mask[..., None, None], a, 0.0), b, w))
    np.testing.assert_allclose(got, ref, atol=1e-6 * np.abs(ref).max())
    zero = np.asarray(lowrank.relight_lowrank(a, b, corr, jnp.zeros((H, W), bool), pats))
    assert np.abs(zero).max() == 0.0


def test_fft_size_is_the_smallest_7_smooth_size():
    """fft_size(n) is the smallest m >= n whose prime factors are all 2, 3, 5 or 7 (brute force
    up to 3300, e.g. the paper's padded 3064 -> 3072 and 3264 -> 3360)."""

    def smooth(m):
        for p in (2, 3, 5, 7):
            while m % p == 0:
                m //= p
        return m == 1

    got = [lowrank.fft_size(n) for n in range(1, 3301)]
    want = [next(m for m in range(n, 2 * n + 8) if smooth(m)) for n in range(1, 3301)]
    assert got == want
    assert (lowrank.fft_size(3064), lowrank.fft_size(3264)) == (3072, 3360)


def test_planar_layout_relights_the_same_images():
    """splat_planar of the planar coefficients and relight_planar equal splat_lowrank /
    relight_lowrank of the (H, W, R', C) map."""
    a, b, w = _case(4)
    ap = lowrank.to_planar(a)
    assert ap.shape == (R1, C, H, W)
    np.testing.assert_array_equal(
        np.asarray(lowrank.splat_planar(ap, b, w)), np.asarray(lowrank.splat_lowrank(a, b, w))
    )
    rng = np.random.default_rng(5)
    corr = jnp.asarray(np.stack([rng.uniform(0, 15, (H, W)), rng.uniform(0, 11, (H, W))], -1), jnp.float32)
    mask = jnp.asarray(rng.random((H, W)) > 0.3)
    pats = jnp.asarray(rng.random((2, 12, 16, C)), jnp.float32)
    np.testing.assert_array_equal(
        np.asarray(lowrank.relight_planar(ap, b, corr, mask, pats)),
        np.asarray(lowrank.relight_lowrank(a, b, corr, mask, pats)),
    )
