"""Projector patterns and schedules (sssjax.patterns)."""

import numpy as np
import pytest

from sssjax import patterns


def test_paper_schedule_has_54_frames_all_high_frequency():
    """The default schedule for the paper's 1080x1920 projector is 9 periods x 3 steps x 2
    directions, every projected period is within [p0, 4/3 p0], and the longest synthetic period
    covers the projector in each direction."""
    frames = patterns.psp_schedule((1080, 1920))
    assert len(frames) == 54
    for direction, extent in (("x", 1920), ("y", 1080)):
        periods = sorted({f.period for f in frames if f.direction == direction})
        p0 = periods[0]
        assert p0 == 4.0
        assert all(p <= 4 * 4 / 3 + 1e-9 for p in periods)
        beats = [p0 * p / (p - p0) for p in periods[1:]]
        assert max(beats) >= extent
    x_periods = patterns.heterodyne_periods(4, 1920)
    assert len(x_periods) == 9
    beats = sorted(4 * p / (p - 4) for p in x_periods[1:])
    np.testing.assert_allclose(beats, [16, 32, 64, 128, 256, 512, 1024, 2048])


def test_classic_schedule_powers_of_two():
    """The classic schedule is p0 * 2^k up to the first period covering the extent."""
    assert patterns.classic_periods(4, 320) == (4, 8, 16, 32, 64, 128, 256, 512)


def test_fringe_formula_and_steps():
    """psp_fringe follows docs/design.md: 0.5 + 0.5 cos(2 pi x_p / p - 2 pi n / N), vertical stripes
    for direction x, horizontal for y."""
    f = patterns.psp_fringe(5, 12, period=6.0, step=1, steps=3, direction="x")
    x = np.arange(12)
    np.testing.assert_allclose(f[2], 0.5 + 0.5 * np.cos(2 * np.pi * x / 6 - 2 * np.pi / 3), atol=1e-6)
    assert np.all(f == f[0])
    g = patterns.psp_fringe(12, 5, period=6.0, step=1, steps=3, direction="y")
    np.testing.assert_allclose(g[:, 0], f[0], atol=1e-6)


def test_dot_grid_lights_each_pixel_exactly_once_over_all_shifts():
    """Over all m*m shifts every projector pixel is lit exactly once (the paper's full
    ground-truth acquisition), and each frame has dots only on its lattice."""
    m = 5
    total = sum(patterns.dot_grid(13, 17, spacing=m, shift=s) for s in patterns.dot_shifts(m))
    assert np.all(total == 1)
    d = patterns.dot_grid(13, 17, spacing=m, shift=(2, 3))
    ys, xs = np.nonzero(d)
    assert np.all((ys - 2) % m == 0) and np.all((xs - 3) % m == 0)


def test_relight_patterns_sizes_and_range():
    """The test patterns exist at any size, are RGB and within [0, 1]; red-white is red and white
    stripes under the vignette: every pixel is a multiple of (1, 0, 0) or (1, 1, 1)."""
    pats = patterns.relight_test_patterns(30, 50)
    assert set(patterns.TEST_PATTERNS) <= set(pats)
    for p in pats.values():
        assert p.shape == (30, 50, 3) and p.min() >= 0 and p.max() <= 1
    rw = pats["red_white"].reshape(-1, 3)
    red = (rw[:, 1] == 0) & (rw[:, 2] == 0)
    white = (rw[:, 0] == rw[:, 1]) & (rw[:, 1] == rw[:, 2])
    assert np.all(red | white) and red.any() and white.any()


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: patterns.psp_fringe(4, 4, period=0, step=0, steps=3), "period"),
        (lambda: patterns.psp_fringe(4, 4, period=4, step=3, steps=3), "step"),
        (lambda: patterns.psp_fringe(4, 4, period=4, step=0, steps=2), "steps"),
        (lambda: patterns.psp_fringe(4, 4, period=4, step=0, steps=3, direction="z"), "direction"),
        (lambda: patterns.dot_grid(4, 4, spacing=3, shift=(3, 0)), "shift"),
        (lambda: patterns.flat(4, 4, (1, 2, 0)), "color"),
        (lambda: patterns.psp_schedule((8, 8), kind="gray"), "kind"),
    ],
)
def test_bad_arguments_raise(call, match):
    """Bad pattern arguments are clear errors naming the argument."""
    with pytest.raises(ValueError, match=match):
        call()


def _plan_frames(projector_shape):
    """The projector images of the full capture plan without dots or relight patterns: PSP of every
    period, R/G/B/W flats and the black frames."""
    from sssjax import plan
    from sssjax.io.session import pattern_for_record

    recs = [r for r in plan.paper_plan(projector_shape, dot_spacing=None, relight=()) if r["sequence"] != "relight"]
    assert {r["sequence"] for r in recs} == {"psp", "calib", "black"}
    return np.stack([pattern_for_record(r, projector_shape) for r in recs])


@pytest.mark.parametrize("shape", [(48, 48), (80, 80), (64, 96)])
def test_default_test_patterns_vary_outside_the_span_of_the_capture_plan(shape):
    """Every default test pattern varies in every channel and keeps at least half of each channel's
    variation outside the span of the capture plan's PSP, flat and black frames (the residual of
    the least-squares projection, channel mean removed), at the smoke, default and a non-square
    projector size. The residual table is printed (pytest -s)."""
    frames = _plan_frames(shape)
    pats = patterns.relight_test_patterns(*shape)
    print(f"\nspan residual per channel (R, G, B), projector {shape}, {len(frames)} plan frames")
    for name in patterns.TEST_PATTERNS:
        p = pats[name]
        res = patterns.span_residual(p, frames)
        print(f"  {name:12s} " + " ".join(f"{v:.3f}" for v in res))
        assert np.all(np.ptp(p.reshape(-1, 3), axis=0) > 0.1), name
        assert np.all(res >= patterns.MIN_SPAN_RESIDUAL), (name, res)


def test_span_residual_finds_patterns_inside_the_span():
    """The period-4 stripes equal f0 + (1/sqrt 3)(f1 - f2) of the three p0 = 4 x-fringes on integer
    projector pixels: their residual is ~0, the coefficients reproduce that identity, and a flat
    channel counts as in the span (residual 0)."""
    shape = (40, 48)
    fr = np.stack([patterns.psp_fringe(*shape, period=4, step=n, steps=3) for n in range(3)])
    p = patterns.stripes(*shape, period=4, color_a=(1, 1, 1), color_b=(0, 0, 0))
    coeffs, res = patterns.span_coefficients(p, fr)
    assert np.all(res < 1e-5)
    rebuilt = np.tensordot(coeffs[0, :3], fr, axes=1) + coeffs[0, 3]
    np.testing.assert_allclose(rebuilt, p[..., 0], atol=1e-5)
    red = patterns.stripes(*shape, period=16, color_a=(1, 0, 0), color_b=(1, 1, 1))
    res = patterns.span_residual(red, _plan_frames(shape))
    assert res[0] == 0.0 and res[1] > 0.5 and res[2] > 0.5


def test_span_coefficients_match_brute_force_weighted_least_squares():
    """Weighted span coefficients and residuals agree with numpy's lstsq on the explicitly weighted
    system (columns: the frames and a constant)."""
    rng = np.random.default_rng(0)
    frames = rng.random((5, 9, 11, 3)).astype(np.float32)
    pat = rng.random((9, 11, 3)).astype(np.float32)
    w = rng.random((9, 11))
    coeffs, res = patterns.span_coefficients(pat, frames, weights=w)
    for c in range(3):
        a = np.concatenate([frames[..., c].reshape(5, -1).T, np.ones((99, 1))], 1) * np.sqrt(w.reshape(-1, 1))
        b = pat[..., c].reshape(-1) * np.sqrt(w.reshape(-1))
        x, *_ = np.linalg.lstsq(a, b, rcond=None)
        np.testing.assert_allclose(coeffs[c], x, rtol=1e-4, atol=1e-5)
        mean = np.sum(pat[..., c] * w) / np.sum(w)
        ref = np.linalg.norm(b - a @ x) / np.linalg.norm((pat[..., c].reshape(-1) - mean) * np.sqrt(w.reshape(-1)))
        np.testing.assert_allclose(res[c], ref, rtol=1e-6)


def test_oblique_stripes_and_vignette():
    """Oblique stripes at 0 degrees equal the axis-aligned square wave; the vignette is 1 at the
    centre and ``low`` at the corners."""
    a = patterns.oblique_stripes(6, 20, period=8, angle=0.0)
    b = patterns.stripes(6, 20, period=8)
    np.testing.assert_array_equal(a, b)
    v = patterns.vignette(21, 21, low=0.4)
    assert abs(v[10, 10] - 1) < 1e-6 and abs(v[0, 0] - 0.4) < 1e-6 and abs(v[20, 20] - 0.4) < 1e-6
