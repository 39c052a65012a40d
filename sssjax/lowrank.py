"""Relighting with low-rank footprints: ``r + 1`` FFT convolutions instead of a ``K^2`` splat.

With footprints in a basis (:mod:`sssjax.basis`), ``F_x = sum_r a_{x,r} B_r`` per channel, the
splat of docs/design.md "Light transport and footprints",

    C[y] = sum_x F_x[y - x + K//2] w_x,          w_x = P(pi(x)) (bilinear),

becomes a sum of convolutions of per-pixel coefficient-times-colour images with fixed kernels:

    C = sum_r  B_r * (a_r w)                      (* : 2-D convolution centred at K//2, per channel)

done here by FFT, accumulated over ``r`` in the frequency domain so memory holds one transform
per pattern and channel whatever the rank. The transforms run on planar arrays
``(R + 1, C, H, W)`` (:func:`to_planar`), padded to sizes of small primes (:func:`fft_size`).
The cost is ``(r + 1)`` forward FFTs and one inverse per pattern and channel: it grows with
the pixels and the rank, not with ``K^2``. The operator is linear in ``a`` and in ``w`` and
differentiable in both (``jax.grad`` through the FFTs).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax import lax

from sssjax.splat import projector_light


def fft_size(n: int) -> int:
    """The smallest ``m >= n`` whose prime factors are 2, 3, 5 and 7: the FFT sizes pocketfft /
    ducc transform fastest (a padded side of 3064 = 8 x 383 transforms slower than 3072)."""
    m = max(int(n), 1)
    while True:
        x = m
        for p in (2, 3, 5, 7):
            while x % p == 0:
                x //= p
        if x == 1:
            return m
        m += 1


def _spectra(basis: jax.Array, shape: tuple[int, int]) -> jax.Array:
    """Basis tiles ``(R+1, K, K, C)`` as circular kernels on the padded grid ``shape``, FFT'd:
    ``g[t] = B[t + K//2]`` at index ``t`` mod the size; returns ``(R+1, C, Hp, Wp//2+1)`` (planar:
    every transform is over the two last, contiguous axes). One tile at a time (``lax.map``), so
    the padded real kernels never exist all at once (2 GB at the paper's scale)."""
    hp, wp = shape
    k = basis.shape[1]

    def one(tile):  # (K, K, C)
        g = jnp.pad(jnp.moveaxis(tile.astype(jnp.float32), -1, 0), ((0, 0), (0, hp - k), (0, wp - k)))
        return jnp.fft.rfft2(jnp.roll(g, (-(k // 2), -(k // 2)), axis=(1, 2)))

    return lax.map(one, basis)


def to_planar(coeffs: jax.Array) -> jax.Array:
    """``(H, W, R + 1, C)`` coefficients -> the planar layout ``(R + 1, C, H, W)`` the FFTs read."""
    return jnp.transpose(coeffs, (2, 3, 0, 1))


def _splat_planar(coeffs_p: jax.Array, basis: jax.Array, weights_of: Callable, n: int, mask: jax.Array | None):
    """Core of :func:`splat_planar`: pattern ``i``'s weights ``(H, W, C)`` are ``weights_of(i)``
    (made inside the loop, so no ``(P, H, W, C)`` weights array is needed)."""
    r1, c, h, w = coeffs_p.shape
    k = basis.shape[1]
    shape = (fft_size(h + k), fft_size(w + k))  # room for the kernel's reach: no circular wrap-around
    gf = _spectra(basis, shape)

    def one_pattern(i):
        wp = jnp.moveaxis(weights_of(i), -1, 0)  # (C, H, W)

        def add(acc, r):
            v = lax.dynamic_index_in_dim(coeffs_p, r, 0, keepdims=False) * wp
            if mask is not None:  # light off the mask never enters (not even as 0 * inf)
                v = jnp.where(mask[None], v, 0.0)
            g = lax.dynamic_index_in_dim(gf, r, 0, keepdims=False)
            return acc + jnp.fft.rfft2(v, s=shape) * g, None

        acc0 = jnp.zeros((c, shape[0], shape[1] // 2 + 1), jnp.complex64)
        acc, _ = lax.scan(add, acc0, jnp.arange(r1))
        return jnp.moveaxis(jnp.fft.irfft2(acc, s=shape)[:, :h, :w], 0, -1)

    return lax.map(one_pattern, jnp.arange(n)).astype(coeffs_p.dtype)


@jax.jit
def splat_planar(coeffs_p: jax.Array, basis: jax.Array, weights: jax.Array) -> jax.Array:
    """:func:`splat_lowrank` of planar coefficients ``(R + 1, C, H, W)`` (:func:`to_planar`): the
    layout in which every FFT reads contiguous planes (a full-resolution view: no strided reads of
    an ``(H, W, R + 1, C)`` array, and no second copy of it). Returns ``(P, H, W, C)``."""
    return _splat_planar(coeffs_p, basis, lambda i: weights[i], weights.shape[0], None)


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
    return splat_planar(to_planar(coeffs), basis, weights)


@jax.jit
def relight_planar(
    coeffs_p: jax.Array,
    basis: jax.Array,
    correspondence: jax.Array,
    mask: jax.Array,
    patterns: jax.Array,
    extent: jax.Array | None = None,
) -> jax.Array:
    """:func:`relight_lowrank` of planar coefficients ``(R + 1, C, H, W)``, each pattern sampled
    and masked inside the loop: the memory of a full-resolution view is the coefficients, the
    basis' spectra, the output and one pattern's transforms. Returns ``(P, H, W, C)``.
    ``extent``: box projector pixels (:func:`sssjax.splat.projector_light`); None: bilinear."""
    corr = jnp.where(mask[..., None], correspondence, jnp.nan)
    return _splat_planar(
        coeffs_p, basis, lambda i: projector_light(patterns[i][None], corr, extent)[0], patterns.shape[0], mask
    )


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
    return relight_planar(to_planar(coeffs), basis, correspondence, mask, patterns)
