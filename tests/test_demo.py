"""The main job (`sssjax demo --smoke`) and the evaluation's error messages."""

import json

import pytest

from hw.demo import run_demo
from sssjax.patterns import TEST_PATTERNS

pytestmark = pytest.mark.slow  # end to end: `make test-fast` leaves it out


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return out, run_demo(out, smoke=True, progress=False)


def test_demo_smoke_writes_the_report_with_filled_tables(demo):
    """The smoke demo goes from nothing to report.md: all three paper tables and the baselines
    are filled with finite numbers for every view, and figures exist for what the report links."""
    out, result = demo
    report = (out / "report" / "report.md").read_text()
    for heading in ("Table 1", "Table 2", "Table 3", "Baselines"):
        assert heading in report
    assert "soap2/front" in report and "soap/back" in report
    data = json.loads((out / "report" / "report.json").read_text())
    for view, info in data["relit"].items():
        for method in (
            "unet",
            "consistent",
            "crop",
            "direct_only",
            "energy_delta",
            "constant",
            "analytic",
            "ceiling_truth",
            "ceiling_pipeline",
        ):
            assert all(abs(m["psnr"]) < 1e3 for m in info[method].values()), (view, method)
            # scored on test patterns only, against the capture and the noiseless image
            assert set(info[method]) <= set(TEST_PATTERNS), (view, method, sorted(info[method]))
            assert all(abs(m["noiseless"]["psnr"]) < 1e3 for m in info[method].values()), (view, method)
        assert set(info["noise_floor"]) == set(info["unet"])
    assert "against the noiseless expected capture" in report
    for line in report.splitlines():
        if line.startswith("![") and "](" in line:
            assert (out / "report" / line.split("](")[1].rstrip(")")).exists(), line
    assert "U-Net beats" in data["headline"]


def test_evaluate_without_checkpoint_explains(tmp_path, demo):
    """Evaluating a run folder that has no checkpoint says what is missing and how to make it."""
    out, _ = demo
    from sssjax.jobs.evaluate import run_evaluate

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text((out / "run" / "config.json").read_text())
    with pytest.raises(FileNotFoundError, match="no checkpoint; train the run first"):
        run_evaluate(tmp_path / "run", tmp_path / "eval", progress=False)
    with pytest.raises(FileNotFoundError, match="is not a training run folder"):
        run_evaluate(tmp_path / "nothing", tmp_path / "eval", progress=False)


def test_session_without_pattern_captures_explains(tmp_path, demo):
    """Relighting evaluation on a session with neither relight nor calibration captures, with no
    test pattern, or with nothing to fit the colour matrix on, names the session and what it lacks."""
    out, _ = demo
    from hw.simulate import simulate
    from sssjax.io.session import Session, SessionError
    from sssjax.jobs.evaluate import evaluate_view
    from sssjax.jobs.relight import view_inputs

    def evaluate_bare(session):
        evaluate_view(
            "soap/front",
            session,
            predictors={},
            view=view_inputs(session),
            k=16,
            scale=1.0,
            band_rows=16,
            batch=64,
            fig_dir=None,
        )

    s = simulate(tmp_path / "bare", preset="soap", size="smoke", cfa=None, dots=False, relight=(), progress=False)
    lines = [l for l in (s / "frames.jsonl").read_text().splitlines() if '"calib"' not in l]
    (s / "frames.jsonl").write_text("\n".join(lines) + "\n")
    session = Session(s)
    with pytest.raises(SessionError, match="no relight or calibration captures"):
        evaluate_bare(session)
    # calibration frames but no test pattern captured; a test pattern but nothing to fit colour on
    only_calib = simulate(
        tmp_path / "calib", preset="soap", size="smoke", cfa=None, dots=False, relight=(), progress=False
    )
    session = Session(only_calib)
    with pytest.raises(SessionError, match="no relight captures \\(test patterns\\)"):
        evaluate_bare(session)
    no_calib = simulate(
        tmp_path / "nocalib", preset="soap", size="smoke", cfa=None, dots=False, relight=("gradient",), progress=False
    )
    lines = [l for l in (no_calib / "frames.jsonl").read_text().splitlines() if '"calib"' not in l]
    (no_calib / "frames.jsonl").write_text("\n".join(lines) + "\n")
    session = Session(no_calib)
    with pytest.raises(SessionError, match="no calibration \\(R/G/B/W\\) captures"):
        evaluate_bare(session)
