"""Light transport in the gather form: each camera pixel's row of the transport, refined from the
view's captures pixel by pixel in closed form (docs/fidelity.md, "A local refinement: the gather
form").

The splat (docs/design.md, "Light transport and footprints") sends each pixel's light out:

    C[y] = sum_x F_x[y - x + K//2] (m w)[x]                     (w = P(pi(x)), m the object mask)

Re-indexed by the tile offset ``t = y - x + K//2`` it gathers each pixel's light in:

    C[y] = sum_t G_y[t] (m w)[y - t + K//2],      G_y[t] = F_{y - t + K//2}[t],

``G_y`` the pixel's *gather kernel*: what each neighbour sends it. With ``G_y`` in the footprint
basis, ``G_y = sum_r b_{y,r} B_r`` per channel, a capture is a per-pixel inner product

    C[y] = sum_r b_{y,r} Phi_r[y],        Phi_r = B_r (*) (m w)        (the basis' features),

``Phi_r`` the splat of the constant coefficient 1 of term ``r`` inside the mask: one FFT
convolution per term, known before anything is solved. So the refinement's data term
``sum_e ||m (C_e - E_e)||^2`` separates into one ``R' x R'`` least-squares problem per pixel and
channel, solved exactly (no conjugate gradients over the image): the cost is the features' FFTs
once, not ``2 E (R' + 1)`` FFTs per iteration. Relighting a pattern is the same inner product
with that pattern's features. ``G_y = F_y`` where footprints vary slowly over ``K``: the
prediction's coefficients at ``y`` are the prior.

Shapes: ``E`` light frames, ``H x W`` camera pixels, ``R'`` basis terms, ``C`` channels.
"""

from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import scipy.fft
from jax import lax

from sssjax.lowrank import _spectra, fft_size
from sssjax.tiles import bucket_count, grown_span
from sssjax.splat import projector_light


def _feature_fn(basis: jax.Array, h: int, w: int, *, wrap_rows: bool = False):
    """``phi(weights (H, W, C), mask, rows=slice(0, H)) -> (R', C, H', W)``: the basis' features
    of one pattern's weights (``B_r (*) (m w)``, centred at ``K // 2``; light off the image is
    dropped) on the rows ``rows`` (``H'`` of them). ``wrap_rows``: no padding along the rows, so the
    first and last ``K // 2`` rows' features hold light wrapped around from the other end (a band's
    window, whose outer rows are discarded: pass the band's ``rows``).

    The inverse transform is ``irfft2`` in its two passes, the rows' inverse FFT first and the
    columns' real inverse on the kept rows only: the same features (to float rounding) at 2/3 of
    the second pass's cost for a band's window of ``2 K`` rows and ``K`` rows of halo
    (docs/measurements.md has its timing)."""
    k = basis.shape[1]
    shape = (fft_size(h if wrap_rows else h + k), fft_size(w + k))
    spec = _spectra(basis, shape)  # (R', C, Hp, Wf)

    def phi(weights, mask, rows: slice = slice(0, h)):
        v = jnp.where(mask[None], jnp.moveaxis(weights, -1, 0), 0.0)  # (C, H, W); no 0 * NaN
        vf = jnp.fft.rfft2(v, s=shape)
        z = jnp.fft.ifft(spec * vf[None], axis=-2)[..., rows, :]
        return jnp.fft.irfft(z, n=shape[1], axis=-1)[..., :w]

    return phi


@jax.jit
def features(basis: jax.Array, weights: jax.Array, mask: jax.Array) -> jax.Array:
    """The basis' features of each light frame, ``Phi_{e,r} = B_r (*) (m w_e)``.

    Args:
      basis: ``(R', K, K, C)`` footprint basis; weights: ``(E, H, W, C)`` each frame's pattern at
        each pixel's correspondence; mask: ``(H, W)`` bool, the pixels whose light counts.

    Returns ``(E, R', C, H, W)``: ``sum_r b_r Phi_{e,r}`` is the capture of gather kernels ``b``.
    """
    phi = _feature_fn(basis, *mask.shape)
    return lax.map(lambda wt: phi(wt, mask), weights)


def render(rows: jax.Array, feats: jax.Array) -> jax.Array:
    """Captures ``(E, H, W, C)`` of gather kernels ``rows (H, W, R', C)`` from ``features``'
    ``(E, R', C, H, W)``: ``C_e[y] = sum_r b_{y,r} Phi_{e,r}[y]``."""
    return jnp.einsum("erchw,hwrc->ehwc", feats, rows)


def transport_rows(footprints: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Each pixel's gather kernel of a footprint field: ``G_y[t] = (m F)_{y - t + K//2}[t]`` (the
    module docstring's re-indexing; zero where the source is off the image or off ``mask``), so
    ``C[y] = sum_t G_y[t] w[y - t + K//2]`` is the splat of ``m F`` with light ``w``. For measuring
    how well a basis holds the rows (``experiments/ablate_row_basis.py``), not for the solves.

    Args:
      footprints: ``(H, W, K, K, C)`` ``F_x``, the footprint sent out by pixel ``x``.
      mask: ``(H, W)`` bool, the pixels whose light counts.

    Returns ``(H, W, K, K, C)`` float32 ``G_y``.
    """
    f = np.asarray(footprints, np.float32)
    if f.ndim != 5 or f.shape[2] != f.shape[3] or np.shape(mask) != f.shape[:2]:
        raise ValueError(f"footprints: expected (H, W, K, K, C) with mask (H, W), got {f.shape} and {np.shape(mask)}")
    f = f * np.asarray(mask, np.float32)[:, :, None, None, None]
    h, w, k = f.shape[:3]
    g = np.zeros_like(f)

    def part(d: int, n: int) -> tuple[slice, slice]:  # (source, receiver) index ranges, y = x - d
        return slice(max(d, 0), n + min(d, 0)), slice(max(-d, 0), n + min(-d, 0))

    for ty in range(k):
        ys, yr = part(k // 2 - ty, h)
        for tx in range(k):
            xs, xr = part(k // 2 - tx, w)
            g[yr, xr, ty, tx] = f[ys, xs, ty, tx]
    return g


def span_vectors(gram: jax.Array, *, rtol: float = 1e-5) -> jax.Array:
    """The orthonormal eigenvectors ``(E, J)`` of an ``(E, E)`` Gram matrix of the light frames'
    patterns whose eigenvalue exceeds ``rtol`` times the largest (``J`` is data dependent: call
    outside ``jit``). Rotating the frames and their weights by them (``w'_j = sum_e V_ej w_e``,
    ``E'_j = sum_e V_ej E_e``) keeps every per-pixel least squares over the frames up to a
    constant, the residual in the dropped directions, where no pattern puts light: e.g. a
    three-step phase shift spans ``{1, cos, sin}``, so the white frame and 54 PSP frames are 37."""
    lam, vec = (np.asarray(x) for x in jnp.linalg.eigh(gram))
    return jnp.asarray(vec[:, lam > rtol * lam[-1]])  # selected on the host: no compile per J


def pattern_span(patterns: jax.Array, *, rtol: float = 1e-5) -> jax.Array:
    """:func:`span_vectors` of the frames' projector images ``(E, Hp, Wp, C)``: sampling at the
    correspondence is linear, so the weights span no more than their patterns (a view too large
    for :func:`span`: rotate each band's frames by these ``(E, J)``)."""
    return span_vectors(_gram(patterns), rtol=rtol)


def span(weights: jax.Array, frames: jax.Array, mask: jax.Array, *, rtol: float = 1e-5) -> tuple[jax.Array, jax.Array]:
    """The light frames rotated onto the span of their weights over ``mask`` (pixels and channels;
    :func:`span_vectors`): ``(weights, frames)`` ``(J, H, W, C)``, ``J <= E``."""
    m = mask[None, :, :, None].astype(weights.dtype)
    return rotate(span_vectors(_gram(weights * m), rtol=rtol), weights, frames)


def _gram(x: jax.Array) -> jax.Array:
    """The ``(E, E)`` Gram matrix of ``E`` frames ``(E, ...)``, at full float32 precision (a GPU's
    default TF32 matmul would blur the exact zeros :func:`span_vectors` drops)."""
    flat = jnp.reshape(x, (x.shape[0], -1))
    return jnp.matmul(flat, flat.T, precision=lax.Precision.HIGHEST)


def rotate(vectors: jax.Array, *frames: jax.Array) -> tuple[jax.Array, ...]:
    """Each of ``frames`` ``(E, ...)`` rotated by the span vectors ``(E, J)`` of
    :func:`span_vectors` / :func:`pattern_span`: ``sum_e V_ej x_e``, ``(J, ...)`` each (at full
    float32 precision: a GPU's default TF32 matmul would make the rotation inexact)."""
    v = jnp.asarray(vectors)
    hi = lax.Precision.HIGHEST
    return tuple(jnp.einsum("ej,e...->j...", v.astype(jnp.asarray(f).dtype), f, precision=hi) for f in frames)


def _pairs(r1: int) -> list[tuple[int, int]]:
    """The upper triangle's ``(i, j)``, ``i <= j``, row by row: the packed order of
    :func:`normal_equations`' ``N``."""
    return [(i, j) for i in range(r1) for j in range(i, r1)]


def _pair_index(r1: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_pairs` as two index arrays ``(i, j)``: ``f[ii] * f[jj]`` is the packed products."""
    ii, jj = (np.asarray(x) for x in zip(*_pairs(r1)))
    return ii, jj


@functools.partial(jax.jit, static_argnames=("crop",))
def normal_equations(
    basis: jax.Array, weights: jax.Array, frames: jax.Array, mask: jax.Array, *, crop: int = 0
) -> tuple[jax.Array, jax.Array]:
    """Every pixel's normal equations of the captures in the gather form,
    ``N_y = sum_e Phi_e[y] Phi_e[y]^T`` and ``q_y = sum_e Phi_e[y] E_e[y]`` per channel, one light
    frame's features at a time (no ``(E, R', C, H, W)`` array): ``b^T N_y b - 2 q_y . b`` is
    ``sum_e (Phi_e[y] . b - E_e[y])^2`` up to a constant. Pixels last and ``N`` symmetric-packed
    (its upper triangle, :func:`_pairs`' order), so every per-pixel operation here and in
    :func:`solve_rows` is a vector operation over contiguous pixels.

    Args:
      basis: ``(R', K, K, C)``; weights: ``(E, H, W, C)`` the frames' patterns at each pixel's
        correspondence (or their :func:`span`); frames: ``(E, H, W, C)`` the captures (black
        subtracted, the coefficients' units and colour basis); mask: ``(H, W)`` bool, the object.
      crop: the equations of rows ``[crop, H - crop)`` only (a band's window; ``crop >= K // 2``
        needs no padding of the rows' FFTs: the features' reach stays inside the window).

    Returns ``N (C, R'(R'+1)/2, H', W)`` and ``q (C, R', H', W)`` (``H' = H - 2 crop``; zero off
    ``mask``).
    """
    h, w = mask.shape
    r1, c = basis.shape[0], basis.shape[-1]
    phi = _feature_fn(basis, h, w, wrap_rows=crop >= basis.shape[1] // 2)
    keep = slice(crop, h - crop)
    m = mask[keep].astype(frames.dtype)
    ii, jj = _pair_index(r1)

    def add(acc, ef):
        wt, frame = ef
        f = jnp.swapaxes(phi(wt, mask, keep), 0, 1) * m  # (C, R', H', W)
        e = jnp.moveaxis(frame[keep], -1, 0)[:, None]  # (C, 1, H', W)
        return (acc[0] + f[:, ii] * f[:, jj], acc[1] + f * e), None

    init = (jnp.zeros((c, len(ii), h - 2 * crop, w), frames.dtype), jnp.zeros((c, r1, h - 2 * crop, w), frames.dtype))
    (n, q), _ = lax.scan(add, init, (weights, frames))
    return n, q


def _aligned(shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
    """An uninitialised host array starting on a 64-byte boundary: ``jax.device_put`` on the CPU
    wraps such an array without copying it (numpy's own allocations are 16-byte aligned, and are
    copied)."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = np.empty(nbytes + 64, np.uint8)
    start = (-raw.ctypes.data) % 64
    return raw[start : start + nbytes].view(dtype).reshape(shape)


def host_spectra(basis: jax.Array, h: int, w: int) -> tuple[np.ndarray, tuple[int, int]]:
    """The basis' spectra for :func:`normal_equations_host` on windows of ``h x w`` (no padding
    of the rows, as :func:`normal_equations` with ``crop >= K // 2``): ``(C, R', Hp, Wf)``
    complex64 on the host, channel first, and the FFT grid ``(Hp, Wp)``."""
    shape = (fft_size(h), fft_size(w + basis.shape[1]))
    return np.ascontiguousarray(np.swapaxes(np.asarray(_spectra(basis, shape)), 0, 1)), shape


def _host_features(
    out: np.ndarray,
    spectra: tuple[np.ndarray, tuple[int, int]],
    weights: np.ndarray,
    mask: np.ndarray,
    keep: slice,
    scratch: np.ndarray,
    fft_workers: int,
) -> None:
    """One pattern's features on the rows ``keep`` of its window, ``B_r (*) (m w)`` as
    :func:`_feature_fn` computes them (the rows' inverse first, the columns' real inverse on the
    kept rows), by ``scipy.fft``, written into ``out`` ``(C, R', H', W)``. ``weights (H, W, C)``,
    ``mask (H, W)`` bool; ``scratch`` a complex64 array of the spectra's shape."""
    spec, shape = spectra
    v = np.where(mask[None], np.moveaxis(np.asarray(weights, np.float32), -1, 0), np.float32(0.0))
    vf = scipy.fft.rfft2(v, s=shape, workers=fft_workers)
    np.multiply(spec, vf[:, None], out=scratch)
    z = scipy.fft.ifft(scratch, axis=-2, overwrite_x=True, workers=fft_workers)[..., keep, :]
    out[...] = scipy.fft.irfft(z, n=shape[1], axis=-1, workers=fft_workers)[..., : mask.shape[1]]


@functools.partial(jax.jit, donate_argnums=(0, 1))
def _accumulate(normal: jax.Array, rhs: jax.Array, feats: jax.Array, frames: jax.Array, mask: jax.Array):
    """``N += sum_b (m f_b)_i (m f_b)_j`` (packed, :func:`_pairs`) and ``q += sum_b (m f_b) E_b``
    for a batch of frames' features ``feats (B, C, R', H, W)`` and captures ``frames (B, C, H, W)``,
    ``mask (H, W)`` float: one pass over ``N`` for the batch (``N`` is the largest array of a band,
    and its update is bound by memory). ``normal``, ``rhs`` are donated."""
    ii, jj = _pair_index(feats.shape[2])
    f = [feats[b] * mask for b in range(feats.shape[0])]
    return normal + sum(x[:, ii] * x[:, jj] for x in f), rhs + sum(x * frames[b][:, None] for b, x in enumerate(f))


def normal_equations_host(
    spectra: tuple[np.ndarray, tuple[int, int]],
    weights: np.ndarray,
    frames: np.ndarray,
    mask: np.ndarray,
    *,
    crop: int,
    batch: int = 4,
    fft_workers: int = 1,
) -> tuple[jax.Array, jax.Array]:
    """:func:`normal_equations` (``crop >= K // 2``) with the features' FFTs on the host by
    ``scipy.fft`` (pocketfft), the same equations to float rounding (tested). On the CPU pocketfft
    transforms a band's features faster than XLA's FFT, mostly along the rows, which it
    vectorises across columns (docs/measurements.md, "The full method at the paper's scale"). Each frame's
    features are computed into a 64-byte-aligned batch buffer that the accumulation
    (:func:`_accumulate`, jitted) reads without a copy, ``batch`` frames per pass over ``N``.

    Args:
      spectra: :func:`host_spectra` of the basis for this window's ``(H, W)``.
      weights, frames: ``(E, H, W, C)`` host arrays (as :func:`normal_equations`); mask ``(H, W)``.
      crop: the equations of rows ``[crop, H - crop)``. fft_workers: scipy.fft's threads.

    Returns ``N (C, R'(R'+1)/2, H', W)`` and ``q (C, R', H', W)`` (device arrays).
    """
    spec, shape = spectra
    c, r1 = spec.shape[:2]
    h, w = mask.shape
    if shape[0] != fft_size(h) or shape[1] < w:
        raise ValueError(f"spectra: made for an FFT grid of {shape}, not for this window of {h} x {w} (host_spectra)")
    mask = np.asarray(mask, bool)
    keep, hk = slice(crop, h - crop), h - 2 * crop
    m = jnp.asarray(mask[keep], jnp.float32)
    normal = jnp.zeros((c, r1 * (r1 + 1) // 2, hk, w), jnp.float32)
    rhs = jnp.zeros((c, r1, hk, w), jnp.float32)
    scratch = np.empty(spec.shape, np.complex64)
    fbuf, ebuf = _aligned((batch, c, r1, hk, w)), _aligned((batch, c, hk, w))
    n_frames = weights.shape[0]
    for e0 in range(0, n_frames, batch):
        for b in range(batch):
            e = e0 + b
            if e >= n_frames:  # a short last batch: frames with no features add nothing
                fbuf[b], ebuf[b] = 0.0, 0.0
                continue
            _host_features(fbuf[b], spectra, weights[e], mask, keep, scratch, fft_workers)
            ebuf[b] = np.moveaxis(np.asarray(frames[e][keep], np.float32), -1, 0)
        normal, rhs = _accumulate(normal, rhs, jax.device_put(fbuf), jax.device_put(ebuf), m)
        jax.block_until_ready(normal)  # the buffers are rewritten next
    return normal, rhs


def _unpack(packed: jax.Array, r1: int) -> jax.Array:
    """The full matrices ``(H, W, C, R', R')`` of a symmetric-packed ``(C, R'(R'+1)/2, H, W)``
    array (:func:`_pairs`), each pixel's matrix contiguous, as a batched factorisation reads it."""
    pos = {p: t for t, p in enumerate(_pairs(r1))}
    idx = np.array([[pos[(min(i, j), max(i, j))] for j in range(r1)] for i in range(r1)])
    return jnp.transpose(packed[:, idx], (3, 4, 0, 1, 2))


# jaxlib's CPU LAPACK kernels deal a large batch out over XLA's thread pool, and two such calls
# from two Python threads at once deadlock (docs/measurements.md, "Views at once"): the batched
# Cholesky of solve_rows runs one call at a time in a process.
_LAPACK = threading.Lock()


def solve_rows(
    coeffs: jax.Array,
    normal: jax.Array,
    rhs: jax.Array,
    mask: jax.Array,
    *,
    gain_damping: float = 0.01,
    shape_damping: float = 0.1,
    shapes: bool = True,
) -> jax.Array:
    """Gather kernels ``b (H, W, R', C)`` that reproduce the view's own captures, the prediction
    as the prior, pixel by pixel and in closed form from :func:`normal_equations`' ``N``, ``q`` (the
    gather form of :func:`sssjax.inference.energy_gains_lowrank` followed by
    :func:`sssjax.inference.refine_coefficients_lowrank`):

        gains:   g_y = argmin_g  sum_e (g Phi_e[y] . a_y - E_e[y])^2 + lam_g,y (g - 1)^2
                     = 1 + (a^T q - a^T N a) / ((1 + gain_damping) a^T N a)
        shapes:  b_y = g_y a_y + (N + lam_s,y I)^-1 (q - N g_y a_y)

    per pixel ``y`` of ``mask`` and channel, each damping relative to that pixel's own normal
    equations (``lam_g,y = gain_damping a^T N a``, ``lam_s,y = shape_damping`` times the mean of
    ``N``'s diagonal), so the solve needs nothing of the other pixels and a view is solved band by
    band. ``shape_damping`` = 0.1 was chosen on the demo's validation view (docs/fidelity.md, "A
    local refinement"). ``N + lam I`` is solved by Cholesky.

    Args:
      coeffs: ``(H, W, R', C)`` predicted coefficients ``a`` (the prior: ``G_y = F_y``).
      normal, rhs: ``(C, R'(R'+1)/2, H, W)``, ``(C, R', H, W)`` (:func:`normal_equations`).
      mask: ``(H, W)`` bool, the object's pixels. shapes: False: the gains only.

    Returns ``(H, W, R', C)`` gather kernels (the prior's coefficients off ``mask``), computed.
    Where the native CPU kernels are built (:mod:`sssjax.kernels`) they solve it
    (:func:`sssjax.kernels.ops.packed_solve`: 16 pixels per vector operation, several times
    faster than the batched LAPACK path, docs/measurements.md), on the calling thread; else XLA's
    batched Cholesky, one call at a time across threads (:data:`_LAPACK`).
    """
    if coeffs.shape[2] <= 32 and _native_solve():
        return jax.block_until_ready(
            _solve_native(
                coeffs, normal, rhs, mask, gain_damping=float(gain_damping), shape_damping=float(shape_damping),
                shapes=bool(shapes),
            )
        )  # fmt: skip
    with _LAPACK:
        return jax.block_until_ready(
            _solve_rows(
                coeffs, normal, rhs, mask, gain_damping=gain_damping, shape_damping=shape_damping, shapes=shapes
            )
        )


def _native_solve() -> bool:
    """Whether :func:`solve_rows` runs in the native kernel (built, registered, the CPU backend)."""
    from sssjax.kernels import ops

    return ops.available()


@functools.partial(jax.jit, static_argnames=("gain_damping", "shape_damping", "shapes"))
def _solve_native(coeffs, normal, rhs, mask, *, gain_damping: float, shape_damping: float, shapes: bool):
    """:func:`solve_rows` by :func:`sssjax.kernels.ops.packed_solve` (jitted; the dampings are the
    kernel's attributes, so static)."""
    from sssjax.kernels import ops

    return ops.packed_solve(
        coeffs, normal, rhs, mask, gain_damping=gain_damping, shape_damping=shape_damping, shapes=shapes
    )


@functools.partial(jax.jit, static_argnames=("shapes",))
def _solve_rows(
    coeffs: jax.Array,
    normal: jax.Array,
    rhs: jax.Array,
    mask: jax.Array,
    *,
    gain_damping: float,
    shape_damping: float,
    shapes: bool,
) -> jax.Array:
    """:func:`solve_rows`' computation (jitted), one row of pixels at a time (``lax.map``): a row's
    unpacked matrices stay in cache, and the whole band's would be a second copy of its normal
    equations (faster than the whole band at once: docs/measurements.md)."""

    def row(y):
        def one(x):
            return lax.dynamic_slice_in_dim(x, y, 1, axis=2)

        return _solve_block(
            lax.dynamic_slice_in_dim(coeffs, y, 1, axis=0), one(normal), one(rhs),
            lax.dynamic_slice_in_dim(mask, y, 1, axis=0), gain_damping=gain_damping,
            shape_damping=shape_damping, shapes=shapes,
        )[0]  # fmt: skip

    return lax.map(row, jnp.arange(coeffs.shape[0]))


def _solve_block(
    coeffs: jax.Array,
    normal: jax.Array,
    rhs: jax.Array,
    mask: jax.Array,
    *,
    gain_damping: float,
    shape_damping: float,
    shapes: bool,
) -> jax.Array:
    """:func:`solve_rows` on a block of rows: ``coeffs (h, W, R', C)``, ``normal``
    ``(C, R'(R'+1)/2, h, W)``, ``rhs (C, R', h, W)``, ``mask (h, W)``."""
    tiny = jnp.finfo(normal.dtype).tiny
    r1 = coeffs.shape[2]
    mat = _unpack(normal, r1)  # (H, W, C, R', R')
    q = jnp.transpose(rhs, (2, 3, 0, 1))  # (H, W, C, R')
    a = jnp.swapaxes(coeffs, -1, -2)  # (H, W, C, R')
    na = jnp.einsum("hwcrs,hwcs->hwcr", mat, a)
    ana = jnp.sum(a * na, axis=-1)
    gains = jnp.clip(1.0 + (jnp.sum(a * q, axis=-1) - ana) / ((1.0 + gain_damping) * ana + tiny), 0.0, 4.0)
    b = a * gains[..., None]
    if shapes:
        lam = shape_damping * jnp.mean(jnp.diagonal(mat, axis1=-2, axis2=-1), axis=-1) + tiny  # (H, W, C)
        chol = jnp.linalg.cholesky(mat + lam[..., None, None] * jnp.eye(r1, dtype=mat.dtype))
        b = b + jax.scipy.linalg.cho_solve((chol, True), (q - na * gains[..., None])[..., None])[..., 0]
    return jnp.where(mask[:, :, None, None], jnp.swapaxes(b, -1, -2), coeffs)


def refine_rows(
    coeffs: jax.Array,
    basis: jax.Array,
    weights: jax.Array,
    frames: jax.Array,
    mask: jax.Array,
    **damping,
) -> jax.Array:
    """:func:`solve_rows` of a whole view's :func:`normal_equations` (``damping``: its keywords).
    ``(H, W, R', C)``."""
    normal, rhs = normal_equations(basis, weights, frames, mask)
    return solve_rows(coeffs, normal, rhs, mask, **damping)


@functools.partial(jax.jit, static_argnames=("crop",))
def relight_rows(
    rows: jax.Array,
    basis: jax.Array,
    correspondence: jax.Array,
    mask: jax.Array,
    patterns: jax.Array,
    extent: jax.Array | None = None,
    *,
    crop: int = 0,
) -> jax.Array:
    """Relight ``P`` patterns ``(P, Hp, Wp, C)`` from gather kernels ``rows (H, W, R', C)``:
    ``C[y] = sum_r b_{y,r} (B_r (*) (m P(pi)))[y]`` (the light of the pixels in ``mask``, sampled
    as :func:`sssjax.splat.projector_light`: bilinear, or box pixels of ``extent``), one pattern at
    a time. ``correspondence`` ``(H, W, 2)``. ``crop``: rows ``[crop, H - crop)`` only (as
    :func:`normal_equations`). Returns ``(P, H - 2 crop, W, C)``."""
    h = mask.shape[0]
    phi = _feature_fn(basis, *mask.shape, wrap_rows=crop >= basis.shape[1] // 2)
    corr = jnp.where(mask[..., None], correspondence, jnp.nan)
    keep = slice(crop, h - crop)
    planar = jnp.transpose(rows[keep], (2, 3, 0, 1))  # (R', C, H', W), as the features

    def one(pattern):
        wt = projector_light(pattern[None], corr, extent, fill=0.0)[0]
        f = phi(wt, mask, keep)
        # the sum over the terms unrolled: one vectorised pass (an einsum ran slower: docs/measurements.md)
        return functools.reduce(jnp.add, [f[r] * planar[r] for r in range(f.shape[0])])  # (C, H', W)

    return jnp.moveaxis(lax.map(one, patterns), 1, -1)


def _bands(h: int, band_rows: int, halo: int):
    """``(r0, r1, lo)`` per band: the band's rows ``[r0, r1)`` and the first row ``lo`` of its
    window of ``band_rows + 2 halo`` rows (which may start above the image: padded)."""
    for r0 in range(0, h, band_rows):
        yield r0, min(r0 + band_rows, h), r0 - halo


def _columns(mask: np.ndarray, halo: int) -> slice | None:
    """The columns a band computes: those of ``mask`` ``(rows, W)`` (a band's, or its window's)
    grown by ``halo`` on each side and padded to a bucketed width (:func:`sssjax.tiles.bucket_count`,
    so a view's bands compile few shapes), kept inside the image; None where ``mask`` is empty (the
    band is skipped). Features and light reach ``K // 2`` px, so on these columns (the FFTs pad them
    by ``K``) every masked pixel's equations and light are exact."""
    w = mask.shape[1]
    return grown_span(np.asarray(mask, bool).any(axis=0), halo, lambda n: bucket_count(n, w))


def _each_band(h: int, band_rows: int, halo: int, work: Callable, workers: int, progress) -> None:
    """``work(r0, r1, lo)`` for every band of :func:`_bands`, ``workers`` bands at a time on as many
    threads (each band writes its own rows, so the order does not matter). XLA's CPU FFT runs on
    the thread that calls it, so a second band in flight uses the second core where one band's
    transforms cannot (docs/measurements.md, "The full method at the paper's scale"); each band in
    flight holds its own light frames and normal equations. ``progress(rows done, H)`` after each
    band, in the order they finish."""
    if workers < 1:
        raise ValueError(f"workers: expected at least 1 band at a time, got {workers}")
    lock, done = threading.Lock(), [0]

    def one(band):
        work(*band)
        if progress is not None:
            with lock:
                done[0] += band[1] - band[0]
                progress(done[0], h)

    bands = list(_bands(h, band_rows, halo))
    if workers == 1:
        for band in bands:
            one(band)
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for _ in pool.map(one, bands):  # re-raises a band's error
            pass


def _window(x: np.ndarray, lo: int, rows: int, axis: int) -> np.ndarray:
    """Rows ``[lo, lo + rows)`` of ``x`` along ``axis``, zero where they leave the image (a view
    of ``x`` where they do not; else one copy)."""
    n = x.shape[axis]
    a, b = max(lo, 0), min(lo + rows, n)
    src = [slice(None)] * x.ndim
    src[axis] = slice(a, b)
    if a == lo and b == lo + rows:
        return x[tuple(src)]
    shape = list(x.shape)
    shape[axis] = rows
    out = np.zeros(shape, x.dtype)
    dst = [slice(None)] * x.ndim
    dst[axis] = slice(a - lo, b - lo)
    out[tuple(dst)] = x[tuple(src)]
    return out


def _spectra_of(basis: jax.Array) -> Callable[[int, int], tuple[np.ndarray, tuple[int, int]]]:
    """``get(h, w)``: :func:`host_spectra` of ``basis`` for windows of ``h x w``, each computed
    once (a view's bands share a few window widths) and safe to call from the bands' threads."""
    cache, lock = {}, threading.Lock()

    def get(h: int, w: int):
        with lock:
            if (h, w) not in cache:
                cache[(h, w)] = host_spectra(basis, h, w)
            return cache[(h, w)]

    return get


def _fft_workers(bands: int) -> int:
    """scipy.fft's threads for each of ``bands`` bands in flight: the process's cores shared (the
    cores it may run on, where the OS says: Linux)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(bands, 1))


def _on_host(features: str) -> bool:
    """Whether ``features`` (``"auto"``, ``"host"`` or ``"xla"``) puts the features' FFTs on the
    host: ``"auto"`` does where JAX's default backend is the CPU."""
    if features not in ("auto", "host", "xla"):
        raise ValueError(f"features: expected 'auto', 'host' or 'xla', got {features!r}")
    return features == "host" or (features == "auto" and jax.default_backend() == "cpu")


def refine_banded(
    coeffs: np.ndarray,
    basis: jax.Array,
    mask: np.ndarray,
    light: Callable[[int, int], tuple[np.ndarray, np.ndarray]],
    *,
    band_rows: int = 128,
    workers: int = 2,
    inplace: bool = False,
    features: str = "auto",
    progress: Callable[[int, int], None] | None = None,
    **damping,
) -> np.ndarray:
    """:func:`refine_rows` of a view too large for one call, band by band of ``band_rows`` rows:
    each band's features from a window of ``K // 2`` more rows on each side (the features' reach;
    exact, tested equal to :func:`refine_rows`; the window's FFTs need no padding of the rows),
    its normal equations on the band's rows only, solved, written into the output. The
    light frames come from ``light(lo, hi) -> (weights, frames)`` ``(E, hi - lo, W, C)`` for rows
    ``[lo, hi)`` (clipped to the image), so no ``(E, H, W, C)`` array need exist: at the paper's
    scale, 55 frames of 3000 x 3200 x 3 are 6 GB each. Only the mask's part of a band is computed:
    a band without a masked pixel is skipped (``light`` is not called for it) and a band's columns
    are those of its masked pixels and their reach (:func:`_columns`), so the cost follows the
    object's area, not the image's. Every window has one height; its widths are bucketed.
    ``workers`` bands are computed at a time, on as many threads (:func:`_each_band`; the result
    does not depend on it). ``inplace``: the kernels are written into ``coeffs`` itself (a
    writable float32 array the caller gives up: at the paper's scale, 2 GB less than a copy).
    ``features``: where the features' FFTs run, ``"host"`` (:func:`normal_equations_host`,
    scipy.fft), ``"xla"`` (:func:`normal_equations`) or ``"auto"``: the host when JAX's backend is
    the CPU, where pocketfft is the faster, else XLA (a GPU's FFT).

    Returns ``(H, W, R', C)`` float32 gather kernels (``coeffs`` off ``mask``).
    """
    h = mask.shape[0]
    halo = basis.shape[1] // 2
    rows = band_rows + 2 * halo
    mask = np.asarray(mask, bool)
    spectra = _spectra_of(basis) if _on_host(features) else None
    fft_workers = _fft_workers(workers)
    if inplace:
        if not (isinstance(coeffs, np.ndarray) and coeffs.dtype == np.float32 and coeffs.flags.writeable):
            raise ValueError(
                f"coeffs: inplace=True needs a writable float32 numpy array, got {type(coeffs).__name__} "
                f"of {getattr(coeffs, 'dtype', '?')}"
            )
        out = coeffs
    else:
        out = np.array(coeffs, np.float32, copy=True)

    def one(r0, r1, lo):
        cols = _columns(mask[r0:r1], halo)
        if cols is None:
            return
        a, b = max(lo, 0), min(lo + rows, h)
        wt, fr = light(a, b)
        wt = _window(np.asarray(wt)[:, :, cols], lo - a, rows, 1)
        fr = _window(np.asarray(fr)[:, :, cols], lo - a, rows, 1)
        m = _window(mask[:, cols], lo, rows, 0)
        if spectra is not None:
            n, q = normal_equations_host(spectra(*m.shape), wt, fr, m, crop=halo, fft_workers=fft_workers)
        else:
            n, q = normal_equations(basis, jnp.asarray(wt), jnp.asarray(fr), jnp.asarray(m), crop=halo)
        del wt, fr  # the host's light frames, while this band waits for the solve
        band = slice(halo, halo + band_rows)
        prior = np.array(_window(out[:, cols], r0, band_rows, 0))  # the band's own rows only (threads)
        sol = solve_rows(jnp.asarray(prior), n, q, jnp.asarray(m[band]), **damping)
        out[r0:r1, cols] = np.asarray(sol)[: r1 - r0]

    _each_band(h, band_rows, halo, one, workers, progress)
    return out


def relight_banded(
    rows: np.ndarray,
    basis: jax.Array,
    correspondence: np.ndarray,
    mask: np.ndarray,
    patterns: jax.Array,
    *,
    band_rows: int = 128,
    extent: np.ndarray | None = None,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """:func:`relight_rows` band by band (as :func:`refine_banded`: windows of ``K // 2`` more rows
    on each side, one height). Only the light of the mask is relit, so a band whose window holds no
    masked pixel is zero and skipped, and a band's columns are those of its window's masked pixels
    and the light's reach (:func:`_columns`); ``workers`` bands at a time (:func:`_each_band`).
    Returns ``(P, H, W, C)`` float32."""
    h, w = mask.shape
    halo = basis.shape[1] // 2
    win = band_rows + 2 * halo
    mask = np.asarray(mask, bool)
    rows_all = np.asarray(rows)
    corr_all = np.asarray(correspondence, np.float32)
    ext_all = None if extent is None else np.asarray(extent, np.float32)
    out = np.zeros((patterns.shape[0], h, w, patterns.shape[-1]), np.float32)

    def one(r0, r1, lo):
        m = _window(mask, lo, win, 0)
        cols = _columns(m, halo)
        if cols is None:
            return
        corr = _window(corr_all[:, cols], lo, win, 0)
        ext = None if ext_all is None else jnp.asarray(_window(ext_all[:, cols], lo, win, 0))
        part = relight_rows(
            jnp.asarray(_window(rows_all[:, cols], lo, win, 0)), basis, jnp.asarray(corr),
            jnp.asarray(m[:, cols]), patterns, ext, crop=halo,
        )  # fmt: skip
        out[:, r0:r1, cols] = np.asarray(part)[:, : r1 - r0]

    _each_band(h, band_rows, halo, one, workers, progress)
    return out
