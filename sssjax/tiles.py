"""Footprint dataset extraction (docs/design.md "Light transport and footprints"; paper, Method).

For camera pixel x with projector coordinate pi(x), the projector pixel ``j = round(pi(x))`` was
lit in exactly one dot frame, the one with shift ``(j_y % m, j_x % m)``. The *target* tile of x
is the ``K x K`` crop of that frame (minus the black frame: ambient light) centred on x, times
``|det d pi / d x|`` (x receives that share of projector pixel j's light, so the scaled crop is
the response to light entering x's own patch). The crop also holds the light of the other
camera pixels that pixel j reaches (bilinear spread, ``1 / |det J|`` pixels), so a target equals
the true footprint blurred by that spread.

The *input* tile of x is the ``K x K`` crop of the six highest-frequency PSP frames centred on x:
``6 * C`` channels, ordered (direction x steps 0..N-1, direction y steps 0..N-1) x RGB.

These are NumPy functions on host arrays (crop bookkeeping, not differentiated).
"""

from __future__ import annotations

from typing import Callable

import numpy as np


def bucket_count(n: int, cap: int | None = None) -> int:
    """``n`` rounded up to a multiple of half the largest power of two not above it (under 1.5x;
    at most ``cap`` when ``n <= cap``): the row counts that jitted programs over a variable number
    of pixels or tiles are padded to, so calls with similar counts share one compile."""
    if n <= 0:
        return 0
    step = max(1, (1 << (int(n).bit_length() - 1)) // 2)
    up = -(-int(n) // step) * step
    return up if cap is None else max(int(n), min(up, int(cap)))


def grown_span(any_along: np.ndarray, margin: int, size: Callable[[int], int]) -> slice | None:
    """The slice of an axis covering its True entries ``any_along`` ``(n,)`` grown by ``margin``
    on each side, ``size(length)`` long (at most ``n``: how callers round it to few compiled
    shapes) and moved to stay inside ``[0, n)``; None where nothing is True."""
    hit = np.flatnonzero(np.asarray(any_along, bool))
    if not len(hit):
        return None
    n = len(any_along)
    lo, hi = max(int(hit[0]) - margin, 0), min(int(hit[-1]) + 1 + margin, n)
    length = min(int(size(hi - lo)), n)
    lo = max(min(lo, n - length), 0)
    return slice(lo, lo + length)


def crop_tiles(image: np.ndarray, centres: np.ndarray, k: int) -> np.ndarray:
    """``K x K`` crops of ``image`` ``(H, W, C)`` centred (at ``K // 2``) on ``centres`` ``(N, 2)``
    ``[y, x]``; zero outside the image. Returns ``(N, K, K, C)``."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[..., None]
    c = k // 2
    padded = np.pad(image, ((c, k - c - 1), (c, k - c - 1), (0, 0)))
    win = np.lib.stride_tricks.sliding_window_view(padded, (k, k), axis=(0, 1))  # (H, W, C, K, K)
    ys, xs = centres[:, 0], centres[:, 1]
    return np.ascontiguousarray(np.transpose(win[ys, xs], (0, 2, 3, 1)))


def dot_shift_of(correspondence: np.ndarray, *, spacing: int) -> np.ndarray:
    """The dot shift ``(s_y, s_x)`` ``(H, W, 2)`` int whose frame lit ``round(pi(x))``; -1 where
    the correspondence is invalid."""
    j = np.round(np.nan_to_num(correspondence, nan=-1.0)).astype(np.int64)
    shift = np.stack([j[..., 1] % spacing, j[..., 0] % spacing], axis=-1)
    return np.where(np.isfinite(correspondence).all(-1, keepdims=True), shift, -1)


def local_jacobian_det(correspondence: np.ndarray, valid: np.ndarray, *, radius: int = 2) -> np.ndarray:
    """``|det d pi / d x|`` ``(H, W)`` from a least-squares plane fit of ``x_p`` and ``y_p`` over the
    valid pixels of a ``(2r+1)^2`` window: robust to the decoder's per-pixel noise where central
    differences are not. NaN where fewer than 4 valid neighbours."""
    jac = local_jacobian(correspondence, valid, radius=radius)
    det = np.abs(jac[..., 0, 0] * jac[..., 1, 1] - jac[..., 0, 1] * jac[..., 1, 0])
    return det.astype(np.float32)


def local_jacobian(correspondence: np.ndarray, valid: np.ndarray, *, radius: int = 2) -> np.ndarray:
    """``d pi / d x`` ``(H, W, 2, 2)``: ``[..., i, j] = d(x_p, y_p)_i / d(x, y)_j`` by the plane fit of
    :func:`local_jacobian_det`; NaN where fewer than 4 valid neighbours."""
    import cv2

    valid = np.asarray(valid, bool) & np.isfinite(correspondence).all(-1)
    w = valid.astype(np.float64)
    h, wd = valid.shape
    yy, xx = np.mgrid[0:h, 0:wd].astype(np.float64)
    size = (2 * radius + 1, 2 * radius + 1)

    def box(a):
        return cv2.boxFilter(a, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)

    s = box(w)
    sx, sy = box(w * xx), box(w * yy)
    mx, my = sx / np.maximum(s, 1), sy / np.maximum(s, 1)
    cxx = box(w * xx * xx) - s * mx * mx
    cyy = box(w * yy * yy) - s * my * my
    cxy = box(w * xx * yy) - s * mx * my
    det_c = cxx * cyy - cxy**2
    grads = []
    for ch in range(2):
        v = np.where(valid, correspondence[..., ch], 0.0).astype(np.float64)
        sv = box(w * v)
        mv = sv / np.maximum(s, 1)
        cxv = box(w * xx * v) - s * mx * mv
        cyv = box(w * yy * v) - s * my * mv
        gx = (cyy * cxv - cxy * cyv) / np.where(det_c > 1e-9, det_c, np.nan)
        gy = (cxx * cyv - cxy * cxv) / np.where(det_c > 1e-9, det_c, np.nan)
        grads.append((gx, gy))
    (xpx, xpy), (ypx, ypy) = grads
    jac = np.stack([np.stack([xpx, xpy], -1), np.stack([ypx, ypy], -1)], -2)
    return np.where(((s >= 4) & valid)[..., None, None], jac, np.nan).astype(np.float32)


def check_spacing(spacing: int, k: int, jacobian_det: np.ndarray) -> float:
    """Dots ``spacing`` projector px apart land ``spacing / sqrt(|det J|)`` camera px apart; that
    must be at least K or neighbouring footprints overlap in a target tile (docs/design.md: an error,
    not a silent overlap). Uses the 95th percentile of ``|det J|`` (the densest projection).
    Returns the distance in camera px."""
    dets = jacobian_det[np.isfinite(jacobian_det)]
    if dets.size == 0:
        raise ValueError("no valid pixels to measure the dot spacing on")
    distance = float(spacing / np.sqrt(np.percentile(dets, 95)))
    if distance < k:
        raise ValueError(
            f"dot spacing m={spacing} projector px puts dots {distance:.1f} camera px apart, less than the "
            f"footprint size K={k}: neighbouring footprints would overlap; capture with m >= "
            f"{int(np.ceil(k * np.sqrt(np.percentile(dets, 95))))} or use a smaller K"
        )
    return distance


def measured_light(hf_frames: np.ndarray, black: np.ndarray | float | None = None) -> np.ndarray:
    """Light received at each pixel ``(H, W, C)`` from the HF PSP frames ``(6, H, W, C)``: direct +
    global = ``2A`` of the half-on fringes (``A`` their mean), ambient (``black``) removed."""
    return 2.0 * np.asarray(hf_frames).mean(axis=0) - (0.0 if black is None else black)


def hf_input_image(hf_frames: np.ndarray) -> np.ndarray:
    """The six high-frequency frames ``(2N, H, W, C)`` as one ``(H, W, 2N * C)`` input image."""
    n, h, w, c = hf_frames.shape
    return np.ascontiguousarray(np.transpose(hf_frames, (1, 2, 0, 3)).reshape(h, w, n * c))


def extract_view(
    *,
    correspondence: np.ndarray,
    valid: np.ndarray,
    hf_frames: np.ndarray,
    dot_frames: np.ndarray,
    dot_shifts: np.ndarray,
    spacing: int,
    k: int,
    black: np.ndarray | None = None,
    jacobian_det: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Input and target tiles of every valid pixel of one view whose dot was captured.

    Args:
      correspondence: ``(H, W, 2)``; valid: ``(H, W)`` bool (decoded validity and object mask).
      hf_frames: ``(2N, H, W, C)`` the high-frequency PSP frames.
      dot_frames: ``(D, H, W, C)``; dot_shifts: ``(D, 2)`` their ``(s_y, s_x)``.
      black: ``(H, W, C)`` black frame subtracted from the dot frames (ambient), or None.
      jacobian_det: ``(H, W)``; default :func:`local_jacobian_det` of the correspondence.

    Returns a dict of ``inputs (N, K, K, 2N*C)``, ``targets (N, K, K, C)`` (unscaled camera units per
    unit projector light), ``coords (N, 2)`` ``[y, x]``, ``jacobian (N,)``, ``light (N, C)`` (2A - black,
    the light measured at the pixel in the HF frames: the footprint energy of a locally uniform
    material), and the whole view's ``input_image (H, W, 2N*C)`` and ``light_image (H, W, C)`` those
    are cut from.
    """
    if jacobian_det is None:
        jacobian_det = local_jacobian_det(correspondence, valid)
    check_spacing(spacing, k, np.where(valid, jacobian_det, np.nan))
    owner = dot_shift_of(correspondence, spacing=spacing)
    frame_of = {(int(s[0]), int(s[1])): i for i, s in enumerate(dot_shifts)}
    inputs_img = hf_input_image(hf_frames)
    light_img = measured_light(hf_frames, black)
    coords, targets, jac = [], [], []
    for shift, d in frame_of.items():
        sel = valid & (owner[..., 0] == shift[0]) & (owner[..., 1] == shift[1]) & np.isfinite(jacobian_det)
        yx = np.argwhere(sel)
        if len(yx) == 0:
            continue
        frame = dot_frames[d] if black is None else dot_frames[d] - black
        tiles = crop_tiles(frame, yx, k) * jacobian_det[yx[:, 0], yx[:, 1], None, None, None]
        coords.append(yx)
        targets.append(tiles.astype(np.float32))
        jac.append(jacobian_det[yx[:, 0], yx[:, 1]])
    if not coords:
        c = hf_frames.shape[-1]
        return {
            "inputs": np.zeros((0, k, k, inputs_img.shape[-1]), np.float32),
            "targets": np.zeros((0, k, k, c), np.float32),
            "coords": np.zeros((0, 2), np.int64),
            "jacobian": np.zeros((0,), np.float32),
            "light": np.zeros((0, c), np.float32),
            "input_image": inputs_img,
            "light_image": light_img,
        }
    coords = np.concatenate(coords)
    order = np.lexsort((coords[:, 1], coords[:, 0]))  # raster order: deterministic
    coords = coords[order]
    return {
        "inputs": crop_tiles(inputs_img, coords, k).astype(np.float32),
        "targets": np.concatenate(targets)[order],
        "coords": coords,
        "jacobian": np.concatenate(jac)[order].astype(np.float32),
        "light": light_img[coords[:, 0], coords[:, 1]].astype(np.float32),
        "input_image": inputs_img,
        "light_image": light_img,
    }


def target_scale(targets: np.ndarray, *, quantile: float = 0.99) -> float:
    """The global scale that puts targets near [0, 1]: 1 / the ``quantile`` of per-tile peaks.

    Stored targets are ``scale * camera units``; a prediction ``/ scale`` is camera irradiance
    per unit projector light again.
    """
    peaks = targets.reshape(len(targets), -1).max(axis=1)
    q = float(np.quantile(peaks, quantile)) if len(peaks) else 1.0
    return 1.0 / q if q > 0 else 1.0
