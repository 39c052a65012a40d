"""Phase-shift profilometry decoding (pure JAX): wrapped phase, A/B, direct/global, unwrapping.

Implements the paper's Background section. For N steps with ``delta_n = 2 pi n / N`` and
camera images ``I_n = A + B cos(phi - delta_n)`` (eq. 2),

    S = sum_n I_n sin(delta_n) = (N/2) B sin(phi)
    C = sum_n I_n cos(delta_n) = (N/2) B cos(phi)
    phi = atan2(S, C)                      (eq. 3, wrapped to [0, 2 pi))
    A = mean_n I_n,   B = (2/N) sqrt(S^2 + C^2)

Direct and global components from high-frequency fringes (Nayar et al. 2006; the projected
fringe is 0.5 + 0.5 cos so half the light is on on average): ``direct = 2B``,
``global = 2(A - B)``.

Unwrapping (eq. 4, ``Phi = phi + 2 pi k``) climbs a hierarchy of *levels*, coarse to fine.
A level is either a projected period used directly (classic temporal unwrapping) or the beat
of the high-frequency period p0 with a nearby period p (heterodyne / hierarchical unwrapping:
``phi_0 - phi_p`` has synthetic period ``L = p0 p / (p - p0)``). The hierarchy is derived from the
periods a session lists (:func:`plan_unwrapping`); nothing is hard-coded. The top level's
period must cover the projector so its phase is unambiguous; each finer level's fringe order is
``round((x_coarse - x_frac) / L)``, and a pixel whose coarse estimate disagrees with the finer
level by more than ``order_tolerance * L`` is flagged as an order error (invalid, not silently
wrong).

``jnp.arctan2`` is slow on XLA CPU (docs/measurements.md), so :func:`atan2` is a polynomial one
(octant reduction + Abramowitz & Stegun 4.4.49's minimax polynomial, |error| <= 1e-5 rad).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

TWO_PI = 2.0 * math.pi

# Abramowitz & Stegun 4.4.49: atan(z) ~ z * sum_k a_{2k} z^{2k} on [0, 1], |err| <= 2e-8.
_ATAN_COEFFS = (
    1.0,
    -0.3333314528,
    0.1999355085,
    -0.1420889944,
    0.1065626393,
    -0.0752896400,
    0.0429096138,
    -0.0161657367,
    0.0028662257,
)


def atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """Elementwise ``atan2(y, x)`` in (-pi, pi], polynomial (A&S 4.4.49), any shape.

    Returns 0 where x = y = 0. Max error about 1e-5 rad in float32.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi = jnp.maximum(ax, ay)
    lo = jnp.minimum(ax, ay)
    z = lo / jnp.where(hi > 0, hi, 1.0)
    z2 = z * z
    poly = _ATAN_COEFFS[-1]
    for c in _ATAN_COEFFS[-2::-1]:
        poly = poly * z2 + c
    r = z * poly
    r = jnp.where(ay > ax, (0.5 * math.pi) - r, r)
    r = jnp.where(x < 0, math.pi - r, r)
    return jnp.where(y < 0, -r, r)


def wrapped_phase(frames: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """N-step wrapped phase, mean and modulation (paper eq. 2-3).

    Args:
      frames: ``(N, ...)`` images of one period and direction, step n along axis 0.

    Returns:
      ``(phi, A, B)``, each of shape ``frames.shape[1:]``; phi in [0, 2 pi).
    """
    n = frames.shape[0]
    if n < 3:
        raise ValueError(f"N-step PSP needs N >= 3 frames along axis 0, got {n}")
    delta = [TWO_PI * k / n for k in range(n)]
    s = sum(frames[k] * math.sin(d) for k, d in enumerate(delta))
    c = sum(frames[k] * math.cos(d) for k, d in enumerate(delta))
    phi = atan2(s, c)
    phi = jnp.where(phi < 0, phi + TWO_PI, phi)
    # The mean as a sum of slices, not jnp.mean(axis=0): XLA:CPU lowers the axis-0 reduction as a
    # separate strided loop that cost 10x the whole phase computation (40 ms vs 3 ms at 1080p).
    a = sum(frames[k] for k in range(n)) * (1.0 / n)
    b = (2.0 / n) * jnp.sqrt(s * s + c * c)
    return phi, a, b


def direct_global_from_psp(frames: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Direct ``2B`` and global ``2(A - B)`` from high-frequency fringes ``(N, ...)``.

    Nayar et al. 2006 with sinusoidal fringes of mean 1/2 (paper, Background). Any trailing
    shape, e.g. ``(N, H, W, 3)`` for per-channel components.
    """
    _, a, b = wrapped_phase(frames)
    return 2.0 * b, 2.0 * (a - b)


@dataclasses.dataclass(frozen=True)
class UnwrapLevel:
    """One level of an unwrapping hierarchy.

    ``period`` is the level's (synthetic) period in projector px; its phase is
    ``phi[index]`` (a projected period) or ``phi[index] - phi[beat_with]`` (a heterodyne beat).
    """

    period: float
    index: int
    beat_with: int | None = None


def plan_unwrapping(
    periods: Sequence[float], *, extent: int, max_ratio: float = 8.0, name: str = "periods"
) -> tuple[UnwrapLevel, ...]:
    """Derive the coarse-to-fine unwrapping hierarchy from a direction's projected periods.

    The smallest period p0 is the finest level. Every other period p is used directly when
    ``p >= 2 p0`` (classic temporal unwrapping) and otherwise as its beat with p0,
    ``L = p0 p / (p - p0)`` (heterodyne). The levels are sorted by period, longest first.

    Raises ValueError when the schedule cannot be unwrapped: the longest period is shorter than
    the projector ``extent``, two levels share a period, or two consecutive levels differ by more
    than ``max_ratio`` (the coarse level then cannot resolve the finer one's order).
    """
    periods = [float(p) for p in periods]
    if len(periods) < 1:
        raise ValueError(f"{name}: need at least one period")
    if any(not p > 0 for p in periods):
        raise ValueError(f"{name}: periods must be positive, got {periods}")
    i0 = min(range(len(periods)), key=lambda i: periods[i])
    p0 = periods[i0]
    levels = [UnwrapLevel(p0, i0)]
    for i, p in enumerate(periods):
        if i == i0:
            continue
        if p >= 2.0 * p0 - 1e-9:
            levels.append(UnwrapLevel(p, i))
        else:
            if p - p0 <= 1e-9:
                raise ValueError(f"{name}: period {p} repeats the high-frequency period {p0}")
            levels.append(UnwrapLevel(p0 * p / (p - p0), i0, beat_with=i))
    levels.sort(key=lambda lv: -lv.period)
    for coarse, fine in zip(levels, levels[1:]):
        if coarse.period / fine.period < 1.0 + 1e-6:
            raise ValueError(f"{name}: two levels share the period {fine.period:.4g} px")
        if coarse.period / fine.period > max_ratio:
            raise ValueError(
                f"{name}: levels {coarse.period:.4g} px and {fine.period:.4g} px differ by more than "
                f"max_ratio={max_ratio}; the coarse level cannot resolve the finer fringe order"
            )
    if levels[0].period < extent:
        raise ValueError(
            f"{name}: the schedule cannot be unwrapped: its longest (synthetic) period "
            f"{levels[0].period:.4g} px is shorter than the projector extent {extent} px"
        )
    return tuple(levels)


def level_phases(phi, levels: Sequence[UnwrapLevel]) -> list[jax.Array]:
    """Phases of each level (a list of ``L`` arrays) from per-period wrapped phases ``phi``,
    anything indexable by period index (a ``(P, ...)`` array or a dict)."""
    out = []
    for lv in levels:
        p = phi[lv.index]
        if lv.beat_with is not None:
            p = jnp.mod(p - phi[lv.beat_with], TWO_PI)
        out.append(p)
    return out


def unwrap_hierarchical(
    phases: jax.Array, periods: Sequence[float], *, order_tolerance: float = 0.3
) -> tuple[jax.Array, jax.Array]:
    """Hierarchical temporal unwrapping of level phases, coarse to fine (paper eq. 4).

    Args:
      phases: ``(L, ...)`` (or a length-L sequence of arrays) wrapped phases in [0, 2 pi) of levels
        with ``periods`` (longest first, the first covering the whole projector).
      periods: ``L`` static level periods in projector px.
      order_tolerance: largest accepted disagreement between a coarse estimate and the finer
        level, as a fraction of the finer period.

    Returns:
      ``(position, consistent)``: the unwrapped coordinate in projector px from the finest level,
      and a boolean map that is False where any level's fringe order was ambiguous.
    """
    position = phases[0] * (periods[0] / TWO_PI)
    consistent = jnp.ones(jnp.shape(phases[0]), dtype=bool)
    for k in range(1, len(periods)):
        period = periods[k]
        frac = phases[k] * (period / TWO_PI)
        order = jnp.round((position - frac) / period)
        refined = frac + order * period
        consistent &= jnp.abs(refined - position) <= order_tolerance * period
        position = refined
    return position, consistent


class Decoded(NamedTuple):
    """Result of :func:`decode_psp`; all maps ``(H, W)`` unless noted."""

    correspondence: jax.Array  # (H, W, 2): x_p, y_p in projector px, NaN where invalid
    mask: jax.Array  # valid pixels
    modulation: jax.Array  # B of the high-frequency fringes (mean of x and y)
    mean: jax.Array  # A of the high-frequency fringes
    order_error: jax.Array  # pixels whose fringe orders disagreed across levels


def decode_direction(frames: jax.Array, levels: Sequence[UnwrapLevel], *, order_tolerance: float = 0.3):
    """Unwrapped coordinate of one direction from ``(P, N, H, W)`` frames (period, step, ...).

    Returns ``(position, consistent, min_modulation, a_hf, b_hf)``, each ``(H, W)``.
    Written as a Python loop over periods (no vmap/stack) so that XLA fuses the whole direction
    into one elementwise pass over the frames: decoding is memory-bound.
    """
    phi, b = {}, {}
    a_hf = None
    i0 = levels[-1].index
    used = sorted({lv.index for lv in levels} | {lv.beat_with for lv in levels if lv.beat_with is not None})
    for i in used:
        phi[i], a_i, b[i] = wrapped_phase(frames[i])
        if i == i0:
            a_hf = a_i
    position, consistent = unwrap_hierarchical(
        level_phases(phi, levels), [lv.period for lv in levels], order_tolerance=order_tolerance
    )
    b_min = functools.reduce(jnp.minimum, [b[i] for i in used])
    return position, consistent, b_min, a_hf, b[i0]


@functools.partial(
    jax.jit, static_argnames=("levels_x", "levels_y", "projector_shape", "min_modulation", "order_tolerance")
)
def decode_psp(
    frames_x: jax.Array,
    frames_y: jax.Array,
    *,
    levels_x: tuple[UnwrapLevel, ...],
    levels_y: tuple[UnwrapLevel, ...],
    projector_shape: tuple[int, int],
    min_modulation: float = 0.01,
    order_tolerance: float = 0.3,
    saturated: jax.Array | None = None,
) -> Decoded:
    """Camera-to-projector correspondence and validity from both directions' PSP frames.

    Args:
      frames_x: ``(Px, N, H, W)`` luminance frames of direction "x" (period, step).
      frames_y: ``(Py, N, H, W)`` the same for "y".
      levels_x, levels_y: hierarchies from :func:`plan_unwrapping` (static).
      projector_shape: ``(height, width)`` of the projector.
      min_modulation: smallest accepted modulation B (of every period; [0, 1] camera units).
      order_tolerance: see :func:`unwrap_hierarchical`.
      saturated: optional ``(H, W)`` bool, pixels saturated in any frame.

    A pixel is valid when both directions' fringe orders are consistent, every period's
    modulation reaches ``min_modulation``, it is not saturated, and ``(x_p, y_p)`` lies inside the
    projector (``[-0.5, W - 0.5) x [-0.5, H - 0.5)``).
    """
    xp, ok_x, bmin_x, a_x, b_x = decode_direction(frames_x, levels_x, order_tolerance=order_tolerance)
    yp, ok_y, bmin_y, a_y, b_y = decode_direction(frames_y, levels_y, order_tolerance=order_tolerance)
    hp, wp = projector_shape
    modulated = (bmin_x >= min_modulation) & (bmin_y >= min_modulation)
    inside = (xp >= -0.5) & (xp < wp - 0.5) & (yp >= -0.5) & (yp < hp - 0.5)
    order_error = modulated & ~(ok_x & ok_y)
    mask = modulated & ok_x & ok_y & inside
    if saturated is not None:
        mask &= ~saturated
    corr = jnp.stack([xp, yp], axis=-1)
    corr = jnp.where(mask[..., None], corr, jnp.nan)
    return Decoded(corr, mask, 0.5 * (b_x + b_y), 0.5 * (a_x + a_y), order_error)


def luminance(frames: jax.Array) -> jax.Array:
    """Rec. 709 luminance of linear RGB ``(..., 3) -> (...)``."""
    w = jnp.asarray([0.2126, 0.7152, 0.0722], frames.dtype)
    return frames @ w


def correspondence_jacobian_det(correspondence: jax.Array) -> jax.Array:
    """``|det d pi / d x|`` of a correspondence map ``(H, W, 2) -> (H, W)`` by central differences.

    The share of one projector pixel's light that lands on one camera pixel (docs/design.md,
    ground-truth footprints). One-sided differences at borders and next to invalid pixels;
    NaN where no difference is available.
    """

    def d(axis):
        fwd = jnp.roll(correspondence, -1, axis) - correspondence
        bwd = correspondence - jnp.roll(correspondence, 1, axis)
        n = correspondence.shape[axis]
        idx = jnp.arange(n)
        shape = [1, 1, 1]
        shape[axis] = n
        idx = idx.reshape(shape)
        fwd = jnp.where(idx == n - 1, jnp.nan, fwd)
        bwd = jnp.where(idx == 0, jnp.nan, bwd)
        central = 0.5 * (fwd + bwd)
        return jnp.where(jnp.isnan(central), jnp.where(jnp.isnan(fwd), bwd, fwd), central)

    dy, dx = d(0), d(1)  # (H, W, 2): derivative of (x_p, y_p) along camera y and x
    det = dx[..., 0] * dy[..., 1] - dx[..., 1] * dy[..., 0]
    return jnp.abs(det)
