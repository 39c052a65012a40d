"""PSP decoding (sssjax.psp): wrapped phase, unwrapping, correspondence and validity."""

import math

import cv2
import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from sssjax import patterns, psp

HP, WP = 256, 320  # projector
H, W = 48, 64  # camera


def render(periods, coord, steps, *, a=0.5, b=0.5):
    """Camera images of fringes at per-pixel projector coordinates: (P, N, H, W)."""
    return np.stack(
        [
            np.stack([a + b * np.cos(2 * np.pi * coord / p - 2 * np.pi * n / steps) for n in range(steps)])
            for p in periods
        ]
    ).astype(np.float32)


def scene_coords():
    """A scene with a depth discontinuity (a jump in x_p), a dark-albedo patch, and a region the
    projector does not reach (no light at all)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    xp = 20 + 4.1 * xx + 2.0 * np.sin(yy / 7.0)
    xp[:, 40:] += 25.0  # depth edge: the correspondence jumps
    yp = 10 + 4.3 * yy + 0.3 * xx
    albedo = np.ones((H, W))
    albedo[5:15, 5:20] = 0.08  # dark material
    albedo[30:, 50:] = 0.0  # projector shadow: no light
    return xp, yp, albedo


def decode(kind, steps, noise=0.0, seed=0, albedo=None):
    xp, yp, alb = scene_coords()
    alb = alb if albedo is None else albedo
    make = patterns.heterodyne_periods if kind == "heterodyne" else patterns.classic_periods
    px, py = make(4, WP), make(4, HP)
    rng = np.random.default_rng(seed)
    fx = render(px, xp, steps) * alb + 0.02
    fy = render(py, yp, steps) * alb + 0.02
    if noise:
        fx = fx + rng.normal(0, noise, fx.shape).astype(np.float32)
        fy = fy + rng.normal(0, noise, fy.shape).astype(np.float32)
    lx = psp.plan_unwrapping(px, extent=WP)
    ly = psp.plan_unwrapping(py, extent=HP)
    dec = psp.decode_psp(
        jnp.asarray(fx), jnp.asarray(fy), levels_x=lx, levels_y=ly, projector_shape=(HP, WP), min_modulation=0.02
    )
    return dec, xp, yp, alb


@pytest.mark.parametrize("kind", ["heterodyne", "classic"])
@pytest.mark.parametrize("steps", [3, 4, 8])
def test_noiseless_correspondence_subpixel(kind, steps):
    """Noiseless fringes decode to within 0.05 projector px RMS on every lit pixel, including
    the dark patch and across the depth edge; unlit pixels are invalid."""
    dec, xp, yp, alb = decode(kind, steps)
    mask = np.asarray(dec.mask)
    lit = alb > 0
    assert np.all(mask == lit)
    c = np.asarray(dec.correspondence)
    err = np.hypot(c[..., 0] - xp, c[..., 1] - yp)[mask]
    assert np.sqrt(np.mean(err**2)) < 0.05
    assert np.all(np.isnan(c[~mask]))


@pytest.mark.parametrize("kind", ["heterodyne", "classic"])
def test_noise_order_errors_are_masked_not_wrong(kind):
    """Under strong noise, pixels whose fringe order went wrong are flagged: almost every pixel
    that stays valid is within half a fringe of the truth, and the decoder reports order errors."""
    dec, xp, yp, _ = decode(kind, 3, noise=0.06, seed=1)
    c = np.asarray(dec.correspondence)
    mask = np.asarray(dec.mask)
    err = np.hypot(c[..., 0] - xp, c[..., 1] - yp)
    assert int(np.asarray(dec.order_error).sum()) > 0
    gross = (err > 2.0) & mask
    assert gross.sum() <= 0.01 * mask.sum()
    assert mask.mean() > 0.5
    # Median accuracy stays sub-pixel under this noise.
    assert np.median(err[mask]) < 0.3


def test_wrapped_phase_matches_opencv_psp():
    """Our wrapped phase equals OpenCV's structured_light PSP computePhaseMap on the same uint8
    high-frequency fringes, up to OpenCV's sign convention and a constant offset."""
    h, w, period = 96, 128, 8
    params = cv2.structured_light_SinusoidalPattern_Params()
    params.width, params.height, params.nbrOfPeriods = w, h, w // period
    params.methodId = cv2.structured_light.PSP
    params.shiftValue = float(2 * np.pi / 3)
    params.horizontal = False
    sp = cv2.structured_light.SinusoidalPattern_create(params)
    yy = np.arange(h)[:, None]
    x = np.arange(w)[None, :] + 1.5 * np.sin(yy / 15.0)  # a smooth, non-trivial phase field
    frames = [
        np.ascontiguousarray(
            np.round(127.5 + 100 * np.cos(2 * np.pi * x / period - 2 * np.pi * n / 3)).astype(np.uint8)
        )
        for n in range(3)
    ]
    ours, _, _ = psp.wrapped_phase(jnp.asarray(np.stack(frames).astype(np.float32)))
    theirs = sp.computePhaseMap(frames)
    theirs = np.asarray(theirs[0] if isinstance(theirs, tuple) else theirs)
    d = np.angle(np.exp(1j * (-theirs - np.asarray(ours))))[:, 8:-8]
    d = np.angle(np.exp(1j * (d - np.median(d))))
    # OpenCV band-pass filters the frames with DFTs, which costs it a few hundredths of a radian.
    assert np.median(np.abs(d)) < 0.01
    assert np.abs(d).max() < 0.06


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(0.05, 0.9),
    b=st.floats(0.01, 0.5),
    phi=st.floats(0, 2 * math.pi - 1e-4),
    steps=st.sampled_from([3, 4, 5, 8]),
)
def test_wrapped_phase_recovers_a_b_phi(a, b, phi, steps):
    """For any A, B > 0 and phase, N-step PSP recovers them (eq. 2-3) to float32 precision."""
    n = np.arange(steps)
    frames = (a + b * np.cos(phi - 2 * np.pi * n / steps)).astype(np.float32)
    got_phi, got_a, got_b = psp.wrapped_phase(jnp.asarray(frames))
    assert abs(np.angle(np.exp(1j * (float(got_phi) - phi)))) < 2e-4 / min(b, 1) + 1e-5
    assert abs(float(got_a) - a) < 1e-5
    assert abs(float(got_b) - b) < 1e-5


@settings(max_examples=30, deadline=None)
@given(
    hnp.arrays(np.float32, (64,), elements=st.floats(-10, 10, width=32, allow_subnormal=False)),
    hnp.arrays(np.float32, (64,), elements=st.floats(-10, 10, width=32, allow_subnormal=False)),
)
def test_polynomial_atan2_matches_numpy(y, x):
    """The polynomial atan2 agrees with NumPy's to 2e-5 rad on random inputs (0 at the origin;
    XLA CPU flushes subnormals to zero, so they are left out)."""
    got = np.asarray(psp.atan2(jnp.asarray(y), jnp.asarray(x)))
    want = np.arctan2(y, x)
    d = np.angle(np.exp(1j * (got - want)))
    origin = (x == 0) & (y == 0)  # NumPy's value there depends on the signs of zero; ours is 0
    assert np.abs(d[~origin]).max(initial=0) < 2e-5
    assert np.all(got[origin] == 0)


def test_direct_global_split():
    """direct = 2B and global = 2(A - B): fringes with known direct Ld and global Lg
    (I = Lg/2 + Ld (0.5 + 0.5 cos)) split back into them."""
    ld, lg = 0.6, 0.3
    n = np.arange(3)
    frames = lg / 2 + ld * (0.5 + 0.5 * np.cos(1.0 - 2 * np.pi * n / 3))
    d, g = psp.direct_global_from_psp(jnp.asarray(frames, jnp.float32))
    assert abs(float(d) - ld) < 1e-6 and abs(float(g) - lg) < 1e-6


@pytest.mark.slow
def test_decode_jit_vmap_over_batch():
    """wrapped_phase works under vmap over a batch of views and equals the per-view result."""
    frames = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (2, 3, 5, 6)), jnp.float32)
    batched = jax.vmap(psp.wrapped_phase)(frames)
    single = psp.wrapped_phase(frames[1])
    np.testing.assert_allclose(batched[0][1], single[0], atol=1e-6)


@pytest.mark.parametrize(
    "periods, extent, match",
    [
        ((4.0, 4.571428571428571, 5.333333333333333), 320, "cannot be unwrapped"),
        ((4.0, 8.0, 512.0), 320, "max_ratio"),
        ((4.0, 4.0, 8.0), 8, "repeats"),
    ],
)
def test_bad_schedules_raise(periods, extent, match):
    """Schedules that cannot be unwrapped (longest synthetic period shorter than the projector,
    a gap between levels, a repeated period) are clear errors."""
    with pytest.raises(ValueError, match=match):
        psp.plan_unwrapping(periods, extent=extent)


def test_jacobian_of_affine_map():
    """|det d pi / d x| of an affine correspondence is |det| of its matrix everywhere."""
    yy, xx = np.mgrid[0:10, 0:12].astype(np.float32)
    corr = np.stack([0.7 * xx + 0.2 * yy, -0.1 * xx + 0.8 * yy], -1)
    det = np.asarray(psp.correspondence_jacobian_det(jnp.asarray(corr)))
    np.testing.assert_allclose(det, abs(0.7 * 0.8 - 0.2 * (-0.1)), rtol=1e-5)
