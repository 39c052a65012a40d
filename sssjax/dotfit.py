"""Footprints that reproduce the dot frames (docs/fidelity.md; docs/design.md "Light transport and footprints").

With bilinear projector sampling, the frame of the dot grid with shift ``s`` is

    D_s[y] = sum_x w_s(x) F_x[y - x + K//2],     w_s(x) = P_s(pi(x))          (splat, docs/design.md)

and any footprints that reproduce every dot frame relight every projector pattern exactly (the
weights are linear in P). This module finds such footprints per view: in a low-rank basis
(:mod:`sssjax.basis`), by damped CGLS over the exact forward model and its adjoint,

    min_a  sum_s || D_s - black - A_s(a) ||^2 + lam ||a||^2,    F_x = sum_r a_{x,r} B_r,

then clipped at zero (footprints are light: non-negative). The damping and the low rank keep
noise from being fitted: a view of pure noise gives footprints near zero.

The operator. Each camera pixel ``x`` has at most four bilinear corners ``j`` (projector
pixels) with weights ``beta``; corner ``j`` is lit only in the frame of its shift
``(j_y % m, j_x % m)``. So ``A`` is sparse: for every captured dot ``j`` the pixels whose
corners include it deposit ``beta F_x`` into an ``L x L`` patch around the dot's camera
position (``L = K + 2M``, ``M`` the pixels' spread around it), and the patches are added into
their frames. That is the dense ``splat`` of every dot pattern, computed in about ``4 K^2``
operations per pixel instead of ``m^2 K^2`` (the test checks it against :func:`sssjax.splat.splat`).
The adjoint is the same bookkeeping read the other way (:func:`render_dots_adjoint`: each pixel
gathers the ``K x K`` window of the frames its corners light). The solver uses that per-pixel
table both ways (:func:`render_dots_windows` is the adjoint's transpose), whose only static
arguments are sizes, so every view of one camera shares one compiled solver;
:func:`render_dots`' patches are the reference it is tested against. The geometry (which pixel
reaches which dot, with what weight) is bookkeeping done once on the host (:func:`dot_system`).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sssjax import basis as basis_lib, gather, raw, splat as splat_lib, tiles as tiles_lib
from sssjax.lowrank import splat_lowrank
from sssjax.splat import box_taps
from sssjax.inference import (
    energy_gains,
    on_default_device,
    refine_coefficients_lowrank,
    residual_region,
    support_box,
)

# The shape refinement's preconditioned CG steps in the fit (15, within 0.05 dB of 60 plain steps:
# docs/fidelity.md, "A faster refinement"); the inference runs its own ``relight.iterations``.
REFINE_STEPS = 15


class DotSystem(NamedTuple):
    """Host-side geometry of one view's dot captures (NumPy arrays; see the module docstring).

    pixels: ``(N, 2)`` int ``[y, x]`` of the fitted camera pixels.
    frame: ``(D,)`` int, the captured frame that lit dot ``d``.
    origin: ``(D, 2)`` int, camera ``[y, x]`` of patch ``d``'s top-left element.
    index: ``(Q, 2)`` int, the (patch, pixel row) of every pair "pixel reaches the patch's dot",
      sorted by the pixel's offset ``o`` from the patch anchor (``counts[o]`` pairs each).
    weight: ``(Q,)`` float32 bilinear weight of each pair.
    radius: ``M``; offsets ``o`` run over ``[-M, M]^2`` around the patch's anchor pixel.
    counts: pairs per offset, ``(2M + 1)^2`` Python ints (static shapes).
    k: footprint size; shape: ``(H, W)`` of the camera; frames: number of dot frames.
    """

    pixels: np.ndarray
    frame: np.ndarray
    origin: np.ndarray
    index: np.ndarray
    weight: np.ndarray
    radius: int
    k: int
    shape: tuple[int, int]
    frames: int
    counts: tuple[int, ...]


def bilinear_corners(
    correspondence: np.ndarray, projector_shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The four projector pixels and weights :func:`sssjax.splat.sample_projector` uses.

    Returns ``jy, jx (..., 4)`` int and ``beta (..., 4)`` float (0 where the coordinate is
    outside the projector or NaN), in the order (y0x0, y0x1, y1x0, y1x1).
    """
    hp, wp = projector_shape
    xp = correspondence[..., 0].astype(np.float32)
    yp = correspondence[..., 1].astype(np.float32)
    with np.errstate(invalid="ignore"):
        inside = (xp >= -0.5) & (xp < wp - 0.5) & (yp >= -0.5) & (yp < hp - 0.5)
    xc = np.clip(np.where(inside, xp, 0.0), 0.0, wp - 1.0)
    yc = np.clip(np.where(inside, yp, 0.0), 0.0, hp - 1.0)
    x0, y0 = np.floor(xc), np.floor(yc)
    fx, fy = xc - x0, yc - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, wp - 1), np.minimum(y0 + 1, hp - 1)
    jy = np.stack([y0, y0, y1, y1], -1)
    jx = np.stack([x0, x1, x0, x1], -1)
    beta = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return jy, jx, np.where(inside[..., None], beta, 0.0).astype(np.float32)


def box_corners(
    correspondence: np.ndarray, projector_shape: tuple[int, int], extent: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nine projector pixels and weights :func:`sssjax.splat.sample_projector_box` uses
    (box pixels averaged over a camera pixel ``extent`` projector px wide, ``(...)``): ``jy, jx
    (..., 9)`` int and ``beta (..., 9)`` float, 0 outside the projector or for NaN."""
    hp, wp = projector_shape
    xp = correspondence[..., 0].astype(np.float32)
    yp = correspondence[..., 1].astype(np.float32)
    with np.errstate(invalid="ignore"):
        inside = (xp >= -0.5) & (xp < wp - 0.5) & (yp >= -0.5) & (yp < hp - 0.5)
    a = np.clip(np.where(np.isfinite(extent), extent, 1.0), 1e-3, 1.0).astype(np.float32)
    xi, wx = box_taps(np.where(inside, xp, 0.0), a, wp)
    yi, wy = box_taps(np.where(inside, yp, 0.0), a, hp)
    jy = np.stack([np.asarray(yi[r], np.int64) for r in range(3) for _ in range(3)], -1)
    jx = np.stack([np.asarray(xi[q], np.int64) for _ in range(3) for q in range(3)], -1)
    beta = np.stack([np.asarray(wy[r] * wx[q]) for r in range(3) for q in range(3)], -1)
    return jy, jx, np.where(inside[..., None], beta, 0.0).astype(np.float32)


def _frame_of(shifts: np.ndarray, spacing: int) -> np.ndarray:
    """``(m, m)`` the index of the frame of each dot shift, -1 where none was captured; an error
    names a shift captured twice."""
    frame_of = -np.ones((spacing, spacing), np.int64)
    for i, (sy, sx) in enumerate(shifts):
        if frame_of[sy, sx] >= 0:
            raise ValueError(f"dot shift {(int(sy), int(sx))} appears twice among the dot frames")
        frame_of[sy, sx] = i
    return frame_of


def _patches(dot_id: np.ndarray, b: np.ndarray, py: np.ndarray, px: np.ndarray, max_radius: int):
    """Each (pixel, dot) pair's patch ``ginv`` and the patches' anchors ``(ay, ax)``: one patch per
    dot around the weighted mean position of its pixels; pixels farther than ``max_radius`` from
    it (decoding outliers, surfaces that see the same projector pixel) form further patches of the
    same dot, so the operator stays exact."""
    group = np.unique(dot_id, return_inverse=True)[1]
    for _ in range(16):
        _, ginv = np.unique(group, return_inverse=True)
        wsum = np.bincount(ginv, weights=b)
        ay = np.rint(np.bincount(ginv, weights=b * py) / wsum).astype(np.int64)
        ax = np.rint(np.bincount(ginv, weights=b * px) / wsum).astype(np.int64)
        far = np.maximum(np.abs(py - ay[ginv]), np.abs(px - ax[ginv])) > max_radius
        if not far.any():
            return ginv, ay, ax
        group = np.where(far, ginv + (ginv.max() + 1) * (1 + (py - ay[ginv] > 0) + 2 * (px - ax[ginv] > 0)), ginv)
    raise ValueError(
        f"the pixels of some dot spread more than max_radius={max_radius} camera px around "
        "every grouping tried: the correspondence is too noisy"
    )


def dot_system(
    correspondence: np.ndarray,
    pixel_mask: np.ndarray,
    *,
    projector_shape: tuple[int, int],
    spacing: int,
    shifts: np.ndarray,
    k: int,
    max_radius: int = 4,
    extent: np.ndarray | None = None,
) -> DotSystem:
    """Which fitted pixel reaches which captured dot, and with what bilinear weight (with
    ``extent (H, W)``: box projector pixels, :func:`box_corners`).

    Args:
      correspondence: ``(H, W, 2)`` decoded ``(x_p, y_p)``, NaN where invalid.
      pixel_mask: ``(H, W)`` bool, the pixels whose footprints are fitted.
      projector_shape: ``(Hp, Wp)``; spacing: dot spacing ``m``.
      shifts: ``(S, 2)`` the captured frames' ``(s_y, s_x)`` (frame ``i`` has shift ``shifts[i]``).
      k: footprint size K.
      max_radius: largest spread ``M`` (camera px) of a patch's pixels around its anchor; a dot's
        pixels beyond it are given further patches.
    """
    h, w = pixel_mask.shape
    shifts = np.asarray(shifts, np.int64).reshape(-1, 2)
    frame_of = _frame_of(shifts, spacing)
    sel = pixel_mask & np.isfinite(correspondence).all(-1)
    pixels = np.argwhere(sel)
    if extent is None:
        jy, jx, beta = bilinear_corners(correspondence[sel], projector_shape)  # (N, 4)
    else:
        jy, jx, beta = box_corners(correspondence[sel], projector_shape, np.asarray(extent)[sel])  # (N, 9)
    fr = frame_of[jy % spacing, jx % spacing]
    keep = (beta > 0) & (fr >= 0)
    pix = np.broadcast_to(np.arange(len(pixels))[:, None], beta.shape)[keep]
    dot_id = (jy * projector_shape[1] + jx)[keep]
    b, fr = beta[keep], fr[keep]
    if len(pix) == 0:
        none = np.zeros((0, 2), np.int64)
        return DotSystem(
            pixels, np.zeros(0, np.int64), none, none, np.zeros(0, np.float32), 0, k, (h, w), len(shifts), (0,)
        )
    # Duplicate (pixel, dot) pairs happen at the projector's border (clamped corners): merge them.
    pair = pix * (projector_shape[0] * projector_shape[1]) + dot_id
    upair, inv = np.unique(pair, return_inverse=True)
    b = np.bincount(inv, weights=b).astype(np.float32)
    pix = upair // (projector_shape[0] * projector_shape[1])
    dot_id = upair % (projector_shape[0] * projector_shape[1])
    fr = frame_of[(dot_id // projector_shape[1]) % spacing, (dot_id % projector_shape[1]) % spacing]
    py, px = pixels[pix, 0], pixels[pix, 1]
    ginv, ay, ax = _patches(dot_id, b, py, px, max_radius)
    dinv = ginv
    oy, ox = py - ay[dinv], px - ax[dinv]
    radius = int(max(np.abs(oy).max(), np.abs(ox).max()))
    dots = np.arange(len(ay))
    side = 2 * radius + 1
    slot = (oy + radius) * side + (ox + radius)
    order = np.lexsort((dinv, slot))  # pairs grouped by patch offset
    counts = np.bincount(slot, minlength=side * side)
    frame = np.zeros(len(dots), np.int64)
    frame[dinv] = fr
    origin = np.stack([ay - k // 2 - radius, ax - k // 2 - radius], -1)
    index = np.stack([dinv[order], pix[order]], -1)
    weight = b[order].astype(np.float32)
    return DotSystem(
        pixels, frame, origin, index, weight, radius, k, (h, w), len(shifts), tuple(int(c) for c in counts)
    )


@functools.partial(jax.jit, static_argnames=("radius", "shape", "frames", "counts", "patches"))
def render_dots(
    footprints: jax.Array,
    index: jax.Array,
    weight: jax.Array,
    frame: jax.Array,
    origin: jax.Array,
    *,
    radius: int,
    shape: tuple[int, int],
    frames: int,
    counts: tuple[int, ...],
    patches: int,
) -> jax.Array:
    """The dot frames ``(S, H, W, C)`` that footprints ``(N, K, K, C)`` of the system's pixels render
    (the splat of every dot pattern; see the module docstring). Linear in ``footprints``."""
    n, k, _, c = footprints.shape
    side = 2 * radius + 1
    ell = k + 2 * radius
    out_p = jnp.zeros((patches, ell, ell, c), footprints.dtype)
    start = 0
    for o, cnt in enumerate(counts):  # static offsets: rows of whole tiles, gathered and added
        if cnt == 0:
            continue
        oy, ox = divmod(o, side)
        sl = slice(start, start + cnt)
        tile = footprints[index[sl, 1]] * weight[sl, None, None, None]
        out_p = out_p.at[index[sl, 0], oy : oy + k, ox : ox + k].add(tile)
        start += cnt
    h, w = shape
    pad = ell
    out = jnp.zeros((frames, h + 2 * pad, w + 2 * pad, c), footprints.dtype)
    rows = origin[:, 0, None] + pad + jnp.arange(ell)
    cols = origin[:, 1, None] + pad + jnp.arange(ell)
    out = out.at[frame[:, None, None], rows[:, :, None], cols[:, None, :]].add(out_p)
    return out[:, pad : pad + h, pad : pad + w]


@functools.partial(jax.jit, static_argnames=("k",))
def render_dots_adjoint(
    frames: jax.Array, pixels: jax.Array, pixel_frame: jax.Array, pixel_weight: jax.Array, *, k: int
) -> jax.Array:
    """The transpose of :func:`render_dots`: dot frames ``(S, H, W, C)`` to footprints
    ``(N, K, K, C)`` of the system's ``pixels (N, 2)``, ``A^T D`` with ``(A^T D)_x =
    sum_j beta_{x,j} D_{f_{x,j}}[x - K//2 : x - K//2 + K]`` (the ``K x K`` window of each frame that
    pixel ``x`` lights, :func:`adjoint_arrays`' per-pixel table). Only gathers, which XLA CPU runs
    far faster than the scatters ``jax.linear_transpose`` makes of :func:`render_dots`
    (docs/measurements.md, "The dot operator's adjoint by gathers")."""
    c = frames.shape[-1]
    padded = jnp.pad(frames, ((0, 0), (k, k), (k, k), (0, 0)))  # windows reach K//2 outside the frame
    ys, xs = pixels[:, 0] + (k - k // 2), pixels[:, 1] + (k - k // 2)

    def window(f, y, x):
        return lax.dynamic_slice(padded, (f, y, x, 0), (1, k, k, c))[0]

    out = jnp.zeros((pixels.shape[0], k, k, c), frames.dtype)
    for j in range(pixel_frame.shape[1]):  # static: at most 4 bilinear (9 box) corners a pixel
        out = out + jax.vmap(window)(pixel_frame[:, j], ys, xs) * pixel_weight[:, j, None, None, None]
    return out


@functools.partial(jax.jit, static_argnames=("frames", "shape"))
def render_dots_windows(
    footprints: jax.Array,
    pixels: jax.Array,
    pixel_frame: jax.Array,
    pixel_weight: jax.Array,
    *,
    frames: int,
    shape: tuple[int, int],
) -> jax.Array:
    """:func:`render_dots` from the per-pixel table of :func:`adjoint_arrays`: footprints
    ``(N, K, K, C)`` of ``pixels (N, 2)`` to the dot frames ``(frames, H, W, C)``, ``D_f[x - K//2 :
    x - K//2 + K] += beta_{x,j} F_x`` for every pixel ``x`` and table entry ``j`` with ``f =
    pixel_frame[x, j]``. The exact transpose of :func:`render_dots_adjoint`, which is how it is
    computed. Its only static arguments are sizes, so every view of one camera with the same
    (padded) pixel count shares one compile, where :func:`render_dots`' per-offset pair counts are
    static and differ per view (docs/measurements.md, "The dot fit compiled once per camera")."""
    n, k, _, c = footprints.shape
    j = pixel_frame.shape[1]
    like = jax.ShapeDtypeStruct((frames,) + tuple(shape) + (c,), footprints.dtype)
    # One scatter of all N J weighted windows, fenced off from what produces and consumes it: fused
    # into CGLS's other terms, the same scatter ran slower (docs/measurements.md).
    where = jnp.repeat(pixels, j, axis=0)
    transpose = jax.linear_transpose(
        lambda d: render_dots_adjoint(d, where, pixel_frame.reshape(-1, 1), jnp.ones((n * j, 1), d.dtype), k=k), like
    )
    windows = lax.optimization_barrier(footprints)[:, None] * pixel_weight[:, :, None, None, None]
    return lax.optimization_barrier(transpose(windows.reshape((n * j, k, k, c)))[0])


@functools.partial(jax.jit, static_argnames=("frames", "shape"))
def render_points(
    values: jax.Array,
    pixels: jax.Array,
    pixel_frame: jax.Array,
    pixel_weight: jax.Array,
    *,
    frames: int,
    shape: tuple[int, int],
) -> jax.Array:
    """:func:`render_dots_windows` of centre-impulse footprints (an opaque background's): values
    ``(N, C)`` at ``pixels (N, 2)`` to the dot frames ``(frames, H, W, C)``, ``D_f[x] += beta_{x,j}
    v_x`` for every table entry ``j`` with ``f = pixel_frame[x, j]``: one value per entry instead
    of a ``K x K`` window."""
    c = values.shape[-1]
    out = jnp.zeros((frames,) + tuple(shape) + (c,), values.dtype)
    return out.at[pixel_frame, pixels[:, 0:1], pixels[:, 1:2]].add(pixel_weight[..., None] * values[:, None, :])


@jax.jit
def render_points_adjoint(
    frames: jax.Array, pixels: jax.Array, pixel_frame: jax.Array, pixel_weight: jax.Array
) -> jax.Array:
    """The transpose of :func:`render_points`: dot frames ``(S, H, W, C)`` to values ``(N, C)``,
    ``sum_j beta_{x,j} D_{f_{x,j}}[x]`` (a gather)."""
    taps = frames[pixel_frame, pixels[:, 0:1], pixels[:, 1:2]]  # (N, J, C)
    return jnp.sum(taps * pixel_weight[..., None], axis=1)


def adjoint_arrays(system: DotSystem) -> dict:
    """The per-pixel table :func:`render_dots_adjoint` reads: ``pixels (N, 2)``, and for each pixel
    the frames its corners light, ``pixel_frame (N, J)`` int, with their summed bilinear weights
    ``pixel_weight (N, J)`` (zero where a pixel has fewer than ``J`` frames); ``k``. A pixel's tile
    lands at its own position in every frame, whichever patch carries it, so pairs of one pixel
    and frame add."""
    pixels, table_f, table_w = _host_table(system)
    return dict(
        pixels=jnp.asarray(pixels), pixel_frame=jnp.asarray(table_f), pixel_weight=jnp.asarray(table_w), k=system.k
    )


def _host_table(system: DotSystem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`adjoint_arrays`' ``(pixels, pixel_frame, pixel_weight)`` as host arrays."""
    n, frames = len(system.pixels), max(system.frames, 1)
    pix = system.index[:, 1].astype(np.int64)
    key = pix * frames + system.frame[system.index[:, 0]]
    uniq, inv = np.unique(key, return_inverse=True)
    wsum = np.bincount(inv.ravel(), weights=system.weight, minlength=len(uniq)) if len(uniq) else np.zeros(0)
    upix, ufr = uniq // frames, uniq % frames
    per = np.bincount(upix, minlength=n)
    slot = np.arange(len(uniq)) - np.concatenate([[0], np.cumsum(per)[:-1]])[upix] if len(uniq) else upix
    j = max(1, int(per.max()) if n else 1)
    table_f, table_w = np.zeros((n, j), np.int32), np.zeros((n, j), np.float32)
    table_f[upix, slot], table_w[upix, slot] = ufr, wsum
    return np.asarray(system.pixels, np.int32), table_f, table_w


def _pixel_table(system: DotSystem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pixels, pixel_frame, pixel_weight)`` of :func:`adjoint_arrays` (host arrays), the
    entries a pixel padded to 4 (bilinear corners) or 9 (box corners) with zero weights, so views
    share the shapes."""
    pixels, table_f, table_w = _host_table(system)
    pad = [(0, 0), (0, (4 if table_f.shape[1] <= 4 else 9) - table_f.shape[1])]
    return pixels, np.pad(table_f, pad), np.pad(table_w, pad)


def _padded_table(system: DotSystem) -> tuple[int, list[np.ndarray]]:
    """The solver's row bucket ``nb`` (:func:`sssjax.tiles.bucket_count`, capped at the camera's
    pixels) and :func:`_pixel_table` padded to it (padded rows: zero weights at pixel (0, 0))."""
    h, w = system.shape
    nb = tiles_lib.bucket_count(len(system.pixels), h * w)
    return nb, [_pad_rows(t, nb) for t in _pixel_table(system)]


def system_arrays(system: DotSystem) -> dict:
    """The system's device arrays and static arguments for :func:`render_dots`."""
    return dict(
        index=jnp.asarray(system.index, jnp.int32),
        weight=jnp.asarray(system.weight),
        frame=jnp.asarray(system.frame, jnp.int32),
        origin=jnp.asarray(system.origin, jnp.int32),
        radius=system.radius,
        shape=tuple(system.shape),
        frames=system.frames,
        counts=system.counts,
        patches=len(system.frame),
    )


class FitResult(NamedTuple):  # host arrays
    coeffs: np.ndarray  # (N, R + 1, C)
    footprints: np.ndarray  # (N, K, K, C), clipped at 0
    residual: np.ndarray  # (iterations + 1,) relative data residual ||D - A a|| / ||D|| per iteration


@functools.partial(jax.jit, static_argnames=("shape",))
def splat_basis(
    coeffs: jax.Array, pixels: jax.Array, weights: jax.Array, basis: jax.Array, *, shape: tuple[int, int]
) -> jax.Array:
    """``splat`` of the low-rank footprints of ``pixels (N, 2)`` ``[y, x]`` (coefficients
    ``(N, R + 1, C)``) with weights ``(P, H, W, C)``, by FFT (:func:`sssjax.lowrank.splat_lowrank`);
    ``shape``: ``(H, W)``. Returns ``(P, H, W, C)``."""
    h, w = shape
    img = jnp.zeros((h, w) + coeffs.shape[1:], coeffs.dtype).at[pixels[:, 0], pixels[:, 1]].add(coeffs)
    return splat_lowrank(img, basis, weights)


def neighbour_pairs(pixels: np.ndarray) -> np.ndarray:
    """``(E, 2)`` row pairs of 4-neighbouring pixels (right and down) among ``pixels (N, 2)``."""
    if len(pixels) == 0:
        return np.zeros((0, 2), np.int64)
    h, w = pixels.max(0) + 2
    lookup = -np.ones((h, w), np.int64)
    lookup[pixels[:, 0], pixels[:, 1]] = np.arange(len(pixels))
    right = lookup[pixels[:, 0], pixels[:, 1] + 1]
    down = lookup[pixels[:, 0] + 1, pixels[:, 1]]
    rows = np.arange(len(pixels))
    pairs = np.concatenate([np.stack([rows, right], -1)[right >= 0], np.stack([rows, down], -1)[down >= 0]])
    return pairs


# Transcription: damped CGLS (conjugate gradients on the normal equations of a least-squares
# problem, Bjorck 1996, "Numerical Methods for Least Squares Problems", Algorithm 7.4.1).
@functools.partial(
    jax.jit,
    static_argnames=("shape", "frames", "iterations", "window"),
)
def _cgls(
    data,
    basis,
    a0,
    damping,
    smooth,
    pairs,
    couple,
    ratio,
    sampling,
    mix_t,
    dense,
    dense_w,
    dense_scale,
    free,
    delta,
    live,
    table_o,
    table_b,
    *,
    shape,
    frames,
    iterations,
    window,
):
    """Damped CGLS on ``|| [A; sqrt(mu) L; s A_dense; sqrt(nu) X] a - [D; 0; s E; 0] ||^2 + lam ||a||^2``
    (L: neighbour differences; ``A_dense``: the splat of the extra frames' patterns; X: the
    channel coupling of :func:`fit_footprints`). ``free (N, 1, 1)`` is 1 for a pixel with the
    whole basis and 0 for a background pixel, whose footprint is its first coefficient per channel
    times ``delta (R', C)`` (the centre impulse's coefficients). ``live (N, 1, 1)`` is 0 on the
    rows that only pad the pixel count to its bucket (:func:`sssjax.tiles.bucket_count`): their coefficients
    are held at zero, so they change no term.

    The rows are the object's (``table_o``, their per-pixel table ``(pixels, pixel_frame,
    pixel_weight)``: a ``K x K`` window rendered per table entry) then the background's
    (``table_b``, or None: a background footprint is the centre impulse, so its dot frames are one
    value per entry, :func:`render_points`). ``N`` is the two tables' rows."""
    k = basis.shape[1]
    no = table_o[0].shape[0]
    centre = basis[:, k // 2, k // 2, :]  # (R', C): a background row's footprint value, per coefficient
    pixels = table_o[0] if table_b is None else jnp.concatenate([table_o[0], table_b[0]])
    lo, hi = (k // 2 - window // 2, k // 2 - window // 2 + window) if window else (0, k)

    def effective(a):
        return live * (free * a + (1.0 - free) * a[:, :1, :] * delta[None])

    def footprints(a):  # the object rows'
        return basis_lib.reconstruct(effective(a)[:no], basis)

    def centres(a):  # the background rows' footprints: their centre impulse's value per channel
        return jnp.einsum("nrc,rc->nc", effective(a)[no:], centre)

    def sensed(frames_):  # what a Bayer sensor measures of them: the mixed colour's own channel
        return frames_ if sampling is None else (frames_ @ mix_t) * sampling

    def render(a):
        out = render_dots_windows(footprints(a), *table_o, frames=frames, shape=shape)
        if table_b is not None:
            out = out + render_points(centres(a), *table_b, frames=frames, shape=shape)
        return out

    def priors(a):  # every term but the dot frames'
        e = effective(a)
        out = (jnp.sqrt(smooth) * (e[pairs[:, 0]] - e[pairs[:, 1]]),)
        if dense is not None:
            out = out + (dense_scale * splat_basis(e, pixels, dense_w, basis, shape=shape),)
        if ratio is not None:
            # F_c sqrt(e_g / e_c) - F_g sqrt(e_c / e_g) for c in (r, b): one shape across channels
            win = basis_lib.reconstruct(e, basis)[:, lo:hi, lo:hi]
            q = jnp.sqrt(ratio)[:, None, None, :]  # (N, 1, 1, 2): sqrt(e_c / e_g)
            out = out + (jnp.sqrt(couple) * (win[..., 0::2] / q - win[..., 1:2] * q),)
        return out

    def fwd(a):
        return (sensed(render(a)),) + priors(a)

    # The adjoint: the dot operator's own (gathers, render_dots_adjoint) between the transposes of
    # the small linear maps around it, plus the priors' transpose.
    footprints_t = jax.linear_transpose(footprints, a0)
    centres_t = jax.linear_transpose(centres, a0)
    sensed_t = jax.linear_transpose(sensed, jax.ShapeDtypeStruct((frames,) + tuple(shape) + a0.shape[-1:], a0.dtype))
    priors_t = jax.linear_transpose(priors, a0)

    def adj(r):
        rs = sensed_t(r[0])[0]
        out = footprints_t(render_dots_adjoint(rs, *table_o, k=k))[0] + priors_t(tuple(r[1:]))[0]
        if table_b is not None:
            out = out + centres_t(render_points_adjoint(rs, *table_b))[0]
        return (out,)

    def dot(u, v):
        return sum(jnp.vdot(x, y).real for x, y in zip(jax.tree.leaves(u), jax.tree.leaves(v)))

    def sub(u, v, alpha):
        return jax.tree.map(lambda x, y: x - alpha * y, u, v)

    b = (data, jnp.zeros((pairs.shape[0],) + a0.shape[1:], a0.dtype))
    if dense is not None:
        b = b + (dense_scale * dense,)
    if ratio is not None:
        w_ = hi - lo
        b = b + (jnp.zeros((a0.shape[0], w_, w_, 2), a0.dtype),)
    norm_b = jnp.sqrt(dot(data, data))
    r = sub(b, fwd(a0), 1.0)
    s = adj(r)[0] - damping * a0
    state = (a0, r, s, s, dot(s, s))

    def step(state, _):
        x, r, s, p, gamma = state
        q = fwd(p)
        delta = dot(q, q) + damping * dot(p, p)
        alpha = jnp.where(delta > 0, gamma / jnp.where(delta > 0, delta, 1.0), 0.0)
        x = x + alpha * p
        r = sub(r, q, alpha)
        s = adj(r)[0] - damping * x
        g_new = dot(s, s)
        beta = jnp.where(gamma > 0, g_new / jnp.where(gamma > 0, gamma, 1.0), 0.0)
        return (x, r, s, s + beta * p, g_new), jnp.sqrt(dot(r[0], r[0])) / norm_b

    r0 = jnp.sqrt(dot(r[0], r[0])) / norm_b
    (x, _, _, _, _), hist = lax.scan(step, state, None, length=iterations)
    return effective(x), jnp.concatenate([r0[None], hist])


def _background_prior(background, basis: jax.Array, a0: jax.Array, pairs: np.ndarray, *, init):
    """What :func:`fit_footprints`' ``background`` pixels change. They are an opaque background
    (valid pixels outside the object mask): left the whole basis, a background pixel beside the
    object takes part of the object's light (its neighbours see nearly the same dots), and
    relighting through the object mask then loses it (docs/fidelity.md, "The object's rim"). The
    neighbour term couples only pixels of the same kind; the basis must span the centre impulse
    (``deltas >= 1``). Returns ``(free (N, 1, 1)`` 1 where a
    pixel has the whole basis, 0 where its footprint is the centre delta; ``delta (R', C)`` that
    delta's coefficients; the start ``a0`` with a background pixel's energy per channel in its
    first coefficient; the neighbour ``pairs`` between pixels of the same kind)."""
    n, c = a0.shape[0], a0.shape[-1]
    free = np.ones((n, 1, 1), np.float32)
    delta = np.zeros(basis.shape[:1] + (c,), np.float32)
    if background is None:
        return free, delta, a0, pairs
    background = np.asarray(background, bool)
    if background.shape != (n,):
        raise ValueError(f"background: expected ({n},) bool, one per fitted pixel, got {background.shape}")
    k_ = basis.shape[1]
    impulse = np.zeros((1,) + tuple(basis.shape[1:]), np.float32)
    impulse[0, k_ // 2, k_ // 2] = 1.0
    delta = np.asarray(basis_lib.project(jnp.asarray(impulse), basis))[0]
    err = np.abs(np.asarray(basis_lib.reconstruct(jnp.asarray(delta[None]), basis))[0] - impulse[0]).max()
    if err > 1e-4:
        raise ValueError(
            f"background: the basis does not span the centre impulse (error {err:.2g}); fit it with deltas >= 1"
        )
    free[background] = 0.0
    if init is not None:  # a background pixel's start is its energy per channel, first coefficient
        a0 = np.array(a0)
        energy = np.einsum("nrc,rc->nc", a0[background], delta) / np.maximum(np.sum(delta * delta, 0), 1e-12)
        a0[background] = 0.0
        a0[background, 0] = energy
        a0 = jnp.asarray(a0)
    return free, delta, a0, pairs[background[pairs[:, 0]] == background[pairs[:, 1]]]


def _coupling_ratio(coupling: float, channel_energy, window, *, k: int, channels: int) -> jax.Array | None:
    """The red/green and blue/green energy ratios ``(N, 2)`` of :func:`fit_footprints`' channel
    coupling prior (clipped to 1/400 .. 400), or None when it is off; errors name a bad window."""
    if not isinstance(window, (int, np.integer)) or not 0 <= window <= k:
        raise ValueError(f"coupling_window={window!r}: expected 0 (the whole footprint) to K = {k}")
    if coupling <= 0:
        return None
    if channel_energy is None or channels != 3:
        raise ValueError("coupling needs three channels and channel_energy (N, 3)")
    e = np.maximum(np.asarray(channel_energy, np.float64), 1e-12)
    return jnp.asarray(np.clip(e[:, 0::2] / e[:, 1:2], 1 / 400, 400), jnp.float32)


def fit_footprints(
    dot_frames: np.ndarray,
    system: DotSystem,
    basis: np.ndarray,
    *,
    init: np.ndarray | None = None,
    damping: float = 1e-2,
    smoothness: float = 1.0,
    extra_frames: np.ndarray | None = None,
    extra_weights: np.ndarray | None = None,
    extra_weight: float = 0.1,
    iterations: int = 40,
    coupling: float = 0.0,
    channel_energy: np.ndarray | None = None,
    coupling_window: int = 0,
    sampling: np.ndarray | None = None,
    mixing: np.ndarray | None = None,
    background: np.ndarray | None = None,
    span: np.ndarray | None = None,
) -> FitResult:
    """Footprints of ``system.pixels`` whose splat reproduces ``dot_frames`` (a :class:`FitResult`).

    Args:
      dot_frames: ``(S, H, W, C)`` dot frames with the black (ambient) frame subtracted, frame
        ``i`` of shift ``shifts[i]`` as given to :func:`dot_system`.
      system: :func:`dot_system`.
      basis: ``(R + 1, K, K, C)`` orthonormal per channel (:func:`sssjax.basis.fit_basis`).
      init: ``(N, K, K, C)`` starting footprints (e.g. the crop targets), projected onto the basis;
        default zero.
      damping: ``lam`` relative to the mean squared bilinear weight per pixel (the scale of
        ``A^T A``'s diagonal), so it means the same at any size.
      smoothness: ``mu``, the weight of ``sum ||a_x - a_x'||^2`` over 4-neighbours, relative to
        the same scale: neighbouring pixels see almost the same dots shifted by a pixel, so
        without it the split of light between them is ill-posed.
      extra_frames: optional ``(E, H, W, C)`` further captures of the view (white frame, HF PSP
        frames; black subtracted) that the footprints must also reproduce, with
        ``extra_weights (E, H, W, C)`` their patterns sampled at each pixel (zero off the fitted
        pixels) and ``extra_weight`` the weight of their residual.
      iterations: CGLS iterations.
      coupling: ``nu``, the weight (same scale as ``damping``) of a prior that the red and blue
        footprint of a pixel have the green one's shape, ``sum_x ||F_{x,c} sqrt(e_g/e_c) -
        F_{x,g} sqrt(e_c/e_g)||^2`` for ``c`` in (r, b), with ``channel_energy (N, 3)`` the pixels'
        light per channel ``e`` (e.g. the white frame). A Bayer sensor measures each channel of a
        dot's sharp image at a quarter (red, blue) or half (green) of its pixels; the direct peak
        has one shape in every channel, which is what this lends the others. 0: off.
      coupling_window: the centred ``w x w`` part of the footprint the prior covers (0: all ``K x K``).
      sampling: optional ``(H, W, C)`` 0/1 mask of the samples the sensor measured (a Bayer
        mosaic's :func:`sssjax.raw.cfa_masks`): the dot frames are then compared only there,
        after the colour mixing ``mixing (C, C)`` (``M``; default identity) is applied to the
        footprints' render, so demosaicing's interpolation of each dot's sharp image is not fitted.
      background: optional ``(N,)`` bool, pixels whose footprint is a delta at its centre (one
        energy per channel; :func:`_background_prior` says why).
      span: optional ``(E, J)`` span vectors of the light frames' patterns (:func:`sssjax.gather.pattern_span`):
        the same fit from ``J`` rotated frames (docs/fidelity.md, "Fewer frames, the same solution").
    """
    dot_frames = jnp.asarray(dot_frames, jnp.float32)
    if dot_frames.shape[:3] != (system.frames,) + tuple(system.shape):
        want = f"({system.frames}, {system.shape[0]}, {system.shape[1]}, C)"
        raise ValueError(f"dot_frames: expected {want}, got {tuple(dot_frames.shape)}")
    n = len(system.pixels)
    basis = jnp.asarray(basis, jnp.float32)
    c = dot_frames.shape[-1]
    if n == 0:
        z = np.zeros((0, basis.shape[0], c), np.float32)
        return FitResult(
            z, np.zeros((0,) + basis.shape[1:3] + (c,), np.float32), np.zeros((iterations + 1,), np.float32)
        )
    a0 = jnp.zeros((n, basis.shape[0], c), jnp.float32)
    a0 = a0 if init is None else basis_lib.project(jnp.asarray(init, jnp.float32), basis)
    diag = float(np.sum(system.weight**2)) / max(n, 1)
    free, delta, a0, pairs = _background_prior(background, basis, a0, neighbour_pairs(system.pixels), init=init)
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    light = (None, None) if extra_frames is None else (f32(extra_frames), f32(extra_weights))
    light = light if extra_frames is None or span is None else gather.rotate(span, *light)
    ratio = _coupling_ratio(coupling, channel_energy, coupling_window, k=basis.shape[1], channels=c)
    mix_t = np.eye(c) if mixing is None else np.asarray(mixing).T
    sensor = (None, None) if sampling is None else (f32(sampling), f32(mix_t))
    scalars = tuple(jnp.float32(v * diag) for v in (damping, smoothness, coupling)) + (jnp.float32(extra_weight),)
    return _padded_fit(system, dot_frames, basis, a0, free, delta, np.asarray(pairs, np.int32), ratio, scalars,
                       sensor, light, iterations=int(iterations), window=int(coupling_window))  # fmt: skip


def _padded_fit(
    system, dot_frames, basis, a0, free, delta, pairs, ratio, scalars, sensor, light, *, iterations, window
):
    """:func:`_cgls` on the object's rows then the background's, each padded to a bucket
    (:func:`sssjax.tiles.bucket_count`: views of one camera share the compile), and the
    :class:`FitResult` of the unpadded rows in their own order (host arrays).
    ``scalars``: the damping, smoothness and coupling weights (scaled) and the light frames' weight."""
    n, (h, w) = len(system.pixels), system.shape
    damping, smoothness, coupling, extra_weight = scalars
    table = _pixel_table(system)
    # The solver's rows: the object's, then the background's (delta footprints: one value per dot
    # frame entry, not a K x K window), each padded to its bucket. pos[i]: original row i's place.
    whole = np.asarray(free).reshape(-1) > 0.5  # the rows with the whole basis: the object's
    kinds = [np.flatnonzero(whole), np.flatnonzero(~whole)]
    sizes = [tiles_lib.bucket_count(len(rows), h * w) if len(rows) else 0 for rows in kinds]
    pos = np.empty(n, np.int64)
    pos[kinds[0]], pos[kinds[1]] = np.arange(len(kinds[0])), sizes[0] + np.arange(len(kinds[1]))

    def laid(x, value=0.0):  # (n, ...) in the solver's row order and padding
        x = np.asarray(x)
        out = np.full((sizes[0] + sizes[1],) + x.shape[1:], value, x.dtype)
        out[pos] = x
        return out

    tables = [[_pad_rows(t[rows], size) for t in table] for rows, size in zip(kinds, sizes)]
    pairs = _pad_rows(pos[np.asarray(pairs, np.int64)].astype(np.int32), tiles_lib.bucket_count(len(pairs), 2 * h * w))
    a, hist = _cgls(
        dot_frames, basis, laid(a0), damping, smoothness, pairs, coupling, None if ratio is None else laid(ratio, 1.0),
        *sensor, *light, extra_weight, laid(free, 1.0), jnp.asarray(delta), laid(np.ones((n, 1, 1), np.float32)),
        tables[0], tables[1] if len(kinds[1]) else None,
        shape=(h, w), frames=system.frames, iterations=iterations, window=window,
    )  # fmt: skip
    fp = _clipped_footprints(a, basis)
    return FitResult(np.asarray(a)[pos], np.asarray(fp)[pos], np.asarray(hist))


@jax.jit
def _clipped_footprints(coeffs: jax.Array, basis: jax.Array) -> jax.Array:
    """Footprints ``(N, K, K, C)`` of coefficients ``(N, R', C)``, clipped at zero."""
    return jnp.maximum(basis_lib.reconstruct(coeffs, basis), 0.0)


def _pad_rows(x, rows: int, value: float = 0.0) -> np.ndarray:
    """``x`` with rows of ``value`` appended along its first axis up to ``rows`` (on the host:
    an eager ``jnp.pad`` compiles once per shape)."""
    x = np.asarray(x)
    extra = rows - x.shape[0]
    return x if extra <= 0 else np.pad(x, [(0, extra)] + [(0, 0)] * (x.ndim - 1), constant_values=value)


def crosstalk_estimate(red: np.ndarray, green: np.ndarray, blue: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The camera's colour mixing ``M (3, 3)`` up to column scale, from flat R/G/B captures.

    A flat projector colour ``c`` gives ``M[:, c] * E_c(y)`` at every pixel, so the colour of the
    capture summed over the object is column ``c`` of ``M`` times a scale; columns are scaled to
    ``M[c, c] = 1`` (the scale belongs to the footprints' per-channel energy). Fitting footprints on
    ``M^-1`` applied to the dot frames keeps the mixing out of them: a per-channel footprint cannot
    hold it (a red pattern lights only the red channel of a splat), the colour matrix fitted after
    relighting can.

    Args: ``(H, W, 3)`` black-subtracted captures and the ``(H, W)`` pixels to sum over.
    """
    cols = []
    for c, img in enumerate((red, green, blue)):
        s = np.asarray(img, np.float64)[mask].sum(0)
        if not s[c] > 0:
            raise ValueError(f"flat capture of channel {c} has no light in channel {c} inside the mask")
        cols.append(s / s[c])
    return np.stack(cols, 1).astype(np.float32)


class TargetFitConfig(NamedTuple):
    """Settings of the dot-consistent target fit (docs/fidelity.md has the ablation)."""

    rank: int = 8  # principal components of the crop targets beside the mean
    deltas: int = 9  # impulses at the centre's 3x3 added to the basis
    damping: float = 0.01
    smoothness: float = 1.0
    extra_weight: float = 0.3  # weight of the white frame and HF PSP frames as constraints (0: off)
    iterations: int = 40
    unmix: bool = True  # fit on M^-1 (dot frames), M from the R/G/B captures
    energy_gains: bool = True  # then per-pixel gains so the footprints reproduce the white/HF frames
    gain_damping: float = 0.01  # the gains' damping towards 1 (sssjax.inference.energy_gains)
    gain_iterations: int = 15  # preconditioned CG (sssjax.inference.energy_gains)
    coupling: float = 0.0  # prior of one shape across channels (fit_footprints; 0: off)
    coupling_window: int = 0  # its centred window (0: the whole footprint)
    mosaic: bool = False  # fit the dot frames' measured Bayer samples only (needs the session's cfa)
    light_frames: str = "hf"  # the PSP frames fitted beside the white: "hf" (six) or "psp" (every one)
    # The PSP and white frames of a Bayer session demosaiced again by constant hue ("constant_hue"),
    # or as the session demosaics them (""). Rig-dependent: +1.5 dB on the virtual rig's soft rim,
    # -2.5 dB where the rim is hard (docs/fidelity.md, "The light frames' demosaic"), so off here;
    # the virtual rig's experiments turn it on (experiments/common.py).
    light_demosaic: str = ""
    # Fitted pixels outside the object mask: "delta" (an opaque background: one energy per channel
    # at the centre) or "free" (the whole basis, as first built); docs/fidelity.md, "The object's rim".
    background: str = "delta"
    gain_residual: str = "object"  # where the gains compare the captures: the "object" mask or "all" pixels
    refine_shapes: bool = False  # then the coefficients refined from the same captures (the fit as the prior)
    refine_damping: float = 0.03  # its damping (sssjax.inference.refine_coefficients_lowrank)
    # Model-guided re-demosaicing (residual interpolation, redemosaic_frames): after the fit, the
    # dot, white and PSP frames are demosaiced again as the fit's render plus this method's demosaic
    # of the residual at the measured samples, and the fit goes on from there, `redemosaic_passes`
    # times. "" is off; a Bayer session only (docs/fidelity.md, "The rim's error is the demosaic's").
    redemosaic: str = ""
    redemosaic_passes: int = 1


def redemosaic_frames(frames: jax.Array, render: jax.Array, *, cfa: str, method: str = "bilinear") -> jax.Array:
    """Captures demosaiced again around a model's render: ``render + demosaic(mosaic(frames - render))``.

    Residual interpolation: a demosaic interpolates each unmeasured sample from its neighbours,
    which is biased where the image has sharp structure (an object's edge, a dot). Where a model
    ``render`` of the same frame holds that structure, the residual at the measured samples is
    smooth, and interpolating it instead keeps the samples the sensor measured exactly while the
    unmeasured ones follow the model.

    Args:
      frames: ``(F, H, W, 3)`` demosaiced captures (camera colours; a demosaic keeps the measured
        samples, so ``frames`` at them are the mosaic's values).
      render: ``(F, H, W, 3)`` the model's expected captures in the same units and colours.
      cfa: the sensor's Bayer layout; method: the demosaic of the residual (:func:`sssjax.raw.demosaic`).

    Returns ``(F, H, W, 3)``; equals ``frames`` at the measured samples.
    """
    frames = jnp.asarray(frames, jnp.float32)
    render = jnp.asarray(render, jnp.float32)
    if frames.shape != render.shape or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames {frames.shape} and render {render.shape}: expected the same (F, H, W, 3)")
    sampling = raw.cfa_masks(frames.shape[1:3], cfa=cfa).astype(jnp.float32)
    residual = jnp.sum((frames - render) * sampling, axis=-1)
    return render + jax.vmap(lambda r: raw.demosaic(r, cfa=cfa, method=method))(residual)


def view_targets(
    *,
    dot_frames: np.ndarray,
    dot_shifts: np.ndarray,
    spacing: int,
    correspondence: np.ndarray,
    fit_mask: np.ndarray,
    coords: np.ndarray,
    basis: np.ndarray,
    projector_shape: tuple[int, int],
    k: int,
    extra_frames: np.ndarray | None = None,
    extra_patterns: np.ndarray | None = None,
    crosstalk: np.ndarray | None = None,
    init: np.ndarray | None = None,
    config: TargetFitConfig = TargetFitConfig(),
    dense: bool = False,
    cfa: str | None = None,
    object_mask: np.ndarray | None = None,
    extent: np.ndarray | None = None,
) -> tuple[np.ndarray, dict] | tuple[np.ndarray, dict, np.ndarray]:
    """Dot-consistent footprints of one view at ``coords (N, 2)`` (its dataset pixels).

    Args:
      dot_frames: ``(S, H, W, C)`` black-subtracted dot frames of shifts ``dot_shifts (S, 2)``.
      correspondence: ``(H, W, 2)`` decoded; fit_mask: ``(H, W)`` the pixels whose footprints are
        fitted (every valid pixel, so light of pixels outside the dataset is explained too).
      coords: pixels to return (a subset of ``fit_mask``); basis: ``(R', K, K, C)``.
      extra_frames / extra_patterns: ``(E, H, W, C)`` black-subtracted captures and ``(E, Hp, Wp, C)``
        their projector images (white, HF PSP), used when ``config.extra_weight > 0``.
      crosstalk: ``(3, 3)`` mixing to undo (:func:`crosstalk_estimate`), or None.
      init: optional ``(N_fit, K, K, C)`` start.
      object_mask: ``(H, W)`` the object; with ``config.background = "delta"`` the fitted pixels
        outside it get delta footprints (:func:`fit_footprints`'s ``background``).
      extent: ``(H, W)`` camera pixel sides in projector px where the projector has box pixels
        (dots and light frames sampled as :func:`sssjax.splat.sample_projector_box`), or None.

    Returns ``(targets (N, K, K, C), info)``; ``info`` holds the relative dot residual. With
    ``dense``, also the coefficient map ``(H, W, R', C)`` of the same footprints at ``coords``
    (zero elsewhere; the targets are its reconstruction clipped at 0): the dense predictor's
    targets (:mod:`sssjax.models.dense`).
    """
    _check_fit_config(config, object_mask)
    system = dot_system(
        correspondence,
        fit_mask,
        projector_shape=projector_shape,
        spacing=spacing,
        shifts=dot_shifts,
        k=k,
        extent=extent,
    )
    unmixed = _unmixer(crosstalk)
    data, kwm = _dot_data(config, dot_frames, unmixed, crosstalk=crosstalk, cfa=cfa)
    kw = _light_constraints(
        config, system, unmixed(extra_frames) if extra_frames is not None else None, extra_patterns,
        correspondence=correspondence, fit_mask=fit_mask, object_mask=object_mask, extent=extent,
    )  # fmt: skip

    def fit(frames, start):  # kw is read at each call: a re-demosaiced pass updates its extra frames
        return fit_footprints(frames, system, basis, init=start, damping=config.damping,
                              smoothness=config.smoothness, iterations=config.iterations, **kw, **kwm)  # fmt: skip

    res = fit(data, init)
    if config.redemosaic and cfa is not None:
        res = _redemosaiced_fit(
            fit, res, config, system, basis, kw, dot_frames, extra_frames, unmixed, crosstalk=crosstalk, cfa=cfa
        )
    out, coeff_map, ok = _returned(res, system, coords, fit_mask.shape)
    if "extra_frames" in kw:
        coeff_map, out = _from_light_frames(config, coeff_map, out, basis, kw, coords=coords, ok=ok)
    hist = np.asarray(res.residual)
    info = dict(dot_residual=float(hist[-1]), dot_residual_start=float(hist[0]),
                fitted_pixels=int(len(system.pixels)), patches=int(len(system.frame)))  # fmt: skip
    return (out, info, coeff_map) if dense else (out, info)


def _unmixer(crosstalk: np.ndarray | None) -> Callable[[np.ndarray], np.ndarray]:
    """``frames (..., 3) -> frames @ M^-T``: the R/G/B cross-talk ``M`` undone (identity for None)."""
    if crosstalk is None:
        return lambda frames: frames
    unmix = np.linalg.inv(np.asarray(crosstalk, np.float64)).T.astype(np.float32)
    return lambda frames: frames @ unmix


def _dot_data(config: TargetFitConfig, dot_frames: np.ndarray, unmixed, *, crosstalk, cfa: str | None):
    """The dot frames as fitted and :func:`fit_footprints`' sensor keywords: with
    ``config.mosaic`` on a Bayer session the measured samples only (a demosaic keeps them: these
    are the raw values), compared after the colour mixing; else the unmixed frames (an RGB sensor
    measures every sample: the usual fit)."""
    if config.mosaic and cfa is not None:
        sampling = np.asarray(raw.cfa_masks(dot_frames.shape[1:3], cfa=cfa), np.float32)
        return dot_frames * sampling, dict(sampling=sampling, mixing=crosstalk)
    return unmixed(dot_frames), {}


def _returned(res: FitResult, system: DotSystem, coords: np.ndarray, shape: tuple[int, int]):
    """The fit's footprints ``(N, K, K, C)`` at ``coords`` (zero where a pixel was not fitted),
    the coefficient map ``(H, W, R', C)`` of those pixels (zero elsewhere) and ``ok (N,)``, which
    of ``coords`` were fitted."""
    row = -np.ones(shape, np.int64)
    row[system.pixels[:, 0], system.pixels[:, 1]] = np.arange(len(system.pixels))
    r = row[coords[:, 0], coords[:, 1]]
    ok = r >= 0
    coeff_map = np.zeros(tuple(shape) + tuple(res.coeffs.shape[1:]), np.float32)
    coeff_map[coords[ok, 0], coords[ok, 1]] = np.asarray(res.coeffs)[r[ok]]
    out = np.zeros((len(coords),) + tuple(res.footprints.shape[1:]), np.float32)
    out[ok] = np.asarray(res.footprints)[r[ok]]
    return out, coeff_map, ok


def _redemosaiced_fit(fit, res, config, system, basis, kw, dot_frames, extra_frames, unmixed, *, crosstalk, cfa):
    """Residual interpolation around the fit (docs/fidelity.md, "The rim's error is the
    demosaic's"), ``config.redemosaic_passes`` times: the render of every fitted pixel (the
    table's deltas too), in camera colours, holds the dots' and the object edge's sharp structure
    that a demosaic interpolates with a bias; the dot and light frames are demosaiced again around
    it (:func:`redemosaic_frames`) and ``fit(frames, start)`` goes on from the last fit. Updates
    ``kw["extra_frames"]`` (the light constraints) in place."""
    mix_t = (np.eye(3, dtype=np.float32) if crosstalk is None else np.asarray(crosstalk, np.float32)).T
    b = jnp.asarray(basis, jnp.float32)
    shape, n = tuple(system.shape), len(system.pixels)
    nb, table = _padded_table(system)  # the solver's rows: shapes shared by views
    for _ in range(int(config.redemosaic_passes)):
        coeffs = jnp.asarray(_pad_rows(res.coeffs, nb))
        fp_all = basis_lib.reconstruct(coeffs, b)
        render = render_dots_windows(fp_all, *table, frames=system.frames, shape=shape) @ mix_t
        data = unmixed(np.asarray(redemosaic_frames(dot_frames, render, cfa=cfa, method=config.redemosaic)))
        if "extra_frames" in kw:
            er = splat_basis(coeffs, jnp.asarray(table[0]), jnp.asarray(kw["extra_weights"]), b, shape=shape)
            e = redemosaic_frames(extra_frames, er @ mix_t, cfa=cfa, method=config.redemosaic)
            kw["extra_frames"] = unmixed(np.asarray(e))
        res = fit(data, np.asarray(fp_all)[:n])
    return res


def _check_fit_config(config: TargetFitConfig, object_mask: np.ndarray | None) -> None:
    """Errors naming a bad ``data.target_fit`` value (before any work)."""

    if config.background not in ("free", "delta"):
        raise ValueError(f"data.target_fit.background={config.background!r}: expected 'delta' or 'free'")
    if config.background == "delta" and object_mask is None:
        raise ValueError("data.target_fit.background='delta' needs the object mask (object_mask)")
    residual_region(config.gain_residual, None, key="data.target_fit.gain_residual")
    if config.redemosaic:
        if config.redemosaic not in raw.DEMOSAIC_METHODS:
            raise ValueError(
                f"data.target_fit.redemosaic={config.redemosaic!r}: expected '' (off) or one of {raw.DEMOSAIC_METHODS}"
            )
        if config.mosaic:
            raise ValueError("data.target_fit.redemosaic needs mosaic=False (a mosaic fit never sees the demosaic)")
        if not isinstance(config.redemosaic_passes, (int, np.integer)) or config.redemosaic_passes < 1:
            raise ValueError(f"data.target_fit.redemosaic_passes={config.redemosaic_passes!r}: expected an int >= 1")


def _light_constraints(
    config: TargetFitConfig,
    system: DotSystem,
    extra_frames: np.ndarray | None,
    extra_patterns: np.ndarray | None,
    *,
    correspondence: np.ndarray,
    fit_mask: np.ndarray,
    object_mask: np.ndarray | None,
    extent: np.ndarray | None,
) -> dict[str, Any]:
    """:func:`fit_footprints`' keywords beyond the dot frames: the light frames as constraints
    (``extra_frames`` unmixed, their patterns sampled at each fitted pixel, and their patterns'
    ``span`` vectors), the channel coupling
    prior (its pixels' colour from the white frame) and the background pixels."""

    kw: dict[str, Any] = {}
    if config.extra_weight > 0 and extra_frames is not None and len(extra_frames):
        corr = np.where(fit_mask[..., None], correspondence, np.nan)
        kw = dict(
            extra_frames=extra_frames,
            extra_weights=np.asarray(
                splat_lib.projector_light(
                    jnp.asarray(extra_patterns, jnp.float32),
                    jnp.asarray(corr, jnp.float32),
                    None if extent is None else jnp.asarray(extent, jnp.float32),
                )
            ),
            extra_weight=config.extra_weight,
            span=np.asarray(gather.pattern_span(jnp.asarray(extra_patterns, jnp.float32))),
        )
    if config.coupling > 0:
        flat = [i for i, p in enumerate(extra_patterns if "extra_frames" in kw else ()) if np.all(np.asarray(p) == 1)]
        if not flat:
            raise ValueError("the channel coupling needs the white frame (extra_frames) for the pixels' colour")
        white = kw["extra_frames"][flat[-1]]
        kw.update(
            coupling=config.coupling,
            coupling_window=config.coupling_window,
            channel_energy=white[system.pixels[:, 0], system.pixels[:, 1]],
        )
    if config.background == "delta":
        kw["background"] = ~np.asarray(object_mask, bool)[system.pixels[:, 0], system.pixels[:, 1]]
    return kw


def _from_light_frames(
    config: TargetFitConfig,
    coeff_map: np.ndarray,
    out: np.ndarray,
    basis: np.ndarray,
    kw: dict,
    *,
    coords: np.ndarray,
    ok: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The returned pixels' coefficient map ``(H, W, R', C)`` and footprints ``out (N, K, K, C)``
    at ``coords (N, 2)``, of which ``ok (N,)`` were fitted (:func:`_returned`), corrected by the
    light frames the fit saw: per-pixel energy gains (``config.energy_gains``), then the
    coefficients refined from the same captures (``config.refine_shapes``), as inference does
    (:mod:`sssjax.inference`)."""

    sel = np.zeros(coeff_map.shape[:2], bool)  # the returned pixels (the ones relighting will use)
    sel[coords[ok, 0], coords[ok, 1]] = True
    at = (coords[:, 0], coords[:, 1])
    # Both solves on the returned pixels' box: the same minimiser at its cost (inference.support_box).
    margin = 0 if config.gain_residual == "object" else int(basis.shape[1]) // 2
    box = support_box(sel, margin=margin)
    sel_b = jnp.asarray(sel[box])
    weights = jnp.asarray(np.asarray(kw["extra_weights"])[:, box[0], box[1]]) * sel_b[None, ..., None]
    frames = jnp.asarray(np.asarray(kw["extra_frames"], np.float32)[:, box[0], box[1]])
    if kw.get("span") is not None:  # the same solves from the frames' span (fit_footprints' span)
        frames, weights = gather.rotate(kw["span"], frames, weights)
    if config.energy_gains:
        # The low-rank fit leaves per-pixel energy errors the white/HF frames still see; a gain
        # per pixel and channel of the returned pixels removes them (docs/fidelity.md: +3-4 dB on
        # smooth patterns). A gain scales a pixel's coefficients of its channel too.
        full = np.zeros(coeff_map.shape[:2] + out.shape[1:], np.float32)
        full[coords[ok, 0], coords[ok, 1]] = out[ok]
        gains = np.ones(coeff_map.shape[:2] + out.shape[-1:], np.float32)
        gains[box] = np.asarray(
            energy_gains(
                jnp.asarray(full[box]),
                weights,
                frames,
                sel_b,
                damping=config.gain_damping,
                iterations=config.gain_iterations,
                where=residual_region(config.gain_residual, sel_b, key="data.target_fit.gain_residual"),
            )
        )
        out = out * gains[at][:, None, None, :]
        coeff_map = coeff_map * gains[:, :, None, :]
    if config.refine_shapes:
        # Then the coefficients themselves from the same captures, the fit as the prior, inside
        # the returned pixels (sssjax.inference.refine_coefficients_lowrank, what inference does).
        b = jnp.asarray(basis, jnp.float32)
        coeff_map = np.array(coeff_map, np.float32)
        # Placed as the inference places them (jobs.relight.refined_coefficients), and the step
        # count passed, not defaulted: a program is keyed by its arguments' placement and by the
        # arguments given, so the fit and the evaluation share its compile.
        placed = [on_default_device(x) for x in (coeff_map[box], b, weights, frames, sel_b)]
        coeff_map[box] = np.asarray(
            refine_coefficients_lowrank(*placed, damping=config.refine_damping, iterations=REFINE_STEPS)
        )
        out = out.copy()
        out[ok] = np.maximum(np.asarray(basis_lib.reconstruct(jnp.asarray(coeff_map[at][ok]), b)), 0.0)
    return coeff_map, out
