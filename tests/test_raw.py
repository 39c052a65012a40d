"""Tests for sssjax.raw: Bayer bookkeeping, levels, per-plane median, demosaicing, HDR merge.

Peers: colour-demosaicing (demosaicing, masks, mosaicing), scipy.ndimage and OpenCV
(median filters), brute-force loops (levels). One crop size keeps XLA compiles few.
"""

from __future__ import annotations

import cv2
import colour_demosaicing as cd
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi
import skimage.data

from sssjax import raw

SIZE = 64  # every demosaic test uses (SIZE, SIZE) so each (cfa, method) compiles once
PEERS = {
    "bilinear": cd.demosaicing_CFA_Bayer_bilinear,
    "malvar2004": cd.demosaicing_CFA_Bayer_Malvar2004,
    "menon2007": cd.demosaicing_CFA_Bayer_Menon2007,
}


def _crop(image: np.ndarray, y: int, x: int) -> np.ndarray:
    return image[y : y + SIZE, x : x + SIZE].astype(np.float64) / 255.0


@pytest.fixture(scope="module")
def images() -> dict[str, np.ndarray]:
    """Textured natural crops (hair, fur, rims) as float64 RGB in [0, 1]."""
    return {
        "astronaut": _crop(skimage.data.astronaut(), 140, 180),
        "coffee": _crop(skimage.data.coffee(), 120, 200),
        "chelsea": _crop(skimage.data.chelsea(), 60, 140),
    }


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)))


# --- Bayer bookkeeping ------------------------------------------------------------------


@pytest.mark.parametrize("cfa", raw.CFA_LAYOUTS)
def test_split_merge_round_trip_and_plane_colours(cfa: str) -> None:
    """merge(split(m)) == m, split(merge(p)) == p, and the planes hold R, G1 (red row),
    G2, B as colour-demosaicing's masks place them."""
    rng = np.random.default_rng(0)
    mosaic = rng.random((6, 8)).astype(np.float32)
    planes = np.asarray(raw.split_bayer(mosaic, cfa=cfa))
    assert planes.shape == (3, 4, 4)
    np.testing.assert_array_equal(np.asarray(raw.merge_bayer(planes, cfa=cfa)), mosaic)
    other = rng.random((3, 4, 4)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(raw.split_bayer(raw.merge_bayer(other, cfa=cfa), cfa=cfa)), other)

    r_m, g_m, b_m = cd.masks_CFA_Bayer(mosaic.shape, cfa)
    np.testing.assert_array_equal(planes[..., 0], mosaic[r_m].reshape(3, 4))
    np.testing.assert_array_equal(planes[..., 3], mosaic[b_m].reshape(3, 4))
    red_rows = r_m.any(axis=1)
    g1_m = g_m & red_rows[:, None]
    g2_m = g_m & ~red_rows[:, None]
    np.testing.assert_array_equal(planes[..., 1], mosaic[g1_m].reshape(3, 4))
    np.testing.assert_array_equal(planes[..., 2], mosaic[g2_m].reshape(3, 4))


@pytest.mark.parametrize("cfa", raw.CFA_LAYOUTS)
@pytest.mark.parametrize("shape", [(4, 6), (5, 7)])
def test_cfa_masks_match_colour_demosaicing(cfa: str, shape: tuple[int, int]) -> None:
    """cfa_masks equals colour-demosaicing's masks_CFA_Bayer, odd shapes included."""
    ours = np.asarray(raw.cfa_masks(shape, cfa=cfa.lower()))
    assert ours.shape == shape + (3,) and ours.dtype == bool
    for c, peer in enumerate(cd.masks_CFA_Bayer(shape, cfa)):
        np.testing.assert_array_equal(ours[..., c], peer)


def test_check_cfa_normalises_case() -> None:
    """check_cfa upper-cases a valid name."""
    assert raw.check_cfa("gbrg") == "GBRG"


# --- Levels -----------------------------------------------------------------------------


@pytest.mark.parametrize("cfa", ["RGGB", "GBRG"])
def test_normalize_levels_matches_brute_force_loop(cfa: str) -> None:
    """Per-plane black levels [R, G1, G2, B] equal a pixel loop; values below black stay
    negative and above white stay > 1 (nothing is clipped)."""
    rng = np.random.default_rng(1)
    mosaic = rng.integers(0, 4200, size=(6, 8)).astype(np.uint16)
    mosaic[0, :2] = (10, 4200)  # below black, above white
    black, white = [60.0, 64.0, 68.0, 72.0], 4095.0
    planes_of = {"R": 0, "B": 3}
    expected = np.empty(mosaic.shape, np.float64)
    for y in range(6):
        for x in range(8):
            colour = cfa[2 * (y % 2) + x % 2]
            if colour == "G":
                red_row = cfa.index("R") // 2 == y % 2
                plane = 1 if red_row else 2
            else:
                plane = planes_of[colour]
            expected[y, x] = (mosaic[y, x] - black[plane]) / (white - black[plane])
    ours = np.asarray(raw.normalize_levels(mosaic, cfa=cfa, black_level=black, white_level=white))
    assert ours.dtype == np.float32
    np.testing.assert_allclose(ours, expected, rtol=1e-6, atol=1e-7)
    scalar = np.asarray(raw.normalize_levels(mosaic, cfa=cfa, black_level=64, white_level=white))
    np.testing.assert_allclose(scalar, (mosaic - 64.0) / (white - 64.0), rtol=1e-6, atol=1e-7)
    assert ours.min() < 0 and ours.max() > 1


def test_normalize_levels_jit_with_traced_levels_equals_eager() -> None:
    """Levels passed as traced arrays under jit give the eager result."""
    mosaic = np.random.default_rng(2).integers(0, 1024, size=(4, 4)).astype(np.uint16)
    black = jnp.array([10.0, 20.0, 30.0, 40.0])
    fn = jax.jit(lambda m, b: raw.normalize_levels(m, cfa="BGGR", black_level=b, white_level=1023.0))
    np.testing.assert_array_equal(
        np.asarray(fn(mosaic, black)),
        np.asarray(raw.normalize_levels(mosaic, cfa="BGGR", black_level=black, white_level=1023.0)),
    )


# --- Median per plane -------------------------------------------------------------------


@pytest.mark.parametrize("size", [3, 5])
def test_median_matches_scipy_per_plane(size: int, images: dict[str, np.ndarray]) -> None:
    """median_filter_planes == scipy.ndimage.median_filter (mode 'reflect') on every
    Bayer plane, edges included, for noise and for a natural mosaic."""
    rng = np.random.default_rng(3)
    mosaics = [
        rng.random((SIZE, SIZE)).astype(np.float32),
        cd.mosaicing_CFA_Bayer(images["coffee"], "GRBG").astype(np.float32),
        rng.integers(0, 5, size=(SIZE, SIZE)).astype(np.float32),  # many ties
    ]
    for mosaic in mosaics:
        ours = np.asarray(raw.split_bayer(raw.median_filter_planes(mosaic, cfa="GRBG", size=size), cfa="GRBG"))
        planes = np.asarray(raw.split_bayer(mosaic, cfa="GRBG"))
        for k in range(4):
            np.testing.assert_array_equal(ours[..., k], ndi.median_filter(planes[..., k], size=size))


@pytest.mark.parametrize("size", [3, 5])
def test_median_matches_opencv_interior_uint16(size: int) -> None:
    """On uint16 input the dtype is kept and each plane equals cv2.medianBlur away from
    the plane edges (OpenCV replicates edges, scipy reflects)."""
    rng = np.random.default_rng(4)
    mosaic = rng.integers(0, 65536, size=(SIZE, SIZE)).astype(np.uint16)
    out = raw.median_filter_planes(mosaic, cfa="RGGB", size=size)
    assert out.dtype == jnp.uint16
    ours = np.asarray(raw.split_bayer(out, cfa="RGGB"))
    planes = np.asarray(raw.split_bayer(mosaic, cfa="RGGB"))
    r = size // 2
    for k in range(4):
        peer = cv2.medianBlur(np.ascontiguousarray(planes[..., k]), size)
        np.testing.assert_array_equal(ours[r:-r, r:-r, k], peer[r:-r, r:-r])


def test_median_size_one_is_identity() -> None:
    """size=1 returns the mosaic unchanged."""
    mosaic = np.random.default_rng(5).random((4, 6)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(raw.median_filter_planes(mosaic, cfa="RGGB", size=1)), mosaic)


# --- Demosaicing ------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["bilinear", "malvar2004"])
@pytest.mark.parametrize("cfa", raw.CFA_LAYOUTS)
def test_linear_methods_match_colour_demosaicing(method: str, cfa: str, images: dict[str, np.ndarray]) -> None:
    """Bilinear and Malvar 2004 equal colour-demosaicing's to 1e-4 away from a 2-pixel
    border (the border differs by design: we mirror, keeping the CFA phase)."""
    for image in images.values():
        mosaic = cd.mosaicing_CFA_Bayer(image, cfa)
        ours = np.asarray(raw.demosaic(mosaic, cfa=cfa, method=method))
        peer = PEERS[method](mosaic, cfa)
        assert ours.shape == (SIZE, SIZE, 3) and ours.dtype == np.float32
        np.testing.assert_allclose(ours[2:-2, 2:-2], peer[2:-2, 2:-2], atol=1e-4, rtol=0)


@pytest.mark.parametrize("cfa", raw.CFA_LAYOUTS)
def test_menon_close_to_colour_demosaicing(cfa: str, images: dict[str, np.ndarray]) -> None:
    """Menon 2007 (with refining) is within 40 dB PSNR of colour-demosaicing's on the whole
    image and as close to the original as it is. (They agree bit for bit in float64
    eager mode; in float32 a few near-tied direction decisions flip.)"""
    for name, image in images.items():
        mosaic = cd.mosaicing_CFA_Bayer(image, cfa)
        ours = np.asarray(raw.demosaic(mosaic, cfa=cfa, method="menon2007"))
        peer = cd.demosaicing_CFA_Bayer_Menon2007(mosaic, cfa)
        inner = np.s_[4:-4, 4:-4]
        ours_psnr, peer_psnr = _psnr(ours[inner], image[inner]), _psnr(peer[inner], image[inner])
        print(
            f"menon2007 {cfa} {name}: ours {ours_psnr:.2f} dB, colour-demosaicing {peer_psnr:.2f} dB, "
            f"ours vs theirs {_psnr(ours, peer):.1f} dB"
        )
        assert _psnr(ours, peer) >= 40.0
        assert abs(ours_psnr - peer_psnr) < 0.2


@pytest.mark.parametrize("method", raw.DEMOSAIC_METHODS)
def test_flat_colour_field_is_reproduced_up_to_the_edge(method: str) -> None:
    """A constant colour is reproduced exactly everywhere, borders included (each method
    is exact on flat colour, and mirror padding keeps the CFA phase at the edge)."""
    colour = np.array([0.2, 0.5, 0.8])
    image = np.broadcast_to(colour, (SIZE, SIZE, 3))
    for cfa in ("RGGB", "GBRG"):
        ours = np.asarray(raw.demosaic(cd.mosaicing_CFA_Bayer(image, cfa), cfa=cfa, method=method))
        np.testing.assert_allclose(ours, image, atol=2e-6)


@pytest.mark.parametrize("method", raw.DEMOSAIC_METHODS)
def test_sampled_values_pass_through(method: str, images: dict[str, np.ndarray]) -> None:
    """At each site the sampled colour equals the mosaic value."""
    cfa = "GRBG"
    mosaic = cd.mosaicing_CFA_Bayer(images["chelsea"], cfa).astype(np.float32)
    ours = np.asarray(raw.demosaic(mosaic, cfa=cfa, method=method))
    masks = np.asarray(raw.cfa_masks(mosaic.shape, cfa=cfa))
    np.testing.assert_array_equal((ours * masks).sum(-1), mosaic)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["bilinear", "malvar2004"])
def test_demosaic_jit_equals_eager(method: str, images: dict[str, np.ndarray]) -> None:
    """jax.jit(demosaic) equals op-by-op eager evaluation (jax.disable_jit).
    (Menon: see the float64 test below.)"""
    mosaic = jnp.asarray(cd.mosaicing_CFA_Bayer(images["astronaut"], "BGGR"), jnp.float32)
    jitted = jax.jit(raw.demosaic, static_argnames=("cfa", "method"))(mosaic, cfa="BGGR", method=method)
    with jax.disable_jit():
        eager = raw.demosaic(mosaic, cfa="BGGR", method=method)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), atol=1e-6)


@pytest.mark.slow
def test_menon_float64_equals_colour_demosaicing_bit_for_bit(images: dict[str, np.ndarray]) -> None:
    """In float64, eager Menon 2007 equals colour-demosaicing's output exactly, borders
    included, for every layout; jitted float64 differs from eager only where XLA's fused
    arithmetic rounds a near-tied direction decision the other way (a few pixels)."""
    with jax.enable_x64(True):
        with jax.disable_jit():
            for cfa in raw.CFA_LAYOUTS:
                for image in images.values():
                    mosaic = cd.mosaicing_CFA_Bayer(image, cfa)
                    ours = np.asarray(raw.demosaic(jnp.asarray(mosaic), cfa=cfa, method="menon2007"))
                    assert ours.dtype == np.float64
                    np.testing.assert_array_equal(ours, cd.demosaicing_CFA_Bayer_Menon2007(mosaic, cfa))
            eager = ours
        jitted = np.asarray(raw.demosaic(jnp.asarray(mosaic), cfa=cfa, method="menon2007"))
    assert np.mean(np.all(np.abs(jitted - eager) < 1e-12, axis=-1)) > 0.98
    assert _psnr(jitted, eager) > 60.0


def test_preprocess_mosaic_equals_peer_chain(images: dict[str, np.ndarray]) -> None:
    """preprocess_mosaic == levels (NumPy) -> scipy median per plane -> colour-demosaicing
    Malvar, away from the border; jitted equals the plain call."""
    cfa, black, white = "RGGB", [64.0, 60.0, 62.0, 66.0], 4095.0
    rng = np.random.default_rng(6)
    mosaic = cd.mosaicing_CFA_Bayer(images["astronaut"], cfa) * 3800 + 64 + rng.normal(0, 20, (SIZE, SIZE))
    mosaic = np.clip(np.round(mosaic), 0, 4095).astype(np.uint16)

    level = np.asarray(raw.merge_bayer(np.broadcast_to(np.array(black), (SIZE // 2, SIZE // 2, 4)), cfa=cfa))
    normalised = (mosaic - level) / (white - level)
    planes = np.asarray(raw.split_bayer(normalised, cfa=cfa))
    filtered = np.stack([ndi.median_filter(planes[..., k], size=3) for k in range(4)], -1)
    peer = cd.demosaicing_CFA_Bayer_Malvar2004(np.asarray(raw.merge_bayer(filtered, cfa=cfa)), cfa)

    kwargs = dict(cfa=cfa, black_level=black, white_level=white, median_size=3, method="malvar2004")
    ours = np.asarray(raw.preprocess_mosaic(mosaic, **kwargs))
    np.testing.assert_allclose(ours[2:-2, 2:-2], peer[2:-2, 2:-2], atol=1e-5)
    jitted = jax.jit(lambda m: raw.preprocess_mosaic(m, **kwargs))(mosaic)
    np.testing.assert_allclose(np.asarray(jitted), ours, atol=1e-6)
    unfiltered = np.asarray(raw.preprocess_mosaic(mosaic, **{**kwargs, "median_size": 0}))
    np.testing.assert_allclose(
        unfiltered[2:-2, 2:-2], cd.demosaicing_CFA_Bayer_Malvar2004(normalised, cfa)[2:-2, 2:-2], atol=1e-5
    )


# --- HDR merge --------------------------------------------------------------------------


def test_merge_exposures_recovers_radiance_with_saturated_frames() -> None:
    """Brackets z = clip(L t) merge back to L when at least one frame is unsaturated,
    and to the shortest exposure's lower bound where all frames clip."""
    rng = np.random.default_rng(7)
    radiance = rng.uniform(0.05, 60.0, size=(5, 6)).astype(np.float32)
    radiance[0, 0] = 500.0  # clipped even in the shortest exposure
    times = np.array([1 / 64, 1 / 8, 1.0], np.float32)
    frames = np.clip(radiance[None] * times[:, None, None], 0.0, 1.0)
    assert (frames[-1] >= 0.95).any()  # the longest frame is partly saturated
    merged = np.asarray(raw.merge_exposures(frames, times))
    expected = radiance.copy()
    expected[0, 0] = 1.0 / times[0]
    np.testing.assert_allclose(merged, expected, rtol=1e-5)


def test_merge_exposures_beats_the_best_single_frame_on_noisy_brackets() -> None:
    """With read and shot noise, the merge's relative RMS error is below that of the
    longest unsaturated exposure alone (the best single-frame estimate)."""
    rng = np.random.default_rng(8)
    radiance = np.exp(rng.uniform(np.log(0.01), np.log(3.5), size=(100, 200))).astype(np.float32)
    times = np.array([1 / 4, 1 / 2, 1.0], np.float32)
    clean = radiance[None] * times[:, None, None]
    noise = rng.normal(0, 0.003, clean.shape) + rng.normal(0, 1, clean.shape) * np.sqrt(clean * 1e-4)
    frames = np.minimum(clean + noise, 1.0).astype(np.float32)
    merged = np.asarray(raw.merge_exposures(frames, times))
    unsaturated = frames < 0.95
    longest = 2 - np.argmax(unsaturated[::-1], axis=0)
    single = np.take_along_axis(frames, longest[None], 0)[0] / times[longest]

    def rel_rms(estimate: np.ndarray) -> float:
        return float(np.sqrt(np.mean(((estimate - radiance) / radiance) ** 2)))

    assert unsaturated.any(axis=0).all()
    assert rel_rms(merged) < 0.95 * rel_rms(single)  # measured: 0.086 against 0.096


# --- Errors -----------------------------------------------------------------------------


def test_odd_sizes_raise() -> None:
    """Odd mosaic sizes are rejected with the shape in the message."""
    odd = np.zeros((5, 8), np.float32)
    for fn in (
        lambda: raw.split_bayer(odd, cfa="RGGB"),
        lambda: raw.demosaic(odd, cfa="RGGB"),
        lambda: raw.median_filter_planes(odd, cfa="RGGB"),
        lambda: raw.normalize_levels(odd, cfa="RGGB", black_level=0, white_level=1),
        lambda: raw.preprocess_mosaic(odd, cfa="RGGB", black_level=0, white_level=1),
    ):
        with pytest.raises(ValueError, match=r"\(5, 8\)"):
            fn()
    with pytest.raises(ValueError, match="planes"):
        raw.merge_bayer(np.zeros((2, 2, 3)), cfa="RGGB")
    with pytest.raises(ValueError, match=r">= 4.*\(2, 4\)"):
        raw.demosaic(np.zeros((2, 4)), cfa="RGGB")
    with pytest.raises(ValueError, match="shape"):
        raw.cfa_masks((4, 4, 3), cfa="RGGB")


def test_unknown_cfa_raises() -> None:
    """An unknown layout names `cfa` and lists the valid ones."""
    with pytest.raises(ValueError, match=r"cfa must be one of .*RGGB.*GBRG.*'RGBG'"):
        raw.demosaic(np.zeros((4, 4)), cfa="RGBG")
    with pytest.raises(ValueError, match="cfa"):
        raw.check_cfa("XYZW")


def test_black_level_at_or_above_white_raises() -> None:
    """black_level >= white_level (scalar or any plane) is rejected."""
    m = np.zeros((4, 4), np.uint16)
    with pytest.raises(ValueError, match="black_level"):
        raw.normalize_levels(m, cfa="RGGB", black_level=4095, white_level=4095)
    with pytest.raises(ValueError, match="black_level"):
        raw.preprocess_mosaic(m, cfa="RGGB", black_level=[0, 0, 5000, 0], white_level=4095)
    with pytest.raises(ValueError, match="black_level"):
        raw.normalize_levels(m, cfa="RGGB", black_level=[0, 0, 0], white_level=4095)


# --- constant-hue demosaic --------------------------------------------------------------


def _constant_hue_loops(mosaic: np.ndarray, cfa: str, floor: float) -> np.ndarray:
    """The constant-hue demosaic written as loops over pixels and their 3x3 neighbours."""
    h, w = mosaic.shape
    seed = np.asarray(raw.demosaic(mosaic.astype(np.float32), cfa=cfa, method="malvar2004"), np.float64)
    sites = np.asarray(raw.cfa_masks(mosaic.shape, cfa=cfa))
    lo = floor * np.quantile(mosaic.astype(np.float32), 0.99)
    tent = {(-1, -1): 1, (-1, 0): 2, (-1, 1): 1, (0, -1): 2, (0, 0): 4, (0, 1): 2, (1, -1): 1, (1, 0): 2, (1, 1): 1}

    def mirror(i, n):
        return -i if i < 0 else (2 * (n - 1) - i if i >= n else i)

    def fill(c, guide, fallback):
        out = np.empty((h, w))
        for y in range(h):
            for x in range(w):
                if sites[y, x, c]:
                    out[y, x] = mosaic[y, x]
                    continue
                num = den = 0.0
                for (dy, dx), wt in tent.items():
                    yy, xx = mirror(y + dy, h), mirror(x + dx, w)
                    if sites[yy, xx, c] and guide[yy, xx] > lo:
                        num += wt * mosaic[yy, xx] / guide[yy, xx]
                        den += wt
                out[y, x] = guide[y, x] * num / den if den > 0 and guide[y, x] > lo else fallback[y, x]
        return out

    r, b = fill(0, seed[..., 1], seed[..., 0]), fill(2, seed[..., 1], seed[..., 2])
    g = fill(1, 0.5 * (r + b), seed[..., 1])
    return np.stack([fill(0, g, seed[..., 0]), g, fill(2, g, seed[..., 2])], axis=-1)


def test_constant_hue_matches_brute_force_loops(images: dict[str, np.ndarray]) -> None:
    """demosaic_constant_hue equals the same three steps written as per-pixel loops, dark pixels
    (below the floor, where the seed is kept) and borders included, for two layouts."""
    img = images["coffee"][:12, :14].copy()
    img[:3, :5] = 0.0  # a dark corner: the seed's values are kept there
    for cfa in ("RGGB", "GBRG"):
        mosaic = cd.mosaicing_CFA_Bayer(img, cfa).astype(np.float32)
        ours = np.asarray(raw.demosaic_constant_hue(mosaic, cfa=cfa, floor=0.05))
        np.testing.assert_allclose(ours, _constant_hue_loops(mosaic, cfa, 0.05), atol=2e-5)


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_constant_hue_holds_on_a_rim_where_malvar_is_biased() -> None:
    """On a soft rim under flat light like the virtual rig's (the object's intensity rising 3x
    over about two pixels from a lit background, the colour ratios constant), the constant-hue
    demosaic is closer to the truth than Malvar's on the rim (0.75x its rms error here), keeps every
    sample, and reproduces flat colour. (It is not better everywhere: on a hard edge onto a black
    background it is worse, docs/fidelity.md, "The light frames' demosaic".)"""
    yy, xx = np.mgrid[0:32, 0:32].astype(np.float64)
    d = xx - 15.3 - 0.2 * yy  # a slanted rim
    lum = 0.3 + 0.7 * (1.0 + 0.1 * np.sin(yy / 5.0)) / (1.0 + np.exp(-d / 0.7))
    img = lum[..., None] * np.array([0.9, 0.6, 0.3])
    mosaic = cd.mosaicing_CFA_Bayer(img, "RGGB").astype(np.float32)
    hue = np.asarray(raw.demosaic_constant_hue(mosaic, cfa="RGGB"), np.float64)
    malvar = np.asarray(raw.demosaic(mosaic, cfa="RGGB", method="malvar2004"), np.float64)
    rim = (np.abs(d) < 2.5) & (xx > 2) & (xx < 29)
    err_hue, err_malvar = (np.sqrt(np.mean((out - img)[rim] ** 2)) for out in (hue, malvar))
    assert err_hue < 0.85 * err_malvar, (err_hue, err_malvar)
    masks = np.asarray(raw.cfa_masks(mosaic.shape, cfa="RGGB"))
    np.testing.assert_array_equal((hue * masks).sum(-1).astype(np.float32), mosaic)
    flat = np.broadcast_to(np.array([0.2, 0.5, 0.8]), (16, 16, 3))
    out = np.asarray(raw.demosaic_constant_hue(cd.mosaicing_CFA_Bayer(flat, "GRBG"), cfa="GRBG"))
    np.testing.assert_allclose(out, flat, atol=2e-6)


def test_constant_hue_bad_arguments_raise() -> None:
    """An unknown seed names `seed` and lists the valid ones; a negative or non-finite floor, an
    odd-sized mosaic and an unknown layout are errors naming theirs."""
    with pytest.raises(ValueError, match=r"seed must be one of .*malvar2004.*'vng'"):
        raw.demosaic_constant_hue(np.ones((4, 4)), cfa="RGGB", seed="vng")
    for floor in (-0.1, float("nan")):
        with pytest.raises(ValueError, match=r"floor must be a finite number >= 0"):
            raw.demosaic_constant_hue(np.ones((4, 4)), cfa="RGGB", floor=floor)
    with pytest.raises(ValueError, match="mosaic"):
        raw.demosaic_constant_hue(np.ones((5, 4)), cfa="RGGB")
    with pytest.raises(ValueError, match="XYZW"):
        raw.demosaic_constant_hue(np.ones((4, 4)), cfa="XYZW")


def test_constant_hue_seed_is_the_method_asked() -> None:
    """The seed matters where no ratio is taken: on a mosaic below the floor everywhere, the
    output is the seed's demosaic (bilinear and Malvar differ there)."""
    rng = np.random.default_rng(0)
    mosaic = rng.uniform(0.0, 1.0, (12, 12)).astype(np.float32)
    for seed in ("bilinear", "malvar2004"):
        out = np.asarray(raw.demosaic_constant_hue(mosaic, cfa="RGGB", seed=seed, floor=10.0))
        np.testing.assert_allclose(out, np.asarray(raw.demosaic(mosaic, cfa="RGGB", method=seed)), atol=1e-6)


def test_unknown_method_raises() -> None:
    """An unknown demosaicing method names `method` and lists the valid ones."""
    with pytest.raises(ValueError, match=r"method must be one of .*malvar2004.*'vng'"):
        raw.demosaic(np.zeros((4, 4)), cfa="RGGB", method="vng")


def test_even_median_size_raises() -> None:
    """Median size 4 (even) is rejected, by the filter and by preprocess_mosaic."""
    with pytest.raises(ValueError, match="size"):
        raw.median_filter_planes(np.zeros((4, 4)), cfa="RGGB", size=4)
    with pytest.raises(ValueError, match="median_size"):
        raw.preprocess_mosaic(np.zeros((4, 4)), cfa="RGGB", black_level=0, white_level=1, median_size=4)


def test_merge_exposures_bad_arguments_raise() -> None:
    """Mismatched exposure count, non-positive times and saturation outside (0, 1] raise."""
    frames = np.zeros((3, 4, 4), np.float32)
    with pytest.raises(ValueError, match="exposures"):
        raw.merge_exposures(frames, np.ones(2))
    with pytest.raises(ValueError, match="exposures"):
        raw.merge_exposures(frames, np.array([1.0, 0.0, 2.0]))
    with pytest.raises(ValueError, match="saturation"):
        raw.merge_exposures(frames, np.ones(3), saturation=1.5)
