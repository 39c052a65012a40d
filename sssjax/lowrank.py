"""Relighting with low-rank footprints: ``r + 1`` FFT convolutions instead of a ``K^2`` splat.

With footprints in a basis (:mod:`sssjax.basis`), ``F_x = sum_r a_{x,r} B_r`` per channel, the
splat of docs/design.md "Light transport and footprints",

    C[y] = sum_x F_x[y - x + K//2] w_x,          w_x = P(pi(x)) (bilinear),

becomes a sum of convolutions of per-pixel coefficient-times-colour images with fixed kernels:

    C = sum_r  B_r * (a_r w)                      (* : 2-D convolution centred at K//2, per channel)

done here by FFT, accumulated over ``r`` in the frequency domain so memory holds one transform
per pattern and channel whatever the rank. The cost is ``(r + 1)`` forward FFTs and one inverse
per pattern and channel: it grows with the pixels and the rank, not with ``K^2``. The operator is
linear in ``a`` and in ``w`` and differentiable in both (``jax.grad`` through the FFTs).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from sssjax.splat import sample_projector


def _kernels(basis: jax.Array, shape: tuple[int, int]) -> jax.Array:
    """Basis tiles ``(R+1, K, K, C)`` as circular kernels on the padded grid ``shape``, FFT'd:
    ``g[t] = B[t + K//2]`` at index ``t`` mod the size; returns ``(R+1, Hp, Wp//2+1, C)``."""
    hp, wp = shape
    k = basis.shape[1]
    g = jnp.pad(basis, ((0, 0), (0, hp - k), (0, wp - k), (0, 0)))
    g = jnp.roll(g, (-(k // 2), -(k // 2)), axis=(1, 2))
    return jnp.fft.rfft2(g, axes=(1, 2))


@jax.jit
def splat_lowrank(coeffs: jax.Array, basis: jax.Array, weights: jax.Array) -> jax.Array:
    """``splat`` of low-rank footprints by FFT.

    Args:
      coeffs: ``(H, W, R + 1, C)`` per-pixel basis coefficients (zero where no footprint).
      basis: ``(R + 1, K, K, C)`` tiles (any basis; orthonormality is not needed here).
      weights: ``(P, H, W, C)`` projector colour at each pixel's correspondence.

    Returns ``(P, H, W, C)``, equal to :func:`sssjax.splat.splat` of the reconstructed
    footprints to float32 rounding (light leaving the image is dropped, as there).
    """
    h, w, r1, c = coeffs.shape
    k = basis.shape[1]
    shape = (h + k, w + k)  # room for the kernel's reach: no circular wrap-around
    gf = _kernels(basis.astype(jnp.float32), shape)

    def one_pattern(wp):
        def add(acc, r):
            v = coeffs[:, :, r, :] * wp  # (H, W, C)
            vf = jnp.fft.rfft2(v, s=shape, axes=(0, 1))
            return acc + vf * gf[r], None

        acc0 = jnp.zeros((shape[0], shape[1] // 2 + 1, c), jnp.complex64)
        acc, _ = lax.scan(add, acc0, jnp.arange(r1))
        return jnp.fft.irfft2(acc, s=shape, axes=(0, 1))[:h, :w]

    return lax.map(one_pattern, weights).astype(coeffs.dtype)


@jax.jit
def relight_lowrank(
    coeffs: jax.Array, basis: jax.Array, correspondence: jax.Array, mask: jax.Array, patterns: jax.Array
) -> jax.Array:
    """Relight ``P`` projector patterns at once from low-rank footprints (pure, jitted).

    Args:
      coeffs: ``(H, W, R + 1, C)`` coefficients; basis: ``(R + 1, K, K, C)``.
      correspondence: ``(H, W, 2)`` ``(x_p, y_p)``, NaN where invalid; mask: ``(H, W)`` bool,
        the pixels whose light is relit.
      patterns: ``(P, Hp, Wp, C)`` linear projector images.

    Returns ``(P, H, W, C)`` relit images (before the colour matrix).
    """
    corr = jnp.where(mask[..., None], correspondence, jnp.nan)
    weights = sample_projector(patterns, corr)
    return splat_lowrank(jnp.where(mask[..., None, None], coeffs, 0.0), basis, weights)
