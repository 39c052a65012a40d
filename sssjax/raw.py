"""Raw Bayer pre-processing: black/white levels, per-plane median, demosaicing, HDR merge.

The paper's pre-processing (Method, steps i-ii) median-filters each Bayer plane of a raw
capture (R, G1, G2, B) and then demosaics it. This module implements those steps as pure,
jittable JAX functions on single-channel mosaics `(H, W)`:

- `normalize_levels`: `(x - black) / (white - black)`, per Bayer plane.
- `median_filter_planes`: a median over each Bayer plane separately, with the edge rule of
  `scipy.ndimage.median_filter` (mode ``'reflect'``), as a pruned sorting network.
- `demosaic`: bilinear (Losson et al. 2010), Malvar, He & Cutler 2004 (gradient-corrected
  linear), and Menon, Andriani & Calvagno 2007 (DDFAPD, with its refining step), written to
  agree with colour-demosaicing's `demosaicing_CFA_Bayer_*` functions.
- `demosaic_constant_hue`: the colour ratios interpolated instead of the colours (Cok 1987),
  seeded by one of the methods above; for the light frames of an object's rim.
- `merge_exposures`: a weighted merge of an exposure bracket (Debevec & Malik 1997 hat weight).

Conventions. The canonical plane order is ``[R, G1, G2, B]`` where G1 is the green on the
red pixels' rows. A CFA name lists the colours of the top-left 2x2 block in row-major order
("RGGB": R at (0, 0), G at (0, 1) and (1, 0), B at (1, 1)), as in colour-demosaicing.
Mosaics have even height and width. `cfa`, `method` and sizes are static (Python) arguments.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

CFA_LAYOUTS = ("RGGB", "BGGR", "GRBG", "GBRG")
DEMOSAIC_METHODS = ("bilinear", "malvar2004", "menon2007")

_Taps = dict[tuple[int, int], float]


# ---------------------------------------------------------------------------------------
# Validation helpers.


def check_cfa(cfa: str) -> str:
    """Return the Bayer layout name `cfa` upper-cased, or raise a ValueError.

    Args:
      cfa: one of `CFA_LAYOUTS` in any letter case.

    Returns:
      The upper-case layout name, e.g. ``"RGGB"``.
    """
    if not isinstance(cfa, str) or cfa.upper() not in CFA_LAYOUTS:
        raise ValueError(f"cfa must be one of {CFA_LAYOUTS}, got {cfa!r}")
    return cfa.upper()


def _check_method(method: str) -> str:
    if method not in DEMOSAIC_METHODS:
        raise ValueError(f"method must be one of {DEMOSAIC_METHODS}, got {method!r}")
    return method


def _check_mosaic_shape(shape: tuple[int, ...], name: str, *, min_size: int = 2) -> None:
    if len(shape) != 2 or shape[0] % 2 or shape[1] % 2 or min(shape) < min_size:
        raise ValueError(
            f"{name} must be a 2-D Bayer mosaic (H, W) with even H, W >= {min_size}, got shape {tuple(shape)}"
        )


def _concrete(x: object) -> np.ndarray | None:
    """`x` as a NumPy array, or None when it is traced (checks then happen at run time)."""
    try:
        return np.asarray(x, dtype=np.float64)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _site_of_plane(cfa: str) -> tuple[int, int, int, int]:
    """Row-major 2x2 site index (2 * dy + dx) of each canonical plane [R, G1, G2, B]."""
    r, b = cfa.index("R"), cfa.index("B")
    greens = [i for i in range(4) if cfa[i] == "G"]
    g1 = next(i for i in greens if i // 2 == r // 2)  # the green sharing the red row
    g2 = next(i for i in greens if i != g1)
    return (r, g1, g2, b)


def _plane_of_site(cfa: str) -> tuple[int, int, int, int]:
    site = _site_of_plane(cfa)
    return tuple(site.index(s) for s in range(4))  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------
# Bayer plane bookkeeping.


def split_bayer(mosaic: jax.Array, *, cfa: str) -> jax.Array:
    """Split a Bayer mosaic into its four colour planes.

    Args:
      mosaic: `(H, W)` raw mosaic, H and W even.
      cfa: Bayer layout, one of `CFA_LAYOUTS`.

    Returns:
      `(H // 2, W // 2, 4)` planes in canonical order [R, G1, G2, B] (G1 on the red rows),
      same dtype as `mosaic`.
    """
    cfa = check_cfa(cfa)
    mosaic = jnp.asarray(mosaic)
    _check_mosaic_shape(mosaic.shape, "mosaic")
    h, w = mosaic.shape[0] // 2, mosaic.shape[1] // 2
    sites = mosaic.reshape(h, 2, w, 2).transpose(0, 2, 1, 3).reshape(h, w, 4)
    return sites[..., np.array(_site_of_plane(cfa))]


def merge_bayer(planes: jax.Array, *, cfa: str) -> jax.Array:
    """Interleave four colour planes back into a Bayer mosaic; inverse of `split_bayer`.

    Args:
      planes: `(h, w, 4)` planes in canonical order [R, G1, G2, B].
      cfa: Bayer layout, one of `CFA_LAYOUTS`.

    Returns:
      `(2 h, 2 w)` mosaic, same dtype as `planes`.
    """
    cfa = check_cfa(cfa)
    planes = jnp.asarray(planes)
    if planes.ndim != 3 or planes.shape[-1] != 4:
        raise ValueError(f"planes must have shape (h, w, 4), got shape {tuple(planes.shape)}")
    h, w = planes.shape[:2]
    sites = planes[..., np.array(_plane_of_site(cfa))]
    return sites.reshape(h, w, 2, 2).transpose(0, 2, 1, 3).reshape(2 * h, 2 * w)


def cfa_masks(shape: Sequence[int], *, cfa: str) -> jax.Array:
    """Boolean colour masks of a Bayer sensor, like colour-demosaicing's `masks_CFA_Bayer`.

    Args:
      shape: `(H, W)` of the mosaic (any positive sizes, odd allowed).
      cfa: Bayer layout, one of `CFA_LAYOUTS`.

    Returns:
      `(H, W, 3)` bool; `[..., c]` is True where the sensor samples colour c of (R, G, B).
    """
    cfa = check_cfa(cfa)
    shape = tuple(int(s) for s in shape)
    if len(shape) != 2 or min(shape) < 1:
        raise ValueError(f"shape must be (H, W) with positive sizes, got {shape}")
    y = lax.broadcasted_iota(jnp.int32, shape, 0) & 1
    x = lax.broadcasted_iota(jnp.int32, shape, 1) & 1
    site = 2 * y + x
    return jnp.stack(
        [functools.reduce(jnp.logical_or, [site == i for i in range(4) if cfa[i] == c]) for c in "RGB"],
        axis=-1,
    )


# ---------------------------------------------------------------------------------------
# Levels.


def normalize_levels(
    mosaic: jax.Array,
    *,
    cfa: str,
    black_level: float | Sequence[float] | jax.Array,
    white_level: float | Sequence[float] | jax.Array,
) -> jax.Array:
    """Map raw sensor values to [0, 1] of the sensor's range: `(x - black) / (white - black)`.

    Nothing is clipped: read noise below the black level stays negative so that dark
    pixels remain zero-mean (clipping would bias every later average, e.g. the PSP
    phase sums and the HDR merge), and values above `white_level` stay above 1 so that
    saturation can still be detected downstream.

    Args:
      mosaic: `(H, W)` raw mosaic (any real dtype), H and W even.
      cfa: Bayer layout, one of `CFA_LAYOUTS`.
      black_level: scalar, or length-4 per plane in canonical order [R, G1, G2, B].
      white_level: scalar, or length-4 per plane in the same order.

    Returns:
      `(H, W)` float32.
    """
    cfa = check_cfa(cfa)
    mosaic = jnp.asarray(mosaic)
    _check_mosaic_shape(mosaic.shape, "mosaic")
    levels = []
    for name, value in (("black_level", black_level), ("white_level", white_level)):
        shape = np.shape(value)
        if shape not in ((), (1,), (4,)):
            raise ValueError(f"{name} must be a scalar or a length-4 sequence [R, G1, G2, B], got shape {shape}")
        levels.append(jnp.broadcast_to(jnp.asarray(value, jnp.float32).reshape(-1), (4,)))
    black_c, white_c = _concrete(black_level), _concrete(white_level)
    if black_c is not None and white_c is not None and np.any(black_c.reshape(-1) >= white_c.reshape(-1)):
        raise ValueError(
            f"black_level must be below white_level for every plane, got black_level={black_level!r}, "
            f"white_level={white_level!r}"
        )
    return _normalized(mosaic, levels[0], levels[1], order=tuple(_plane_of_site(cfa)))


@functools.partial(jax.jit, static_argnames=("order",))
def _normalized(mosaic: jax.Array, black4: jax.Array, white4: jax.Array, *, order: tuple[int, ...]) -> jax.Array:
    """:func:`normalize_levels`' arithmetic: ``(mosaic - black) / (white - black)`` with the
    levels ``(4,)`` of each 2x2 site's plane (``order``, row-major). One program, not an eager
    op per step."""
    idx = np.array(order)
    black = black4[idx].reshape(1, 2, 1, 2)
    scale = 1.0 / (white4[idx] - black4[idx]).reshape(1, 2, 1, 2)
    h, w = mosaic.shape[0] // 2, mosaic.shape[1] // 2
    x = mosaic.astype(jnp.float32).reshape(h, 2, w, 2)
    return ((x - black) * scale).reshape(mosaic.shape)


# ---------------------------------------------------------------------------------------
# Median per Bayer plane.


@functools.lru_cache(maxsize=None)
def _median_network(n: int) -> tuple[tuple[int, int], ...]:
    """Comparators (i, j), i < j, of Batcher's odd-even merge sort of n values, pruned to
    the ones that the middle output depends on (24 for n = 9, 113 for n = 25)."""
    size = 1 << (n - 1).bit_length()
    pairs = []
    p = 1
    while p < size:
        k = p
        while k >= 1:
            for j in range(k % p, size - k, 2 * k):
                for i in range(min(k, size - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    # Wires >= n would hold +inf; comparators touching them never move a real value.
    pairs = [(i, j) for i, j in pairs if j < n]
    needed, kept = {n // 2}, []
    for i, j in reversed(pairs):
        if i in needed or j in needed:
            kept.append((i, j))
            needed |= {i, j}
    return tuple(reversed(kept))


def _median_of(values: list[jax.Array]) -> jax.Array:
    """Elementwise median of an odd number of same-shape arrays via a sorting network
    (min/max only, so it fuses into one loop and returns one of the inputs exactly)."""
    wires = list(values)
    for i, j in _median_network(len(wires)):
        wires[i], wires[j] = jnp.minimum(wires[i], wires[j]), jnp.maximum(wires[i], wires[j])
    return wires[len(wires) // 2]


def _pad_planes_symmetric(mosaic: jax.Array, r: int) -> jax.Array:
    """Pad every Bayer plane by r samples with half-sample symmetry (scipy 'reflect'),
    keeping the result a valid mosaic: `(H, W) -> (H + 4 r, W + 4 r)`."""
    hh, ww = mosaic.shape
    x = jnp.pad(mosaic.reshape(hh // 2, 2, ww), ((r, r), (0, 0), (0, 0)), mode="symmetric")
    x = x.reshape(hh + 4 * r, ww // 2, 2)
    x = jnp.pad(x, ((0, 0), (r, r), (0, 0)), mode="symmetric")
    return x.reshape(hh + 4 * r, ww + 4 * r)


def median_filter_planes(mosaic: jax.Array, *, cfa: str, size: int = 3) -> jax.Array:
    """Median filter each Bayer plane (R, G1, G2, B) separately (paper, Method step i).

    Equals `scipy.ndimage.median_filter(plane, size)` (mode 'reflect') on every plane of
    `split_bayer(mosaic)`. The `size x size` neighbourhood of a plane is a
    `(2 size - 1)`-pixel stride-2 window of the mosaic, so the filter runs on the mosaic
    directly: the median of `size**2` shifted views through a pruned sorting network.

    Args:
      mosaic: `(H, W)` mosaic, H and W even; any real dtype (kept: the median is one of
        the inputs, so integer raw data stays integer).
      cfa: Bayer layout, one of `CFA_LAYOUTS` (every layout has the same 2x2 planes, so
        it only documents the input).
      size: odd window size in plane pixels (3 or 5 in the paper); 1 returns the input.

    Returns:
      `(H, W)`, dtype of `mosaic`.
    """
    check_cfa(cfa)
    mosaic = jnp.asarray(mosaic)
    _check_mosaic_shape(mosaic.shape, "mosaic")
    if not isinstance(size, (int, np.integer)) or size < 1 or size % 2 == 0:
        raise ValueError(f"size must be an odd positive integer (3 or 5), got {size!r}")
    return _median_planes_impl(mosaic, int(size))


@functools.partial(jax.jit, static_argnames=("size",))
def _median_planes_impl(mosaic: jax.Array, size: int) -> jax.Array:
    if size == 1:
        return mosaic
    r = size // 2
    hh, ww = mosaic.shape
    padded = _pad_planes_symmetric(mosaic, r)
    views = [lax.slice(padded, (2 * i, 2 * j), (2 * i + hh, 2 * j + ww)) for i in range(size) for j in range(size)]
    return _median_of(views)


# ---------------------------------------------------------------------------------------
# Demosaicing kernels, as {(dy, dx): weight} taps. All are symmetric, so convolution and
# correlation agree. Weights are colour-demosaicing's (bilinear.py, malvar2004.py).

_IDENTITY: _Taps = {(0, 0): 1.0}
_BIL_CROSS: _Taps = {(-1, 0): 0.25, (1, 0): 0.25, (0, -1): 0.25, (0, 1): 0.25}
_BIL_DIAG: _Taps = {(-1, -1): 0.25, (-1, 1): 0.25, (1, -1): 0.25, (1, 1): 0.25}
_BIL_ROW: _Taps = {(0, -1): 0.5, (0, 1): 0.5}
_BIL_COL: _Taps = {(-1, 0): 0.5, (1, 0): 0.5}


def _transpose_taps(taps: _Taps) -> _Taps:
    return {(dx, dy): v for (dy, dx), v in taps.items()}


def _from_kernel(kernel: list[list[float]], scale: float) -> _Taps:
    k = np.asarray(kernel, np.float64) / scale
    c = k.shape[0] // 2
    return {(i - c, j - c): float(k[i, j]) for i in range(k.shape[0]) for j in range(k.shape[1]) if k[i, j]}


# Malvar et al. 2004, Fig. 2: green at red/blue sites; red/blue at a green site whose row
# holds that colour ("ROW") or whose column does ("COL"); red at blue sites and vice versa.
_MALVAR_G = _from_kernel([[0, 0, -1, 0, 0], [0, 0, 2, 0, 0], [-1, 2, 4, 2, -1], [0, 0, 2, 0, 0], [0, 0, -1, 0, 0]], 8)
_MALVAR_ROW = _from_kernel(
    [[0, 0, 0.5, 0, 0], [0, -1, 0, -1, 0], [-1, 4, 5, 4, -1], [0, -1, 0, -1, 0], [0, 0, 0.5, 0, 0]], 8
)
_MALVAR_COL = _transpose_taps(_MALVAR_ROW)
_MALVAR_DIAG = _from_kernel(
    [[0, 0, -1.5, 0, 0], [0, 2, 0, 2, 0], [-1.5, 0, 6, 0, -1.5], [0, 2, 0, 2, 0], [0, 0, -1.5, 0, 0]], 8
)

_LINEAR_KERNELS = {
    "bilinear": dict(cross=_BIL_CROSS, diag=_BIL_DIAG, row=_BIL_ROW, col=_BIL_COL),
    "malvar2004": dict(cross=_MALVAR_G, diag=_MALVAR_DIAG, row=_MALVAR_ROW, col=_MALVAR_COL),
}


def _tap_sum(tap: Callable[[int, int], jax.Array], taps: _Taps) -> jax.Array:
    """`sum_k w_k tap(dy_k, dx_k)` in the taps' order."""
    acc = None
    for (dy, dx), weight in taps.items():
        term = tap(dy, dx) if weight == 1.0 else weight * tap(dy, dx)
        acc = term if acc is None else acc + term
    return acc


_Phase = tuple[int, int]
_PHASES: tuple[_Phase, ...] = ((0, 0), (0, 1), (1, 0), (1, 1))


class _Phased(NamedTuple):
    """A full-resolution image held as its four CFA phases on an extended grid.

    `planes[(py, px)]` holds pixels `(2 i + py, 2 j + px)` for plane indices
    `i in [-margin, h + margin)`, so each plane is `(h + 2 margin, w + 2 margin)`.
    Working per phase makes every CFA-site test static (each phase evaluates only its own
    formula, with no masks), and Menon's stages are evaluated on margins that shrink by
    one plane pixel per filter instead of re-padding each intermediate: re-padding (as
    colour-demosaicing does in each filter's mirror mode) put a concatenation per pad in
    XLA's graph, and XLA recompiled the previous stage into each pad's pieces (seconds
    of compile time, several times the run time). Evaluating on a mirrored margin equals
    re-padding each stage because whole-sample mirroring commutes with the pointwise
    maps, the symmetric filters and the CFA layout. (Menon's one-sided gradient and its
    zero-padded sum do not commute with mirroring; they are evaluated on the image only
    and their result, the direction map, is mirrored once.)
    """

    planes: dict[_Phase, jax.Array]
    margin: int

    @classmethod
    def mirrored(cls, image: jax.Array, margin: int) -> _Phased:
        """Phases of `image` (H, W even) mirror-padded (scipy 'mirror') by `margin` planes."""
        padded = jnp.pad(image, 2 * margin, mode="reflect")
        return cls({(py, px): padded[py::2, px::2] for py, px in _PHASES}, margin)

    def at(self, phase: _Phase, dy: int, dx: int, margin: int) -> jax.Array:
        """The image at full-resolution offset (dy, dx) from each `phase` site, over the
        plane grid of `margin`."""
        qy, qx = phase[0] + dy, phase[1] + dx
        plane = self.planes[(qy & 1, qx & 1)]
        h, w = plane.shape[0] - 2 * self.margin, plane.shape[1] - 2 * self.margin
        y0, x0 = self.margin - margin + (qy >> 1), self.margin - margin + (qx >> 1)
        return lax.slice(plane, (y0, x0), (y0 + h + 2 * margin, x0 + w + 2 * margin))

    def conv(self, phase: _Phase, kernel: Sequence[float], axis: int, margin: int) -> jax.Array:
        """`scipy.ndimage.convolve1d(image, kernel, axis)` at the `phase` sites, for
        symmetric kernels, summed in scipy's order for those,
        `w[c] x[i] + sum_{d=c..1} w[c-d] (x[i-d] + x[i+d])`, so float64 results agree
        bit for bit: Menon's direction test compares nearly tied sums."""
        c = len(kernel) // 2

        def tap(d: int) -> jax.Array:
            return self.at(phase, 0, d, margin) if axis == 1 else self.at(phase, d, 0, margin)

        acc = kernel[c] * tap(0) if kernel[c] else None
        for d in range(c, 0, -1):
            if kernel[c - d]:
                term = (tap(-d) + tap(d)) * kernel[c - d]
                acc = term if acc is None else acc + term
        return acc

    def h(self, phase: _Phase, kernel: Sequence[float], margin: int) -> jax.Array:
        return self.conv(phase, kernel, 1, margin)

    def v(self, phase: _Phase, kernel: Sequence[float], margin: int) -> jax.Array:
        return self.conv(phase, kernel, 0, margin)

    def crop(self, phase: _Phase, margin: int) -> jax.Array:
        return self.at(phase, 0, 0, margin)


def _interleave(planes: dict[_Phase, jax.Array]) -> jax.Array:
    """Phase planes `(h, w, ...)` back to the full-resolution image `(2 h, 2 w, ...)`."""
    rows = [jnp.stack([planes[(py, 0)], planes[(py, 1)]], axis=2) for py in (0, 1)]
    stacked = jnp.stack(rows, axis=1)  # (h, 2, w, 2, ...)
    h, w = stacked.shape[0], stacked.shape[2]
    return stacked.reshape((2 * h, 2 * w) + stacked.shape[4:])


def _demosaic_linear(mosaic: jax.Array, cfa: str, kernels: dict[str, _Taps]) -> jax.Array:
    """Bilinear / Malvar demosaicing, one phase of the 2x2 CFA at a time.

    Each site only needs the kernels for its two missing colours, read as views of the
    padded mosaic's phase planes; computing per phase halves the arithmetic of
    convolving everywhere and selecting. Padding is whole-sample mirror (scipy 'mirror'),
    which continues the CFA pattern past the edge, so edge pixels are interpolated from
    samples of the right colour. (colour-demosaicing convolves with scipy's default
    'reflect', which shifts the CFA phase in the padding: its bilinear red at an RGGB
    corner comes out 2.25x too bright. The two agree away from a 2-pixel border.)
    """
    x = _Phased.mirrored(mosaic, 1)
    out = {}
    for p in _PHASES:
        here = cfa[2 * p[0] + p[1]]
        if here == "G":
            same_row = cfa[2 * p[0] + 1 - p[1]]
            rgb = {"G": _IDENTITY, same_row: kernels["row"], ("B" if same_row == "R" else "R"): kernels["col"]}
        else:
            rgb = {here: _IDENTITY, "G": kernels["cross"], ("B" if here == "R" else "R"): kernels["diag"]}
        out[p] = jnp.stack([_tap_sum(lambda dy, dx, p=p: x.at(p, dy, dx, 0), rgb[c]) for c in "RGB"], axis=-1)
    return _interleave(out)


def _convolution_taps(kernel: list[list[float]]) -> _Taps:
    """Offsets of `scipy.ndimage.convolve(x, kernel)` (the kernel is flipped), in the
    order scipy accumulates them (row-major over the flipped kernel)."""
    k = np.asarray(kernel, np.float64)[::-1, ::-1]
    c = k.shape[0] // 2
    return {(i - c, j - c): float(k[i, j]) for i in range(k.shape[0]) for j in range(k.shape[1]) if k[i, j]}


# Menon et al. 2007's decision sums colour-difference gradients over a one-sided 5x5
# neighbourhood (colour-demosaicing's kernel `k`, convolved).
_MENON_K = [[0, 0, 1, 0, 1], [0, 0, 0, 1, 0], [0, 0, 3, 0, 3], [0, 0, 0, 1, 0], [0, 0, 1, 0, 1]]
_MENON_DH = _convolution_taps(_MENON_K)
_MENON_DV = _convolution_taps(np.transpose(_MENON_K).tolist())
_MENON_H0 = (0.0, 0.5, 0.0, 0.5, 0.0)  # directional green filter h_0 + h_1
_MENON_H1 = (-0.25, 0.0, 0.5, 0.0, -0.25)
_AVG2 = (0.5, 0.0, 0.5)
_AVG3 = (1 / 3, 1 / 3, 1 / 3)


# Transcription: Menon, Andriani and Calvagno 2007, "Demosaicing With Directional Filtering and
# a posteriori Decision" (DDFAPD with its refining step).
def _demosaic_menon(cfa_img: jax.Array, cfa: str) -> jax.Array:
    """DDFAPD (Menon et al. 2007) with the refining step, value for value the algorithm of
    colour-demosaicing's `demosaicing_CFA_Bayer_Menon2007(..., refining_step=True)`.

    Computed per CFA phase on shrinking margins (see `_Phased`). Where
    colour-demosaicing updates a plane and then filters the updated plane, this filters
    the plane from before the update when the filter only reads sites that the update
    left alone (e.g. red at blue sites reads green sites only); float64 results are
    identical to colour-demosaicing's.
    """
    colour = {p: cfa[2 * p[0] + p[1]] for p in _PHASES}
    row_colour = {p: cfa[2 * p[0] + 1 - p[1]] for p in _PHASES}  # the other site in the row
    x = _Phased.mirrored(cfa_img, 5)
    zeros = {p: jnp.zeros_like(x.planes[p]) for p in _PHASES}

    # Directional green estimates and the a-posteriori horizontal/vertical decision.
    g_h, g_v, c_h, c_v = {}, {}, {}, {}
    for p in _PHASES:
        x4 = x.crop(p, 4)
        if colour[p] == "G":
            g_h[p] = g_v[p] = x4
            c_h[p] = c_v[p] = jnp.zeros_like(x4)
        else:
            g_h[p] = x.h(p, _MENON_H0, 4) + x.h(p, _MENON_H1, 4)
            g_v[p] = x.v(p, _MENON_H0, 4) + x.v(p, _MENON_H1, 4)
            c_h[p], c_v[p] = x4 - g_h[p], x4 - g_v[p]
    c_h, c_v = _Phased(c_h, 4), _Phased(c_v, 4)
    h, w = cfa_img.shape[0] // 2, cfa_img.shape[1] // 2
    iy = lax.broadcasted_iota(jnp.int32, (h + 2, w + 2), 0)
    ix = lax.broadcasted_iota(jnp.int32, (h + 2, w + 2), 1)
    inside = (iy >= 1) & (iy <= h) & (ix >= 1) & (ix <= w)  # colour-demosaicing zero-pads here
    d_h = _Phased({p: jnp.where(inside, jnp.abs(c_h.crop(p, 1) - c_h.at(p, 0, 2, 1)), 0.0) for p in _PHASES}, 1)
    d_v = _Phased({p: jnp.where(inside, jnp.abs(c_v.crop(p, 1) - c_v.at(p, 2, 0, 1)), 0.0) for p in _PHASES}, 1)
    horizontal = {
        p: _tap_sum(lambda dy, dx, p=p: d_v.at(p, dy, dx, 0), _MENON_DV)
        >= _tap_sum(lambda dy, dx, p=p: d_h.at(p, dy, dx, 0), _MENON_DH)
        for p in _PHASES
    }
    hor = _Phased.mirrored(_interleave(horizontal), 4)
    g = _Phased({p: jnp.where(hor.planes[p], g_h[p], g_v[p]) for p in _PHASES}, 4)

    # Red and blue by bilinear interpolation of colour differences.
    r0 = _Phased({p: x.planes[p] if colour[p] == "R" else zeros[p] for p in _PHASES}, 5)
    b0 = _Phased({p: x.planes[p] if colour[p] == "B" else zeros[p] for p in _PHASES}, 5)
    r, b = {}, {}
    for p in _PHASES:
        g3 = g.crop(p, 3)
        if colour[p] == "G" and row_colour[p] == "R":
            r[p] = g3 + r0.h(p, _AVG2, 3) - g.h(p, _AVG2, 3)
            b[p] = g3 + b0.v(p, _AVG2, 3) - g.v(p, _AVG2, 3)
        elif colour[p] == "G":
            r[p] = g3 + r0.v(p, _AVG2, 3) - g.v(p, _AVG2, 3)
            b[p] = g3 + b0.h(p, _AVG2, 3) - g.h(p, _AVG2, 3)
        else:
            r[p], b[p] = r0.crop(p, 3), b0.crop(p, 3)
    r, b = _Phased(r, 3), _Phased(b, 3)

    def pick(p: _Phase, margin: int, horizontal_value: jax.Array, vertical_value: jax.Array) -> jax.Array:
        return jnp.where(hor.crop(p, margin), horizontal_value, vertical_value)

    r2, b2 = {}, {}  # red at blue sites and blue at red sites read green sites only
    for p in _PHASES:
        r2[p], b2[p] = r.crop(p, 2), b.crop(p, 2)
        if colour[p] == "B":
            r2[p] = pick(p, 2, b2[p] + r.h(p, _AVG2, 2) - b.h(p, _AVG2, 2), b2[p] + r.v(p, _AVG2, 2) - b.v(p, _AVG2, 2))
        elif colour[p] == "R":
            b2[p] = pick(p, 2, r2[p] + b.h(p, _AVG2, 2) - r.h(p, _AVG2, 2), r2[p] + b.v(p, _AVG2, 2) - r.v(p, _AVG2, 2))

    # Refining step: smooth colour differences along the chosen direction.
    def along(p: _Phase, diff: _Phased, margin: int) -> jax.Array:
        return pick(p, margin, diff.h(p, _AVG3, margin), diff.v(p, _AVG3, margin))

    # Green at red (blue) sites reads red (blue) and green sites, which the last update
    # left alone, so the planes from before it serve.
    r_g = _Phased({p: r.planes[p] - g.crop(p, 3) for p in _PHASES}, 3)
    b_g = _Phased({p: b.planes[p] - g.crop(p, 3) for p in _PHASES}, 3)
    g2 = {}
    for p in _PHASES:
        if colour[p] == "R":
            g2[p] = r2[p] - along(p, r_g, 2)
        elif colour[p] == "B":
            g2[p] = b2[p] - along(p, b_g, 2)
        else:
            g2[p] = g.crop(p, 2)
    r_g = _Phased({p: r2[p] - g2[p] for p in _PHASES}, 2)
    b_g = _Phased({p: b2[p] - g2[p] for p in _PHASES}, 2)
    r3, b3 = {}, {}
    for p in _PHASES:
        g1 = g2[p][1:-1, 1:-1]
        if colour[p] == "G" and row_colour[p] == "R":  # blue column
            r3[p], b3[p] = g1 + r_g.h(p, _AVG2, 1), g1 + b_g.v(p, _AVG2, 1)
        elif colour[p] == "G":  # blue row, red column
            r3[p], b3[p] = g1 + r_g.v(p, _AVG2, 1), g1 + b_g.h(p, _AVG2, 1)
        else:
            r3[p], b3[p] = r2[p][1:-1, 1:-1], b2[p][1:-1, 1:-1]
    r_b = _Phased({p: r3[p] - b3[p] for p in _PHASES}, 1)
    out = {}
    for p in _PHASES:
        rr, bb = r3[p][1:-1, 1:-1], b3[p][1:-1, 1:-1]
        if colour[p] == "B":
            rr = bb + along(p, r_b, 0)
        elif colour[p] == "R":
            bb = rr - along(p, r_b, 0)
        out[p] = jnp.stack([rr, g2[p][2:-2, 2:-2], bb], axis=-1)
    return _interleave(out)


def demosaic(mosaic: jax.Array, *, cfa: str, method: str = "bilinear") -> jax.Array:
    """Demosaic a Bayer mosaic to linear RGB (paper, Method step ii).

    Methods (colour-demosaicing's algorithms; outputs are not clipped):
      - ``"bilinear"``: bilinear interpolation (Losson, Macaire & Yang 2010).
      - ``"malvar2004"``: gradient-corrected linear interpolation (Malvar, He & Cutler,
        ICASSP 2004), 5x5 kernels.
      - ``"menon2007"``: directional filtering with a posteriori decision, DDFAPD
        (Menon, Andriani & Calvagno, IEEE TIP 2007), with the refining step.

    Bilinear and Malvar equal colour-demosaicing's away from a 2-pixel border; at the
    border this pads with whole-sample mirroring, which keeps the CFA phase (see
    `_demosaic_linear`), so a flat colour field is reproduced up to the edge. Menon uses
    colour-demosaicing's boundary modes exactly (it already mirrors); float32 rounding
    can flip its horizontal/vertical choice where both gradients tie closely.

    Args:
      mosaic: `(H, W)` mosaic, H and W even and >= 4; integers and float16 are cast to
        float32, float64 (with `jax_enable_x64`) is kept. The methods are linear or
        scale-equivariant, so any consistent scale works.
      cfa: Bayer layout, one of `CFA_LAYOUTS` (static).
      method: one of `DEMOSAIC_METHODS` (static).

    Returns:
      `(H, W, 3)` RGB (float32, or float64 for float64 input); sampled values pass
      through unchanged.
    """
    cfa = check_cfa(cfa)
    method = _check_method(method)
    mosaic = jnp.asarray(mosaic)
    _check_mosaic_shape(mosaic.shape, "mosaic", min_size=4)
    # float64 stays float64 (with jax_enable_x64) so results can be compared exactly.
    dtype = jnp.promote_types(mosaic.dtype, jnp.float32) if jnp.issubdtype(mosaic.dtype, jnp.floating) else jnp.float32
    return _demosaic_impl(mosaic.astype(dtype), cfa=cfa, method=method)


@functools.partial(jax.jit, static_argnames=("cfa", "method"))
def _demosaic_impl(mosaic: jax.Array, *, cfa: str, method: str) -> jax.Array:
    if method == "menon2007":
        return _demosaic_menon(mosaic, cfa)
    return _demosaic_linear(mosaic, cfa, _LINEAR_KERNELS[method])


# ---------------------------------------------------------------------------------------
# Constant-hue demosaicing of the light frames (docs/fidelity.md, "The light frames' demosaic").

HUE_DEMOSAIC_METHODS = ("constant_hue",)
_TENT = ((1.0, 2.0, 1.0), (2.0, 4.0, 2.0), (1.0, 2.0, 1.0))


def _tent_sum(x: jax.Array) -> jax.Array:
    """``scipy.ndimage.convolve(x, tent, mode="mirror")`` of ``(H, W)``: the 3x3 bilinear tent."""
    p = jnp.pad(x, 1, mode="reflect")  # whole-sample mirror: keeps the CFA phase
    h, w = x.shape
    return sum(_TENT[i][j] * p[i : i + h, j : j + w] for i in range(3) for j in range(3))


def _ratio_fill(mosaic: jax.Array, site: jax.Array, guide: jax.Array, seed: jax.Array, floor: jax.Array) -> jax.Array:
    """One channel: its samples at ``site``, elsewhere ``guide`` times the bilinear interpolation
    of ``sample / guide`` from the sites where the guide exceeds ``floor`` (``seed`` where none
    does, or where the guide itself is below it)."""
    ok = site & (guide > floor)
    ratio = jnp.where(ok, mosaic / jnp.where(ok, guide, 1.0), 0.0)
    den = _tent_sum(ok.astype(mosaic.dtype))
    filled = guide * _tent_sum(ratio) / jnp.maximum(den, 1e-12)
    return jnp.where(site, mosaic, jnp.where((den > 0) & (guide > floor), filled, seed))


def demosaic_constant_hue(mosaic: jax.Array, *, cfa: str, seed: str = "malvar2004", floor: float = 0.01) -> jax.Array:
    """Demosaic by constant hue: the colour ratios R/G and B/G, not the colours, are interpolated
    (Cok's smooth-hue transition, 1987), iterated once for green.

    A linear demosaic assumes the colour differences are smooth. On a steep intensity ramp, such
    as an object's rim under flat light where a pixel covers the object only in part, the
    differences ramp too while the ratios stay nearly constant (the ramp scales every channel).
    Steps, each keeping the measured samples:

    1. ``seed`` = :func:`demosaic` with ``seed``; R and B = its G times the bilinear interpolation
       of R/G and B/G from their own sites;
    2. G at the R/B sites = L times the bilinear interpolation of G/L from the G sites, with
       L = (R + B) / 2 of step 1;
    3. R and B again as in step 1, with the G of step 2.

    It is not better everywhere: on a hard edge onto a black background, and on fully modulated
    fringes, the seed's green makes the ratios wrong (docs/fidelity.md, "The light frames'
    demosaic").

    Args:
      mosaic: ``(H, W)`` mosaic, black subtracted (H, W even, >= 4); computed in float32.
      cfa: Bayer layout (static); seed: a method of `DEMOSAIC_METHODS` (static).
      floor: a ratio is taken only where its guide exceeds ``floor`` (>= 0) times the mosaic's
        99th percentile; elsewhere (dark or noisy pixels, whose ratios are noise) the seed's
        value is kept.

    Returns ``(H, W, 3)`` float32; the measured samples pass through unchanged.
    """
    cfa = check_cfa(cfa)
    if seed not in DEMOSAIC_METHODS:
        raise ValueError(f"seed must be one of {DEMOSAIC_METHODS}, got {seed!r}")
    if not np.isfinite(floor) or floor < 0:
        raise ValueError(f"floor must be a finite number >= 0, got {floor!r}")
    mosaic = jnp.asarray(mosaic, jnp.float32)
    _check_mosaic_shape(mosaic.shape, "mosaic", min_size=4)
    return _constant_hue_impl(mosaic, jnp.float32(floor), cfa=cfa, seed=seed)


@functools.partial(jax.jit, static_argnames=("cfa", "seed"))
def _constant_hue_impl(mosaic: jax.Array, floor: jax.Array, *, cfa: str, seed: str) -> jax.Array:
    base = demosaic(mosaic, cfa=cfa, method=seed)
    sites = cfa_masks(mosaic.shape, cfa=cfa)
    lo = floor * jnp.maximum(jnp.quantile(mosaic, 0.99), 1e-12)
    green = base[..., 1]

    def red_blue(g):
        return [_ratio_fill(mosaic, sites[..., c], g, base[..., c], lo) for c in (0, 2)]

    r, b = red_blue(green)
    green = _ratio_fill(mosaic, sites[..., 1], 0.5 * (r + b), green, lo)
    r, b = red_blue(green)
    return jnp.stack([r, green, b], axis=-1)


# ---------------------------------------------------------------------------------------
# HDR merge and the full pre-processing chain.


def merge_exposures(frames: jax.Array, exposures: jax.Array, *, saturation: float = 0.95) -> jax.Array:
    """Merge an exposure bracket into one radiance image: a weighted average of `z_i / t_i`.

    Each sample `z_i / t_i` is weighted by Debevec & Malik 1997's hat `w(z) = 1 - |2 z - 1|`
    (floored at 1e-3 so that dark pixels still average every sample; 0 for saturated
    samples, `z >= saturation`) times `t_i**2`, the inverse variance of `z_i / t_i` under
    read noise, which dominates where the hat is small. This is Robertson, Borman &
    Stevenson 2003's estimate for a linear sensor:

        L = sum_i w(z_i) t_i z_i / sum_i w(z_i) t_i**2.

    (The hat alone lets the shortest, noisiest exposure count as much as the longest; on
    noisy brackets it was ten times worse than the best single frame.) A pixel saturated
    in every frame gets the shortest exposure's `z / t`, a lower bound. Works on raw
    mosaics and on RGB alike: the merge is per sample.

    Args:
      frames: `(E, H, W)` (or `(E, ...)`) normalised linear values, e.g. from
        `normalize_levels`, one frame per exposure.
      exposures: `(E,)` exposure times (any unit, > 0).
      saturation: value at and above which a sample counts as clipped, in (0, 1].

    Returns:
      `(H, W)` (i.e. `frames.shape[1:]`) float32 radiance, in frame units per unit time.
    """
    frames = jnp.asarray(frames, jnp.float32)
    exposures = jnp.asarray(exposures, jnp.float32)
    if frames.ndim < 1 or exposures.shape != frames.shape[:1]:
        raise ValueError(
            f"exposures must have shape (E,) matching frames (E, H, W), got exposures shape "
            f"{tuple(exposures.shape)} and frames shape {tuple(frames.shape)}"
        )
    t = _concrete(exposures)
    if t is not None and not np.all(t > 0):
        raise ValueError(f"exposures must all be > 0, got {t.tolist()}")
    if not 0.0 < float(saturation) <= 1.0:
        raise ValueError(f"saturation must lie in (0, 1], got {saturation!r}")
    t = exposures.reshape((-1,) + (1,) * (frames.ndim - 1))
    valid = frames < saturation
    hat = jnp.clip(1.0 - jnp.abs(2.0 * frames - 1.0), 1e-3, 1.0)
    weight = jnp.where(valid, hat, 0.0)
    total = (weight * t * t).sum(axis=0)
    merged = (weight * t * frames).sum(axis=0) / jnp.where(total > 0, total, 1.0)
    shortest = jnp.argmin(exposures)
    return jnp.where(total > 0, merged, frames[shortest] / exposures[shortest])


def preprocess_mosaic(
    mosaic: jax.Array,
    *,
    cfa: str,
    black_level: float | Sequence[float] | jax.Array,
    white_level: float | Sequence[float] | jax.Array,
    median_size: int = 3,
    method: str = "malvar2004",
) -> jax.Array:
    """Raw capture to linear RGB: levels, median per Bayer plane, demosaic (paper, Method i-ii).

    Args:
      mosaic: `(H, W)` raw mosaic, H and W even and >= 4.
      cfa: Bayer layout, one of `CFA_LAYOUTS` (static).
      black_level: scalar or `[R, G1, G2, B]` (see `normalize_levels`).
      white_level: scalar or `[R, G1, G2, B]`.
      median_size: odd median window per plane (static); 0 turns the median off.
      method: demosaicing method, one of `DEMOSAIC_METHODS` (static).

    Returns:
      `(H, W, 3)` float32 linear RGB, 1 = white level (not clipped).
    """
    cfa = check_cfa(cfa)
    method = _check_method(method)
    if median_size != 0 and (not isinstance(median_size, (int, np.integer)) or median_size < 1 or median_size % 2 == 0):
        raise ValueError(f"median_size must be 0 (off) or an odd positive integer (3 or 5), got {median_size!r}")
    mosaic = jnp.asarray(mosaic)
    _check_mosaic_shape(mosaic.shape, "mosaic", min_size=4)
    x = normalize_levels(mosaic, cfa=cfa, black_level=black_level, white_level=white_level)
    if median_size:
        x = median_filter_planes(x, cfa=cfa, size=int(median_size))
    return demosaic(x, cfa=cfa, method=method)
