"""experiments/ablate_refine_frames.py: the frame subsets it fits are the shortest periods."""

import pytest
from conftest import load_experiment


@pytest.fixture(scope="module")
def ablate():
    return load_experiment("ablate_refine_frames")


def test_period_subsets_keep_each_directions_shortest_periods(ablate):
    """For n = 1 .. N the subset holds exactly the frames (every step) whose period is among
    their direction's n shortest, whatever the capture order; N is the fewest periods a
    direction has."""
    periods = {"x": [24.0, 16.0, 20.0], "y": [16.0, 20.0, 24.0, 28.0]}
    records = [{"direction": d, "period": p, "step": s} for d in ("x", "y") for p in periods[d] for s in range(3)]
    subsets = ablate.period_subsets(records)
    assert len(subsets) == 3
    for n, keep in enumerate(subsets, start=1):
        want = [i for i, r in enumerate(records) if r["period"] in sorted(periods[r["direction"]])[:n]]
        assert keep == want and len(keep) == 6 * n
    assert {records[i]["period"] for i in subsets[0]} == {16.0}
