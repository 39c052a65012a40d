"""Projector patterns: PSP fringes, fringe schedules, dot grids, flat colours, test patterns.

All patterns are linear projector values in [0, 1], float32, channels last, indexed
``[y_p, x_p]`` with pixel centres at integer coordinates (docs/design.md, Conventions).

PSP (paper, Background, eq. 1 with a^p = b^p = 1/2): direction ``"x"`` encodes x_p
(vertical stripes),

    I_n(x_p, y_p) = 0.5 + 0.5 * cos(2 pi x_p / p - 2 pi n / N).

Schedules
---------
*Heterodyne* (the paper's, docs/design.md "Default schedule"): the high-frequency period p0 and
periods ``p_k = p0 L_k / (L_k - p0)`` whose beat with p0 has synthetic period
``L_k = p0 * 2**k`` for ``k = 2 .. ceil(log2(extent / p0))``. With p0 = 4 and a 1920 px wide
projector that is L = 16, 32, ..., 2048: 8 periods plus p0 = 9 per direction, 54 frames with
3 steps and 2 directions, and every projected fringe has a period between 4 and 5.34 px.
(docs/design.md lists "L_k = 8, 16, ..., 2048", nine values for eight periods; we start at
L = 4 p0 so that the count is the paper's 9 periods per direction. The first beat step,
from L = 16 down to p0 = 4, has ratio 4; all others ratio 2.)

*Classic* multi-frequency temporal unwrapping: the periods ``p0 * 2**k`` for
``k = 0 .. ceil(log2(extent / p0))``, i.e. 4, 8, ..., 2048: low frequencies are projected
directly (and are the ones subsurface scattering corrupts).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

DIRECTIONS = ("x", "y")


@dataclasses.dataclass(frozen=True)
class FringeFrame:
    """One PSP frame of a schedule: its direction, period (projector px) and step n of N."""

    direction: str
    period: float
    step: int
    steps: int


def _check_direction(direction: str) -> str:
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    return direction


def _check_size(height: int, width: int) -> None:
    if int(height) < 1 or int(width) < 1:
        raise ValueError(f"pattern size must be positive, got height={height}, width={width}")


def psp_fringe(height: int, width: int, *, period: float, step: int, steps: int, direction: str = "x") -> np.ndarray:
    """PSP fringe ``0.5 + 0.5 cos(2 pi u / period - 2 pi step / steps)``, u = x_p or y_p.

    Returns a ``(height, width)`` float32 image (paper, Background, eq. 1).
    """
    _check_size(height, width)
    _check_direction(direction)
    if not period > 0:
        raise ValueError(f"period must be > 0 projector px, got {period}")
    if steps < 3:
        raise ValueError(f"steps must be >= 3 (three unknowns A, B, phi), got {steps}")
    if not 0 <= step < steps:
        raise ValueError(f"step must be in [0, {steps}), got {step}")
    u = np.arange(width if direction == "x" else height, dtype=np.float64)
    line = 0.5 + 0.5 * np.cos(2 * np.pi * u / period - 2 * np.pi * step / steps)
    line = line.astype(np.float32)
    if direction == "x":
        return np.broadcast_to(line[None, :], (height, width)).copy()
    return np.broadcast_to(line[:, None], (height, width)).copy()


def heterodyne_periods(p0: float, extent: int, *, first_ratio: int = 4) -> tuple[float, ...]:
    """The paper's heterodyne schedule for one direction: ``(p0, p_1, ..., p_K)``.

    ``p_k = p0 L_k / (L_k - p0)`` with synthetic periods ``L_k = p0 * 2**k`` from
    ``L = first_ratio * p0`` up to the first ``L >= extent`` (the longest synthetic period
    must cover the projector so that the top level is unambiguous).

    Args:
      p0: the high-frequency period in projector px (the paper: 4).
      extent: projector size along the direction (width for "x", height for "y").
      first_ratio: L_1 / p0, a power of two >= 2.
    """
    if not p0 > 1:
        raise ValueError(f"p0 must be > 1 projector px, got {p0}")
    if extent < 1:
        raise ValueError(f"extent must be >= 1 projector px, got {extent}")
    if first_ratio < 2 or first_ratio & (first_ratio - 1):
        raise ValueError(f"first_ratio must be a power of two >= 2, got {first_ratio}")
    k_min = int(math.log2(first_ratio))
    k_max = max(k_min, math.ceil(math.log2(extent / p0)))
    beats = [p0 * 2.0**k for k in range(k_min, k_max + 1)]
    return (float(p0),) + tuple(float(p0 * L / (L - p0)) for L in beats)


def classic_periods(p0: float, extent: int) -> tuple[float, ...]:
    """Classic power-of-two multi-frequency schedule ``(p0, 2 p0, 4 p0, ..., >= extent)``."""
    if not p0 > 1:
        raise ValueError(f"p0 must be > 1 projector px, got {p0}")
    if extent < 1:
        raise ValueError(f"extent must be >= 1 projector px, got {extent}")
    k_max = max(1, math.ceil(math.log2(extent / p0)))
    return tuple(float(p0 * 2.0**k) for k in range(0, k_max + 1))


def psp_schedule(
    projector_shape: tuple[int, int], *, p0: float = 4.0, steps: int = 3, kind: str = "heterodyne"
) -> list[FringeFrame]:
    """The full PSP frame list: for each direction ("x" then "y"), each period, each step.

    ``projector_shape`` is ``(height, width)``. With the defaults and a 1080x1920 projector
    this is the paper's 54 frames (9 periods x 3 steps x 2 directions).
    """
    height, width = projector_shape
    if kind == "heterodyne":
        make = heterodyne_periods
    elif kind == "classic":
        make = classic_periods
    else:
        raise ValueError(f"schedule kind must be 'heterodyne' or 'classic', got {kind!r}")
    frames = []
    for direction, extent in (("x", width), ("y", height)):
        for period in make(p0, extent):
            frames.extend(FringeFrame(direction, period, n, steps) for n in range(steps))
    return frames


def dot_grid(height: int, width: int, *, spacing: int, shift: Sequence[int] = (0, 0)) -> np.ndarray:
    """Dot-grid frame: pixel (y_p, x_p) is 1 iff ``(y_p - s_y) % m == 0 and (x_p - s_x) % m == 0``.

    Returns ``(height, width)`` float32 (docs/design.md, Conventions; paper, Method, the (m, m) grid).
    """
    _check_size(height, width)
    if int(spacing) < 1:
        raise ValueError(f"dot spacing must be >= 1, got {spacing}")
    s_y, s_x = (int(s) for s in shift)
    if not (0 <= s_y < spacing and 0 <= s_x < spacing):
        raise ValueError(f"dot shift must lie in [0, {spacing})^2, got {tuple(shift)}")
    rows = (np.arange(height) - s_y) % spacing == 0
    cols = (np.arange(width) - s_x) % spacing == 0
    return (rows[:, None] & cols[None, :]).astype(np.float32)


def dot_shifts(spacing: int) -> list[tuple[int, int]]:
    """All ``spacing**2`` shifts ``(s_y, s_x)`` of a full dot sequence, row-major."""
    return [(sy, sx) for sy in range(spacing) for sx in range(spacing)]


def flat(height: int, width: int, color: Sequence[float]) -> np.ndarray:
    """Full-field colour ``(height, width, 3)`` (calibration R/G/B/W frames)."""
    _check_size(height, width)
    c = np.asarray(color, dtype=np.float32)
    if c.shape != (3,) or np.any(c < 0) or np.any(c > 1):
        raise ValueError(f"color must be 3 values in [0, 1], got {color!r}")
    return np.broadcast_to(c, (height, width, 3)).copy()


def stripes(
    height: int,
    width: int,
    *,
    period: int,
    color_a: Sequence[float] = (1, 1, 1),
    color_b: Sequence[float] = (0, 0, 0),
    direction: str = "x",
) -> np.ndarray:
    """Square-wave stripes of ``period`` projector px alternating two colours ``(H, W, 3)``.

    ``color_a`` fills the first half of each period. The paper's red-white and green-white
    test patterns are stripes of (1, 0, 0) / (0, 1, 0) against white.
    """
    _check_size(height, width)
    _check_direction(direction)
    if int(period) < 2:
        raise ValueError(f"stripe period must be >= 2 projector px, got {period}")
    u = np.arange(width if direction == "x" else height)
    first = (u % period) < (period / 2)
    first = first[None, :] if direction == "x" else first[:, None]
    first = np.broadcast_to(first, (height, width))[..., None]
    a = np.asarray(color_a, np.float32)
    b = np.asarray(color_b, np.float32)
    return np.where(first, a, b).astype(np.float32)


def checker(height: int, width: int, *, period: int) -> np.ndarray:
    """White/black checkerboard with squares of ``period / 2`` projector px ``(H, W, 3)``."""
    _check_size(height, width)
    if int(period) < 2:
        raise ValueError(f"checker period must be >= 2 projector px, got {period}")
    y = (np.arange(height) % period) < period / 2
    x = (np.arange(width) % period) < period / 2
    on = (y[:, None] ^ x[None, :]).astype(np.float32)
    return np.repeat(on[..., None], 3, axis=-1)


def gradient(height: int, width: int) -> np.ndarray:
    """Smooth colour gradient ``(H, W, 3)``: red ramps along x, green along y, blue the opposite
    diagonal. The paper's "gradient" test pattern (smooth: it tests footprint energy)."""
    _check_size(height, width)
    gx = np.linspace(0.0, 1.0, width, dtype=np.float32)[None, :]
    gy = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None]
    r = np.broadcast_to(gx, (height, width))
    g = np.broadcast_to(gy, (height, width))
    b = 1.0 - 0.5 * (r + g)
    return np.stack([r, g, b], axis=-1).astype(np.float32)


def natural(height: int, width: int, *, seed: int = 0) -> np.ndarray:
    """A natural-image-like colour texture ``(H, W, 3)``: 1/f amplitude spectrum with random phases
    (the power law of natural images), contrast-stretched to [0, 1]; deterministic for a seed."""
    _check_size(height, width)
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(height)[:, None]
    fx = np.fft.rfftfreq(width)[None, :]
    amp = 1.0 / np.maximum(np.hypot(fy, fx), 1.0 / max(height, width))
    out = []
    for _ in range(3):
        phase = rng.uniform(0, 2 * np.pi, amp.shape)
        img = np.fft.irfft2(amp * np.exp(1j * phase), s=(height, width))
        lo, hi = np.percentile(img, [1, 99])
        out.append(np.clip((img - lo) / (hi - lo), 0, 1))
    mix = np.array([[0.7, 0.2, 0.1], [0.2, 0.6, 0.2], [0.1, 0.2, 0.7]])
    return (np.stack(out, -1) @ mix.T).astype(np.float32)


def oblique_stripes(
    height: int,
    width: int,
    *,
    period: float,
    angle: float,
    color_a: Sequence[float] = (1, 1, 1),
    color_b: Sequence[float] = (0, 0, 0),
) -> np.ndarray:
    """Square-wave stripes ``(H, W, 3)`` of ``period`` projector px along the direction at ``angle``
    degrees from the x axis: ``color_a`` where ``(x cos a + y sin a) mod period < period / 2``.

    At an angle that is not a multiple of 90 degrees the pattern is a function of x and y jointly,
    so no sum of x- and y-fringes reproduces it (:func:`span_residual`)."""
    _check_size(height, width)
    if not period >= 2:
        raise ValueError(f"stripe period must be >= 2 projector px, got {period}")
    a = np.deg2rad(float(angle))
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    u = x * np.cos(a) + y * np.sin(a)
    first = (np.mod(u, period) < period / 2)[..., None]
    return np.where(first, np.asarray(color_a, np.float32), np.asarray(color_b, np.float32)).astype(np.float32)


def vignette(height: int, width: int, *, low: float = 0.5) -> np.ndarray:
    """A smooth radial envelope ``(H, W)``: 1 at the centre, ``low`` at the corners (raised cosine
    of the distance from the centre). It makes a pattern's flat channels vary in space, jointly in x
    and y, so that the white frame (a constant) cannot reproduce them."""
    _check_size(height, width)
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    r = np.hypot((y - (height - 1) / 2) / max(height / 2, 1), (x - (width - 1) / 2) / max(width / 2, 1))
    r = r / max(float(r.max()), 1e-12)
    return (low + (1 - low) * 0.5 * (1 + np.cos(np.pi * r))).astype(np.float32)


def relight_test_patterns(height: int, width: int, *, stripe_period: int = 16) -> dict[str, np.ndarray]:
    """Relighting test patterns at any size ``{name: (H, W, 3)}``.

    The paper's red-white and green-white stripes (under :func:`vignette`, so that the channel a
    stripe keeps lit varies too) and gradient; fine oblique stripes (``oblique_5``: period 5 px at
    30 degrees, a frequency no fringe has), stripes of 8 px, checkers of 8 px and a natural-image-like
    texture. Every default test pattern (:data:`TEST_PATTERNS`) keeps at least half of every channel's
    variation outside the span of the capture plan's PSP, flat and black frames
    (:func:`span_residual`; docs/fidelity.md, "Test patterns outside every fitted span"). The old
    ``stripes_4`` (period 4 in x) equals a sum of the three p0 = 4 x-fringes: it is kept for
    comparisons, not scored by default.
    """
    env = vignette(height, width)[..., None]
    return {
        "red_white": env * stripes(height, width, period=stripe_period, color_a=(1, 0, 0), color_b=(1, 1, 1)),
        "green_white": env
        * stripes(height, width, period=stripe_period, color_a=(0, 1, 0), color_b=(1, 1, 1), direction="y"),
        "gradient": gradient(height, width),
        "oblique_5": oblique_stripes(height, width, period=5.0, angle=30.0),
        "stripes_4": stripes(height, width, period=4),
        "stripes_8": stripes(height, width, period=8, direction="y"),
        "checker_8": checker(height, width, period=8),
        "natural": natural(height, width),
    }


def _span_system(
    frames: np.ndarray, channel: int, weights: np.ndarray | None, constant: bool, rcond: float
) -> tuple[np.ndarray, np.ndarray]:
    """Columns ``(N, F [+ 1])``: the frames' channel (flattened, times sqrt(weights)) [and a
    constant], and their pseudo-inverse."""
    f = frames[..., channel] if frames.ndim == 4 else frames
    cols = f.reshape(len(f), -1).astype(np.float64).T
    if constant:
        cols = np.concatenate([cols, np.ones((cols.shape[0], 1))], axis=1)
    if weights is not None:
        cols = cols * np.sqrt(np.asarray(weights, np.float64).reshape(-1, 1))
    return cols, np.linalg.pinv(cols, rcond=rcond)


def span_coefficients(
    pattern: np.ndarray,
    frames: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    constant: bool = True,
    rcond: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares projection of a pattern onto the span of projected frames and a constant.

    Args:
      pattern: ``(Hp, Wp, C)`` projector image.
      frames: ``(F, Hp, Wp, C)`` (or ``(F, Hp, Wp)`` grey) projector images of the captured frames.
      weights: optional ``(Hp, Wp)`` non-negative weights of the projector pixels (e.g. those the
        object sees); the least squares is weighted by them.
      constant: add a constant to the frames (the white frame's image, free in every session); off
        where the coefficients weight captures and the white frame is among ``frames``.
      rcond: singular values below ``rcond`` times the largest are dropped (the frames of one
        period's steps and the white are linearly dependent; near-equal heterodyne periods nearly
        so). The default finds the exact span; weighting noisy captures needs a larger one.

    Returns:
      ``(coeffs (C, F [+ 1]), residual (C,))``: per channel ``c`` the coefficients of
      ``pattern[..., c] ~ sum_i coeffs[c, i] frames[i, ..., c] [+ coeffs[c, F]]`` and the relative
      residual ``||w^(1/2) r|| / ||w^(1/2) (p - mean_w p)||`` of that fit (0 where the channel is
      flat: a flat channel is a multiple of the white frame).
    """
    pattern = np.asarray(pattern, np.float64)
    frames = np.asarray(frames)
    if pattern.ndim != 3 or frames.shape[1:3] != pattern.shape[:2]:
        raise ValueError(f"pattern (Hp, Wp, C) {pattern.shape} and frames (F, Hp, Wp[, C]) {frames.shape} disagree")
    w = None if weights is None else np.asarray(weights, np.float64).reshape(-1)
    coeffs, resid = [], []
    for c in range(pattern.shape[-1]):
        channel = min(c, frames.shape[-1] - 1) if frames.ndim == 4 else 0
        cols, pinv = _span_system(frames, channel, w, constant, rcond)
        p = pattern[..., c].reshape(-1)
        sw = np.ones_like(p) if w is None else np.sqrt(w)
        a = pinv @ (p * sw)
        r = p * sw - cols @ a
        mean = np.sum(p * sw**2) / max(np.sum(sw**2), 1e-30)
        spread = np.linalg.norm((p - mean) * sw)
        coeffs.append(a)
        resid.append(float(np.linalg.norm(r) / spread) if spread > 1e-9 * max(np.linalg.norm(p * sw), 1e-30) else 0.0)
    return np.stack(coeffs).astype(np.float32), np.asarray(resid)


def span_residual(pattern: np.ndarray, frames: np.ndarray, *, weights: np.ndarray | None = None) -> np.ndarray:
    """Per channel ``(C,)``: the fraction of a pattern's variation (its channel mean removed) that no
    linear combination of ``frames`` reproduces (:func:`span_coefficients`). A test pattern whose
    residual is small is no test of footprints for a method that reads those frames' captures: a
    sum of the captures relights it without any footprint. 0 for a flat channel."""
    return span_coefficients(pattern, frames, weights=weights)[1]


# A default test pattern keeps at least this fraction of each channel's variation outside the span of
# the capture plan (tests/test_patterns.py); below it the evaluation warns.
MIN_SPAN_RESIDUAL = 0.5


# Smooth patterns test a footprint's energy, fine ones its shape (docs/fidelity.md). The flat
# R/G/B/W frames fit the colour matrix and are never scored.
PATTERN_KINDS = {
    "red_white": "smooth",
    "green_white": "smooth",
    "gradient": "smooth",
    "oblique_5": "fine",
    "stripes_4": "fine",
    "stripes_8": "fine",
    "checker_8": "fine",
    "natural": "fine",
    "red": "smooth",
    "green": "smooth",
    "blue": "smooth",
    "white": "smooth",
}
TEST_PATTERNS = ("red_white", "green_white", "gradient", "oblique_5", "checker_8", "natural")


CALIBRATION_COLORS = {
    "red": (1.0, 0.0, 0.0),
    "green": (0.0, 1.0, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "white": (1.0, 1.0, 1.0),
}
