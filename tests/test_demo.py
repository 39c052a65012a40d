"""The main job (`sssjax demo --smoke`) and the evaluation's error messages."""

import json
from pathlib import Path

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
            "truth_decoded_geometry",
            "oracle",
            "span",
            "unet_refined",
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


def test_evaluate_scores_only_the_views_asked_for(tmp_path, demo):
    """``run_evaluate(views=[...], oracle=False)`` relights only the named view and fits no oracle;
    a view name the dataset lacks is an error naming it and the dataset's views, and writes
    nothing."""
    out, _ = demo
    from sssjax.jobs.evaluate import run_evaluate

    with pytest.raises(ValueError, match=r"views=\['nope/front'\]: not views of the dataset .*soap/back"):
        run_evaluate(out / "run", tmp_path / "bad", views=["nope/front"], progress=False)
    assert not (tmp_path / "bad").exists()
    res = run_evaluate(
        out / "run", tmp_path / "one", methods=("unet",), views=["soap/back"], oracle=False, progress=False
    )
    assert set(res["relit"]) == {"soap/back"} and set(res["footprints"]) == {"soap/back"}
    assert "oracle" not in res["relit"]["soap/back"] and "unet" in res["relit"]["soap/back"]


def test_evaluate_in_threads_matches_one_view_at_a_time(tmp_path, demo):
    """The demo's evaluation ran its views two at a time in threads (``eval.workers = 2``, the
    refinements' batched Cholesky included); one view at a time gives every footprint and relit
    number of those views and methods to the last bit. ``workers`` below 1 is an error naming it."""
    out, _ = demo
    from sssjax.jobs.evaluate import run_evaluate

    assert json.loads((out / "run" / "config.json").read_text())["eval"]["workers"] == 2
    with pytest.raises(ValueError, match=r"workers=0: expected an integer >= 1"):
        run_evaluate(out / "run", tmp_path / "bad", workers=0, progress=False)
    assert not (tmp_path / "bad").exists()
    methods = ("unet", "unet_refined", "unet_local")
    views = ["soap/back", "soap2/front"]
    one = run_evaluate(
        out / "run", tmp_path / "one", methods=methods, views=views, workers=1, oracle=False, progress=False
    )
    both = json.loads((out / "report" / "report.json").read_text())
    for v in views:
        for m in methods:
            assert one["relit"][v][m] == both["relit"][v][m], (v, m)
        for split, by_method in one["footprints"][v].items():
            assert by_method["unet"] == both["footprints"][v][split]["unet"], (v, split)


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


def test_later_stages_read_sessions_through_the_datasets_raw_pipeline(tmp_path, demo, monkeypatch):
    """A dataset extracted with a non-default raw pipeline (its dataset.json ``raw_pipeline``) is
    evaluated, relit and trained on through that pipeline, not the default one: the decoded
    geometry and captures are the ones its targets were fitted to. A malformed entry is an error
    naming the dataset.json."""
    import shutil

    from sssjax.jobs import train as train_lib
    from sssjax.io import session as session_lib
    from sssjax.jobs import evaluate as evaluate_lib
    from sssjax.jobs import relight as relight_lib
    from sssjax.io.run import load_run_meta as load_run_config

    out, _ = demo
    ds, run = tmp_path / "dataset", tmp_path / "run"
    shutil.copytree(out / "dataset", ds)
    shutil.copytree(out / "run", run)
    meta = json.loads((ds / "dataset.json").read_text())
    meta["raw_pipeline"] = {"median_size": 3, "demosaic": "bilinear"}
    (ds / "dataset.json").write_text(json.dumps(meta))
    cfg = json.loads((run / "config.json").read_text())
    cfg["data"]["dataset"] = str(ds)
    (run / "config.json").write_text(json.dumps(cfg))
    want = session_lib.RawPipeline(median_size=3, demosaic="bilinear")

    class Opened(Exception):
        pass

    def spy(root, *, pipeline=session_lib.RawPipeline()):
        raise Opened(pipeline)

    session = meta["views"][0]["session"]
    for module, call in (
        (relight_lib, lambda: relight_lib.run_relight(str(run), session, [], str(tmp_path / "relit"))),
        (evaluate_lib, lambda: evaluate_lib.run_evaluate(run, tmp_path / "eval", progress=False)),
    ):
        monkeypatch.setattr(module, "Session", spy)
        with pytest.raises(Opened) as e:
            call()
        assert e.value.args[0] == want, module.__name__
    monkeypatch.setattr(train_lib, "Session", spy)  # the train job's relit term opens the sessions
    c, _ = load_run_config(run)
    c.loss.weights.relit = 1.0
    from sssjax.io.run import for_run

    with pytest.raises(Opened) as e:
        train_lib.config_terms(c, meta, for_run(run, c))
    assert e.value.args[0] == want

    assert session_lib.RawPipeline.from_meta({}) == session_lib.RawPipeline()
    assert session_lib.RawPipeline.from_meta({"raw_pipeline": want.to_dict()}) == want
    for bad in ({"demosaic": "malvar2004", "gamma": 2.2}, ["malvar2004"]):
        with pytest.raises(
            session_lib.SessionError, match="x/dataset.json: raw_pipeline=.*expected an object with keys"
        ):
            session_lib.RawPipeline.from_meta({"raw_pipeline": bad}, "x/dataset.json")


def test_extract_in_threads_matches_one_view_at_a_time(tmp_path, demo):
    """The demo fitted its views' targets two at a time in threads; one view at a time gives the
    same targets, coefficient maps and fit records to the last bit. ``workers`` below 1 is an
    error naming it, before any work."""
    out, _ = demo
    from sssjax.config import load_config
    from sssjax.dotfit import TargetFitConfig
    from sssjax.io.dataset import ORACLE_CACHE, FootprintDataset
    from sssjax.io.session import RawPipeline
    from sssjax.jobs.extract import run_extract

    sessions = [v["session"] for v in FootprintDataset(str(out / "dataset")).meta["views"]]
    with pytest.raises(ValueError, match=r"workers=0: expected an integer >= 1"):
        run_extract(sessions, str(tmp_path / "bad"), workers=0, progress=False)
    assert not (tmp_path / "bad").exists()
    config = load_config("paper:smoke")
    before = FootprintDataset(str(out / "dataset"))
    heldout = [*config.sim.val_views, *config.sim.test_views, *{v.split("/")[0] for v in config.sim.unseen_views}]
    d = config.data
    pipeline = RawPipeline(median_size=int(d.median_size), demosaic=str(d.demosaic))
    again = run_extract(
        sessions, str(tmp_path / "one"), k=int(d.k), dtype=str(d.dtype), targets=str(d.targets),
        fit=TargetFitConfig(**d.target_fit), pipeline=pipeline, heldout=heldout, workers=1, progress=False,
    )  # fmt: skip
    assert FootprintDataset(str(again)).meta["target_fit"] == before.meta["target_fit"]
    arrays = sorted(p.relative_to(again) for p in again.rglob("*.npy"))
    # (the demo's dataset also holds its evaluation's oracle fits, which extraction does not write)
    kept = [p.relative_to(before.root) for p in Path(before.root).rglob("*.npy")]
    assert arrays and arrays == sorted(p for p in kept if p.parts[0] != ORACLE_CACHE)
    for name in arrays:  # the tiles, targets and dense coefficient maps
        assert (again / name).read_bytes() == (Path(before.root) / name).read_bytes(), name


def test_simulate_in_threads_matches_one_session_at_a_time(tmp_path, demo):
    """The demo simulated its sessions two at a time in threads; one at a time writes the same
    frames, patterns and ground truth, file for file and byte for byte. ``workers`` below 1 is an
    error naming it."""
    out, _ = demo
    from hw.simulate import simulate_views
    from sssjax.config import load_config

    config = load_config("paper:smoke")
    views = ["soap/back", "soap2/front"]
    with pytest.raises(ValueError, match=r"workers=0: expected an integer >= 1"):
        simulate_views(config, tmp_path / "bad", views=views, workers=0)
    assert not (tmp_path / "bad").exists()
    paths = simulate_views(config, tmp_path / "one", views=views, workers=1)
    for path in map(Path, paths):
        theirs = out / "sessions" / path.name
        mine = sorted(p.relative_to(path) for p in path.rglob("*") if p.is_file() and p.suffix != ".jsonl")
        assert len(mine) > 50
        for name in mine:  # the demo's folder holds its decodes beside them
            if name.name != "session.json":  # it records when the session was acquired
                assert (path / name).read_bytes() == (theirs / name).read_bytes(), (path.name, name)


def test_the_oracle_is_fitted_once_per_dataset_and_read_back(tmp_path, demo, monkeypatch, capsys):
    """The demo's evaluation kept each scored view's oracle fit in the dataset's ``oracle/``
    folder. A later evaluation (another report) reads it back instead of fitting again, with the
    same ceiling to the last bit; an unreadable file is fitted again and replaced (and the view's
    stale fits removed, not another view's whose name begins alike); a changed session
    file changes the key (so a stale fit is never read); a cache folder that cannot be written is
    skipped with a note naming it, and the fit is still returned."""
    import os

    import numpy as np

    import sssjax.jobs.evaluate as ev
    from sssjax.io.dataset import FootprintDataset
    from sssjax.io.session import Session

    out, _ = demo
    report = json.loads((out / "report" / "report.json").read_text())
    cache = out / "dataset" / "oracle"
    assert [p.name.split("-")[0] for p in sorted(cache.glob("*.npy"))] == sorted(
        v.replace("/", "_") for v, info in report["relit"].items() if "oracle" in info
    )
    real_fit = ev.oracle_coefficients

    def refit(*a, **k):
        raise AssertionError("the oracle was fitted again")

    monkeypatch.setattr(ev, "oracle_coefficients", refit)
    again = ev.run_evaluate(out / "run", tmp_path / "again", methods=("unet",), views=["soap/back"], progress=False)
    assert again["relit"]["soap/back"]["oracle"] == report["relit"]["soap/back"]["oracle"]
    (path,) = cache.glob("soap_back-*.npy")
    kept = np.load(path)
    path.write_bytes(b"not an array")
    stale, other = cache / "soap_back-0123.npy", cache / "soap_back-x-0123.npy"  # an old key; another view's
    for f in (stale, other):
        np.save(f, np.zeros(1))
    monkeypatch.setattr(ev, "oracle_coefficients", real_fit)
    third = ev.run_evaluate(out / "run", tmp_path / "third", methods=("unet",), views=["soap/back"], progress=False)
    assert "is unreadable" in capsys.readouterr().err
    assert third["relit"]["soap/back"]["oracle"] == report["relit"]["soap/back"]["oracle"]
    np.testing.assert_array_equal(np.load(path), kept)
    assert not stale.exists() and other.exists()  # the view's stale fit went, the other view's stayed
    other.unlink()
    ds = FootprintDataset(out / "dataset")
    v = next(v for v in ds.meta["views"] if v["name"] == "soap/back")
    session = Session(v["session"])
    args = (session, np.asarray(ds.basis(), np.float32), ds.meta["target_fit"])
    key = ev.oracle_key(*args, k=ds.k, light_frames="hf")
    assert ev.oracle_key(*args, k=ds.k, light_frames="psp") != key
    touched = session.root / "session.json"
    st = touched.stat()
    os.utime(touched, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert ev.oracle_key(*args, k=ds.k, light_frames="hf") != key
    os.utime(touched, ns=(st.st_atime_ns, st.st_mtime_ns))
    monkeypatch.setattr(ev, "oracle_coefficients", lambda *a, **k: kept)  # the real fit, read above
    blocked = tmp_path / "a_file"
    blocked.write_text("")
    got = ev.cached_oracle_coefficients(*args, k=ds.k, light_frames="hf", cache=blocked / "oracle", name="soap/back")
    np.testing.assert_array_equal(got, kept)
    assert f"the oracle's cache {blocked / 'oracle'} cannot be written" in capsys.readouterr().err
