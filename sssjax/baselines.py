"""Baseline footprints beside the U-Net, on the same pixels (evaluation).

Each baseline is a per-pixel predictor with the streamed relighting signature
``predict(inputs (N, K, K, Cin), energy (N, C), centres (N, 2)) -> (N, K, K, C)`` in model units
(``target_scale`` x camera units per unit projector light), built from one view's maps:

- ``measured``: the dot-grid target tiles themselves (the upper bound the paper's ground truth
  gives); pixels without a target get zeros.
- ``direct_only``: a delta footprint scaled by the decoded direct component ``2B``.
- ``energy_delta``: a delta carrying all the measured light ``2A - black`` (all light leaves where
  it entered: energy-correct, no spread).
- ``constant``: the training set's mean footprint everywhere (spatially constant).
- ``light_transport`` (:func:`light_transport_relight`, an image method, not a footprint):
  relight by the linear combination of the captured dot frames, ``sum_j P(j) D_j``
  (dual photography); needs all ``m^2`` dot frames of the view.
- ``span`` (:func:`span_relight`, an image method): each pattern as the least-squares combination
  of the projector images of the view's light frames (white and PSP: what the refinement fits),
  relit as the same combination of their captures, no footprints at all. Any method that reads
  those captures must beat it; a pattern it relights well is in their span
  (:func:`sssjax.patterns.span_residual`).
- ``analytic``: per pixel an axis-aligned Gaussian whose modulation transfer matches the measured
  HF fringe modulation in x and y: a fringe of camera-space wave vector ``k`` keeps the fraction
  ``exp(-k^T S k / 2)`` of its modulation under a Gaussian of covariance ``S``, so
  ``k_x^T S k_x = -2 ln(B_x / A_x)`` and likewise for y determine ``S = diag(s_xx, s_yy)``
  (``k = 2 pi / p0 * grad pi``); the energy is the measured light.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from sssjax import tiles as fp_extract, patterns as pattern_lib, psp

Predict = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _delta(k: int, energy: np.ndarray) -> np.ndarray:
    out = np.zeros((len(energy), k, k, energy.shape[-1]), np.float32)
    out[:, k // 2, k // 2] = energy
    return out


def _pixels(image: np.ndarray, centres: np.ndarray) -> np.ndarray:
    valid = centres[:, 0] >= 0
    out = np.zeros((len(centres),) + image.shape[2:], np.float32)
    out[valid] = image[centres[valid, 0], centres[valid, 1]]
    return out


def measured(coords: np.ndarray, targets: np.ndarray, shape: tuple[int, int]) -> Predict:
    """The extracted dot-grid tiles ``targets (N, K, K, C)`` at ``coords (N, 2)``."""
    lookup = -np.ones(shape, np.int64)
    lookup[coords[:, 0], coords[:, 1]] = np.arange(len(coords))

    def predict(x_in, e_in, centres):
        idx = _pixels(lookup[..., None].astype(np.float32), centres)[:, 0].astype(np.int64)
        idx = np.where(centres[:, 0] >= 0, idx, -1)
        out = np.zeros((len(centres),) + targets.shape[1:], np.float32)
        out[idx >= 0] = targets[idx[idx >= 0]]
        return out

    return predict


def direct_only(direct: np.ndarray, *, k: int, scale: float) -> Predict:
    """Delta footprints of energy ``scale * direct (H, W, C)``."""
    return lambda x_in, e_in, centres: _delta(k, _pixels(direct, centres) * scale)


def energy_delta(*, k: int) -> Predict:
    """Delta footprints carrying the measured energy the relighting passes in (model units)."""
    return lambda x_in, e_in, centres: _delta(k, np.maximum(e_in, 0.0))


def constant(mean_tile: np.ndarray) -> Predict:
    """The same tile ``(K, K, C)`` everywhere."""
    return lambda x_in, e_in, centres: np.broadcast_to(mean_tile, (len(centres),) + mean_tile.shape).copy()


def analytic_covariance(
    hf_frames: np.ndarray,
    correspondence: np.ndarray,
    valid: np.ndarray,
    *,
    p0: float,
    black: np.ndarray | None = None,
    k: int,
) -> np.ndarray:
    """Per-pixel ``(s_xx, s_yy)`` ``(H, W, 2)`` in camera px^2 from the HF fringes (see module doc).

    ``hf_frames`` ``(2N, H, W, C)``: N x-fringe steps then N y-fringe steps.
    """
    n = hf_frames.shape[0] // 2
    lum = np.asarray(psp.luminance(hf_frames))
    amb = 0.0 if black is None else np.asarray(psp.luminance(black))
    _, ax, bx = (np.asarray(v) for v in psp.wrapped_phase(lum[:n]))
    _, ay, by = (np.asarray(v) for v in psp.wrapped_phase(lum[n:]))
    rx = np.clip(bx / np.maximum(ax - amb, 1e-6), 0.02, 1.0)
    ry = np.clip(by / np.maximum(ay - amb, 1e-6), 0.02, 1.0)
    jac = fp_extract.local_jacobian(correspondence, valid)
    kx = 2 * np.pi / p0 * jac[..., 0, :]  # wave vector of the x fringes in camera space (d/dx, d/dy)
    ky = 2 * np.pi / p0 * jac[..., 1, :]
    a = np.stack(
        [np.stack([kx[..., 0] ** 2, kx[..., 1] ** 2], -1), np.stack([ky[..., 0] ** 2, ky[..., 1] ** 2], -1)], -2
    )
    rhs = np.stack([-2 * np.log(rx), -2 * np.log(ry)], -1)
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    ok = np.isfinite(det) & (np.abs(det) > 1e-9)
    safe = np.where(ok, det, 1.0)
    sxx = (a[..., 1, 1] * rhs[..., 0] - a[..., 0, 1] * rhs[..., 1]) / safe
    syy = (a[..., 0, 0] * rhs[..., 1] - a[..., 1, 0] * rhs[..., 0]) / safe
    cov = np.stack([sxx, syy], -1)
    cov = np.where(ok[..., None], cov, 0.25)
    return np.clip(cov, 0.09, (k / 3.0) ** 2).astype(np.float32)


def analytic(cov: np.ndarray, *, k: int) -> Predict:
    """Axis-aligned Gaussian footprints with per-pixel covariance ``cov (H, W, 2)`` and the
    measured energy."""
    d = np.arange(k, dtype=np.float32) - k // 2
    dy, dx = np.meshgrid(d, d, indexing="ij")

    def predict(x_in, e_in, centres):
        s = _pixels(cov, centres)
        s = np.where(centres[:, :1] >= 0, s, 1.0)
        g = np.exp(
            -0.5 * (dx[None] ** 2 / s[:, None, None, 0:1][..., 0] + dy[None] ** 2 / s[:, None, None, 1:2][..., 0])
        )
        g = g / g.sum(axis=(1, 2), keepdims=True)
        return (g[..., None] * np.maximum(e_in, 0.0)[:, None, None, :]).astype(np.float32)

    return predict


def light_transport_relight(
    dot_frames: np.ndarray, shifts: np.ndarray, spacing: int, correspondence: np.ndarray, patterns: np.ndarray
) -> np.ndarray:
    """Relit images ``(P, H, W, C)`` as ``sum_j P(j) D_j``: each black-subtracted dot frame
    ``dot_frames (S, H, W, C)`` (shift ``shifts[s]``) weighted, at camera pixel y, by the pattern
    ``(P, Hp, Wp, C)`` at the dot of that frame nearest to ``pi(y)`` (the dot whose light reaches
    y: dots are farther apart than a footprint). Pixels with invalid correspondence stay 0.
    """
    p, hp, wp, _ = patterns.shape
    xp, yp = correspondence[..., 0], correspondence[..., 1]
    ok = np.isfinite(xp) & np.isfinite(yp)
    xp, yp = np.where(ok, xp, 0.0), np.where(ok, yp, 0.0)
    out = np.zeros((p,) + dot_frames.shape[1:], np.float32)
    for frame, (sy, sx) in zip(dot_frames, np.asarray(shifts).reshape(-1, 2)):
        jx = (sx + spacing * np.round((xp - sx) / spacing)).astype(np.int64)
        jy = (sy + spacing * np.round((yp - sy) / spacing)).astype(np.int64)
        inside = ok & (jx >= 0) & (jx < wp) & (jy >= 0) & (jy < hp)
        val = patterns[:, np.clip(jy, 0, hp - 1), np.clip(jx, 0, wp - 1)] * inside[None, ..., None]
        out += val * frame[None]
    return out


def projector_coverage(correspondence: np.ndarray, mask: np.ndarray, projector_shape: tuple[int, int]) -> np.ndarray:
    """``(Hp, Wp)`` float32: how many masked camera pixels' bilinear taps reach each projector pixel
    (``correspondence (H, W, 2)`` = ``(x_p, y_p)``): the projector pixels a view's object sees."""
    hp, wp = projector_shape
    corr = correspondence[np.asarray(mask, bool)]
    corr = corr[np.all(np.isfinite(corr), axis=-1)]
    out = np.zeros((hp, wp), np.float32)
    x0, y0 = np.floor(corr[:, 0]).astype(np.int64), np.floor(corr[:, 1]).astype(np.int64)
    for dy in (0, 1):
        for dx in (0, 1):
            x, y = x0 + dx, y0 + dy
            ok = (x >= 0) & (x < wp) & (y >= 0) & (y < hp)
            np.add.at(out, (y[ok], x[ok]), 1.0)
    return out


def span_relight(
    captures: np.ndarray,
    frame_patterns: np.ndarray,
    patterns: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    rcond: float = 1e-3,
) -> np.ndarray:
    """Relit images ``(P, H, W, C)`` as ``sum_i a_{p,c,i} captures_i[..., c]``, the ``a`` fitting
    each pattern ``(P, Hp, Wp, C)`` channel by channel as a combination of ``frame_patterns
    (E, Hp, Wp, C)`` in least squares over the projector pixels (weighted by ``weights (Hp, Wp)``,
    e.g. :func:`projector_coverage`); ``captures (E, H, W, C)`` black-subtracted. Relighting is
    linear in the projected light, so this is exact for a pattern in the frames' span. ``rcond``
    truncates the frames' singular values (relative to the largest): without it the near-dependent
    frames get coefficients that cancel on the projector but add up the captures' noise."""
    out = np.zeros((len(patterns),) + captures.shape[1:], np.float32)
    for p, pat in enumerate(patterns):
        coeffs, _ = pattern_lib.span_coefficients(pat, frame_patterns, weights=weights, constant=False, rcond=rcond)
        for c in range(captures.shape[-1]):
            out[p, ..., c] = np.tensordot(coeffs[c], captures[..., c], axes=1)
    return out
