"""Low-rank footprint basis (docs/fidelity.md; docs/design.md "Footprints may be held in a low-rank basis").

A footprint is held per channel as ``F_x[.., c] = sum_{r=0}^{R} a_{x,r,c} B_r[.., c]`` with
``B_0`` the (normalised) mean tile and ``B_1..B_R`` the leading principal components: ``R + 1``
coefficients per pixel and channel instead of ``K^2``. On the virtual rig's presets ``R = 8``
keeps 99.9 % of the footprint variance.

The basis is orthonormal per channel (``sum_d B_r[d, c] B_s[d, c] = delta_rs``), so projecting
is one contraction and the coefficients have the footprints' own scale.

Pure NumPy / JAX functions; no state.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def fit_basis(tiles: np.ndarray, rank: int, *, max_samples: int = 20000, seed: int = 0, deltas: int = 0) -> np.ndarray:
    """Per-channel PCA basis of footprint tiles.

    Args:
      tiles: ``(N, K, K, C)`` footprints (e.g. crop targets); non-finite rows are dropped.
      rank: ``R``, the number of principal components beside the mean (>= 0).
      max_samples: PCA on at most this many tiles (a fixed random subset).
      deltas: add unit impulses at the centre (1) and its 4-neighbours (5) or 3x3 (9) to the
        span: crop targets are blurred by the dot's spread over several pixels, so their
        components miss the sharp direct peak the true footprints have.

    Returns:
      ``(R + 1 + deltas, K, K, C)`` float32, orthonormal per channel; ``[0]`` spans the mean tile.
    """
    tiles = np.asarray(tiles, np.float32)
    if tiles.ndim != 4:
        raise ValueError(f"tiles: expected (N, K, K, C), got shape {tiles.shape}")
    if rank < 0:
        raise ValueError(f"rank must be >= 0, got {rank}")
    n, k, _, c = tiles.shape
    if rank + 1 > k * k:
        raise ValueError(f"rank {rank} + 1 exceeds the K^2 = {k * k} values of a tile")
    tiles = tiles[np.isfinite(tiles).all(axis=(1, 2, 3))]
    if len(tiles) < rank + 1:
        raise ValueError(f"fit_basis: {len(tiles)} finite tiles, need at least rank + 1 = {rank + 1}")
    if len(tiles) > max_samples:
        pick = np.random.default_rng(seed).choice(len(tiles), max_samples, replace=False)
        tiles = tiles[np.sort(pick)]
    if deltas not in (0, 1, 5, 9):
        raise ValueError(f"deltas must be 0, 1, 5 or 9, got {deltas}")
    offs = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)][:deltas]
    imp = np.zeros((len(offs), k * k))
    for i, (dy, dx) in enumerate(offs):
        imp[i, (k // 2 + dy) * k + k // 2 + dx] = 1.0
    out = np.zeros((rank + 1 + len(offs), k, k, c), np.float32)
    for ch in range(c):
        x = tiles[..., ch].reshape(len(tiles), k * k).astype(np.float64)
        mean = x.mean(0)
        _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
        span = np.concatenate([mean[None], vt[:rank], imp], 0).T  # (K^2, R + 1 + deltas)
        q, r = np.linalg.qr(span)
        q = q * np.sign(np.where(np.diag(r) == 0, 1.0, np.diag(r)))[None]  # B_0 points along the mean
        out[..., ch] = q.T.reshape(len(out), k, k)
    return out


def project(footprints, basis):
    """Coefficients ``(..., R + 1, C)`` of footprints ``(..., K, K, C)`` in an orthonormal basis
    ``(R + 1, K, K, C)``: ``a_r = <F, B_r>`` per channel (the least-squares projection)."""
    return jnp.einsum("...ijc,rijc->...rc", footprints, basis)


def reconstruct(coeffs, basis):
    """Footprints ``(..., K, K, C)`` from coefficients ``(..., R + 1, C)``: ``sum_r a_r B_r``."""
    return jnp.einsum("...rc,rijc->...ijc", coeffs, basis)


def explained_variance(tiles: np.ndarray, basis: np.ndarray) -> float:
    """Fraction of the tiles' energy (sum of squares) the basis captures: ``||P F||^2 / ||F||^2``."""
    tiles = np.asarray(tiles, np.float64)
    a = np.einsum("nijc,rijc->nrc", tiles, basis)
    return float(np.sum(a**2) / max(np.sum(tiles**2), 1e-30))
