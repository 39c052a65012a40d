"""Low-rank relighting by FFT (sssjax.lowrank) against the splat of the reconstructed footprints."""

from __future__ import annotations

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
