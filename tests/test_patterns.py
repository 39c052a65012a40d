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
    """The test patterns exist at any size, are RGB and within [0, 1]; red-white has pure red and
    white stripes."""
    pats = patterns.relight_test_patterns(30, 50)
    assert {"red_white", "green_white", "gradient"} <= set(pats)
    for p in pats.values():
        assert p.shape == (30, 50, 3) and p.min() >= 0 and p.max() <= 1
    colours = {tuple(c) for c in pats["red_white"].reshape(-1, 3)}
    assert colours == {(1.0, 0.0, 0.0), (1.0, 1.0, 1.0)}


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
