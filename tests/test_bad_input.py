"""Bad input through the CLI: a clear error (exit 2, the file or argument named, no traceback),
and data already written is never lost (the audit of the failure modes a new user found)."""

from __future__ import annotations

import hashlib
import json
import re
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import ml_collections
import numpy as np
import pytest

from conftest import CHILD_TIMEOUT, smoke_train_config

REPO = Path(__file__).resolve().parents[1]


def cli(monkeypatch, capsys, *argv: str) -> tuple[int, str]:
    """Run ``sssjax ARGV`` in this process; returns (exit code, stderr)."""
    from sssjax.cli import main

    # JAX is already running here: keep main() from changing XLA_FLAGS for later subprocesses.
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1")
    try:
        code = main(list(argv))
    except SystemExit as e:  # argparse
        code = e.code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, err


def relight_cli(monkeypatch, capsys, run, session, patterns, out, *extra: str) -> tuple[int, str]:
    """``sssjax relight`` of ``patterns`` (one ``--pattern`` each) through :func:`cli`."""
    argv = ["relight", "--run", str(run), "--session", str(session), "--out", str(out)]
    for p in patterns:
        argv += ["--pattern", str(p)]
    return cli(monkeypatch, capsys, *argv, *extra)


def digest(folder: Path) -> dict[str, str]:
    """Every file's SHA-256 under ``folder`` (relative names)."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def crop_dataset(tmp_path_factory, full_dots_session):
    """A crop-target dataset of the smoke session (fast to rebuild), in its own folder."""
    from sssjax.jobs.extract import run_extract

    out = tmp_path_factory.mktemp("bad_input") / "ds"
    run_extract([str(full_dots_session)], str(out), k=16, dtype="float32", targets="crop", progress=False)
    return out


@pytest.fixture(scope="module")
def short_run(tmp_path_factory, smoke_dataset):
    """A 3-step training run saved every 2 steps (the last step is not a multiple of it)."""
    from sssjax.jobs.train import train_and_evaluate

    work = tmp_path_factory.mktemp("bad_input") / "run"
    cfg = smoke_train_config(
        smoke_dataset, train__steps=3, train__ckpt_every=2, train__eval_every=3, train__log_every=1
    )
    train_and_evaluate(cfg, work, progress=False)
    return work, cfg


# --- data loss ------------------------------------------------------------------------------


@pytest.mark.slow
def test_reextract_with_a_bad_dtype_keeps_the_dataset(monkeypatch, capsys, crop_dataset, full_dots_session):
    """`extract --dtype int8` into an existing dataset is refused by the argument parser and the
    dataset stays bit-identical."""
    before = digest(crop_dataset)
    code, err = cli(
        monkeypatch,
        capsys,
        "extract",
        "--session",
        str(full_dots_session),
        "--out",
        str(crop_dataset),
        "--dtype",
        "int8",
    )
    assert code == 2 and "--dtype" in err and "int8" in err
    assert digest(crop_dataset) == before


@pytest.mark.slow
def test_failed_reextract_keeps_the_dataset(monkeypatch, capsys, crop_dataset, tmp_path):
    """A re-extraction that fails part way (a session without dot frames) leaves the previous
    dataset loadable and bit-identical."""
    from hw.simulate import simulate
    from sssjax.io.dataset import FootprintDataset

    before = digest(crop_dataset)
    nodots = simulate(
        tmp_path / "nodots", preset="soap", view="back", size="smoke", dots=False, relight=(), progress=False
    )
    code, err = cli(
        monkeypatch, capsys, "extract", "--session", str(nodots), "--out", str(crop_dataset), "--targets", "crop"
    )
    assert code == 2 and str(nodots) in err
    assert digest(crop_dataset) == before
    assert len(FootprintDataset(crop_dataset)) > 0


def _limited(nbytes: int):
    """preexec_fn: a file-size limit of ``nbytes`` (``ulimit -f``), writes past it failing with
    EFBIG instead of SIGXFSZ: a full disk as far as this process's writes are concerned."""
    import resource

    def setup():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    return setup


def test_full_disk_during_reextract_keeps_the_dataset(crop_dataset, full_dots_session, tmp_path):
    """`extract` over a dataset with writes capped at 256 KiB (a file-size limit standing in for a
    full disk) exits 2 naming the folder and the size, with no traceback, no staging folder left
    and the previous dataset bit-identical."""
    ds = tmp_path / "ds"
    shutil.copytree(crop_dataset, ds)
    before = digest(ds)
    argv = [sys.executable, "-m", "sssjax.cli", "extract", "--session", str(full_dots_session), "--out", str(ds)]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    r = subprocess.run(
        argv + ["--targets", "crop"],
        env=env,
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT,
        preexec_fn=_limited(1 << 18),
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert str(ds) in r.stderr and "file-size limit" in r.stderr and "unchanged" in r.stderr, r.stderr
    assert digest(ds) == before and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_write_failure_inside_the_dataset_stage_keeps_the_dataset(
    monkeypatch, crop_dataset, full_dots_session, tmp_path
):
    """A disk that fills while the new dataset's arrays are reserved (the space check passed, then
    ENOSPC) is a DatasetError naming the folder; the stage is removed and the old dataset kept.
    The arrays' blocks are reserved before the memory maps are written, so this is an error, not
    the SIGBUS a write into a sparse map on a full disk would be."""
    import errno

    from sssjax.io import dataset as dataset_io
    from sssjax.io.dataset import DatasetError
    from sssjax.jobs.extract import run_extract

    ds = tmp_path / "ds"
    shutil.copytree(crop_dataset, ds)
    before = digest(ds)

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(dataset_io.os, "posix_fallocate", full)
    with pytest.raises(DatasetError, match=r"ds: writing the new dataset failed \(No space left on device"):
        run_extract([str(full_dots_session)], str(ds), k=16, dtype="float32", targets="crop", progress=False)
    assert digest(ds) == before and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_full_disk_before_a_checkpoint_stops_training_by_name(monkeypatch, short_run, tmp_path):
    """Resuming a run on a disk with no room for a checkpoint stops before the first step with a
    DiskSpaceError naming the checkpoints folder (it used to end in ~70 orbax writer-thread
    tracebacks); the checkpoints and logs stay bit-identical (config.json records the new step
    count, as every resume does)."""
    from sssjax.io.space import DiskSpaceError
    from sssjax.jobs.train import train_and_evaluate

    work, cfg = short_run
    run = tmp_path / "run"
    shutil.copytree(work, run)
    before = digest(run)
    cfg = ml_collections.ConfigDict(cfg.to_dict())
    cfg.train.steps = 5
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**12, 10**12 - 1000, 1000))
    with pytest.raises(DiskSpaceError, match=r"checkpoints: 0.00 GiB free, but a checkpoint take"):
        train_and_evaluate(cfg, run, progress=False)
    after = digest(run)
    assert {k: v for k, v in after.items() if k != "config.json"} == {
        k: v for k, v in before.items() if k != "config.json"
    }


def test_extract_refuses_a_folder_that_is_not_a_dataset(tmp_path, full_dots_session):
    """Extracting into a folder holding other files is refused (it would be replaced whole)."""
    from sssjax.io.dataset import DatasetError
    from sssjax.jobs.extract import run_extract

    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not a dataset folder"):
        run_extract([str(full_dots_session)], str(tmp_path), k=16, targets="crop", progress=False)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_dataset_is_read_from_previous_if_the_swap_was_interrupted(crop_dataset, tmp_path):
    """A process killed between the swap's two renames leaves the old dataset at .NAME.previous;
    loading NAME reads it from there."""
    from sssjax.io.dataset import FootprintDataset

    ds = tmp_path / "ds"
    shutil.copytree(crop_dataset, tmp_path / ".ds.previous")
    assert len(FootprintDataset(ds)) == len(FootprintDataset(crop_dataset))


@pytest.mark.slow
def test_sigkill_during_reextract_never_loses_the_dataset(crop_dataset, full_dots_session, tmp_path):
    """SIGKILL at 10 points of a re-extraction (spread over its run time): afterwards the folder
    always loads, and holds either the old dataset bit for bit or a complete new one."""
    from sssjax.io.dataset import FootprintDataset

    ds = tmp_path / "ds"
    shutil.copytree(crop_dataset, ds)
    before = digest(ds)
    argv = [
        sys.executable,
        "-m",
        "sssjax.cli",
        "extract",
        "--session",
        str(full_dots_session),
        "--out",
        str(ds),
        "--targets",
        "crop",
        "--dtype",
        "float32",
    ]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    t0 = time.time()
    subprocess.run(argv, env=env, check=True, capture_output=True, cwd=REPO, timeout=CHILD_TIMEOUT)
    full = time.time() - t0
    shutil.rmtree(ds)
    shutil.copytree(crop_dataset, ds)
    rng = np.random.default_rng(0)
    for delay in np.sort(rng.uniform(0.3, full, 10)):
        proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        loaded = FootprintDataset(ds)
        assert len(loaded) == len(FootprintDataset(crop_dataset))
        now = digest(loaded.root)
        assert now == before or set(now) == set(before), delay


@pytest.mark.slow
def test_resume_with_another_config_is_refused_and_keeps_the_run(short_run, tmp_path):
    """Resuming a run folder with another config is an error naming the differing field, and
    the run's config.json stays as it was (a later relight still loads it)."""
    from sssjax.jobs.train import train_and_evaluate

    work, cfg = short_run
    before = (work / "config.json").read_bytes()
    other = smoke_train_config(cfg.data.dataset, train__steps=3, train__ckpt_every=2, optim__lr=0.5)
    with pytest.raises(ValueError, match=r"optim\.lr"):
        train_and_evaluate(other, work, progress=False)
    assert (work / "config.json").read_bytes() == before


@pytest.mark.slow
def test_last_step_is_always_checkpointed(short_run):
    """3 steps with ckpt_every=2: the newest checkpoint is step 3, the step final_metrics.json reports."""
    from sssjax.io.run import checkpoint_manager

    work, _ = short_run
    assert checkpoint_manager(work, 1).latest_step() == 3


def test_a_tile_run_keeps_its_datasets_basis(short_run, smoke_dataset, tmp_path):
    """A tile run on consistent targets stores the dataset's basis beside its checkpoints, so its
    predictor (sssjax.io.run.for_run) relights it through the FFT operator even if the dataset
    is re-extracted; a tile run without basis.npy (crop targets, older runs) has no coefficient
    map and is streamed; a dense run without it is refused naming the file."""
    from sssjax.io.dataset import FootprintDataset
    from sssjax.io.run import for_run

    work, cfg = short_run
    np.testing.assert_array_equal(np.load(work / "basis.npy"), FootprintDataset(smoke_dataset).basis())
    np.testing.assert_array_equal(for_run(work, cfg).basis, np.load(work / "basis.npy"))
    bare = tmp_path / "bare"
    bare.mkdir()
    assert for_run(bare, cfg).basis is None
    assert for_run(bare, cfg).coefficients(None, {}, scale=1.0, batch=1) is None
    dense = ml_collections.ConfigDict(cfg.to_dict())
    dense.model.name, dense.model.norm = "dense_attention_unet", "layer"
    with pytest.raises(FileNotFoundError, match=r"bare/basis\.npy: missing"):
        for_run(bare, dense)


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_a_tile_run_relights_through_its_basis(short_run, full_dots_session, tmp_path):
    """`sssjax relight` of a tile run with a basis (the device-side coefficient map, then the FFT
    operator) writes finite images of the camera's size and scores the session's capture; with
    the run's config set to relight.refinement = "local" it relights through the gather form, its
    PSNR against the capture within 3 dB of the image-wide refinement's. The default ("auto") is
    the image-wide one on this small view, and the local one, to the last bit, once the view's
    box exceeds relight.image_max_pixels; relight.json records which ran."""
    from sssjax.jobs.relight import run_relight

    from sssjax.io.session import Session

    work = tmp_path / "run"  # a copy: relighting writes RUN/color, which other tests check is absent
    shutil.copytree(short_run[0], work)

    pattern = Path(full_dots_session) / Session(full_dots_session).select("relight")[0]["pattern"]
    report = run_relight(str(work), str(full_dots_session), [str(pattern)], str(tmp_path / "out"))
    from sssjax.io import images

    img = images.read_image(tmp_path / "out" / f"{pattern.stem}.exr")
    cam = json.loads((Path(full_dots_session) / "session.json").read_text())["camera"]
    assert img.shape == (cam["height"], cam["width"], 3) and np.isfinite(img).all() and img.max() > 0
    assert np.isfinite(report["patterns"][pattern.stem]["psnr"])
    # The run's config asks for the local refinement (sssjax.gather): the same verb relights through
    # the gather form, and scores the capture about as well as the image-wide refinement.
    stored = json.loads((work / "config.json").read_text())
    stored["relight"]["refinement"] = "local"
    (work / "config.json").write_text(json.dumps(stored))
    local = run_relight(str(work), str(full_dots_session), [str(pattern)], str(tmp_path / "out-local"))
    img = images.read_image(tmp_path / "out-local" / f"{pattern.stem}.exr")
    assert img.shape == (cam["height"], cam["width"], 3) and np.isfinite(img).all() and img.max() > 0
    assert abs(local["patterns"][pattern.stem]["psnr"] - report["patterns"][pattern.stem]["psnr"]) < 3.0
    assert (report["refinement"], local["refinement"]) == ("image", "local")
    stored["relight"].update(refinement="auto", image_max_pixels=1)
    (work / "config.json").write_text(json.dumps(stored))
    auto = run_relight(str(work), str(full_dots_session), [str(pattern)], str(tmp_path / "out-auto"))
    assert auto["refinement"] == "local"
    assert auto["patterns"][pattern.stem] == local["patterns"][pattern.stem]


def test_relight_refuses_two_patterns_of_one_name_and_bad_band_rows(
    monkeypatch, capsys, short_run, full_dots_session, tmp_path
):
    """Two patterns with the same file stem would overwrite each other: refused before any work,
    naming both files; --band-rows -3 is an error naming it; nothing is written."""
    from sssjax.io import images

    work, _ = short_run
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    pat = np.full((48, 48, 3), 0.5, np.float32)
    for d in ("a", "b"):
        images.write_image(tmp_path / d / "same.exr", pat)
    out = tmp_path / "out"
    same = [tmp_path / "a" / "same.exr", tmp_path / "b" / "same.exr"]
    code, err = relight_cli(monkeypatch, capsys, work, full_dots_session, same, out)
    assert code == 2 and "same name" in err and "a/same.exr" in err and "b/same.exr" in err
    code, err = relight_cli(monkeypatch, capsys, work, full_dots_session, same[:1], out, "--band-rows", "-3")
    assert code == 2 and "argument --band-rows: expected an integer >= 1, got -3" in err
    assert not out.exists() and not (work / "color").exists()


@pytest.mark.slow
def test_relight_refuses_non_finite_or_negative_patterns(monkeypatch, capsys, short_run, full_dots_session, tmp_path):
    """A pattern with NaN or negative values is an error naming the file."""
    from sssjax.io import images

    work, _ = short_run
    for name, val in (("nan", np.nan), ("neg", -0.2)):
        pat = np.full((48, 48, 3), 0.5, np.float32)
        pat[3, 4] = val
        images.write_image(tmp_path / f"{name}.exr", pat)
        code, err = relight_cli(
            monkeypatch, capsys, work, full_dots_session, [tmp_path / f"{name}.exr"], tmp_path / "out"
        )
        assert code == 2 and f"{name}.exr" in err, err


# --- silently wrong -------------------------------------------------------------------------


@pytest.mark.slow
def test_simulate_refuses_to_resume_into_another_object(tmp_path, monkeypatch, capsys):
    """Resuming `simulate` into a folder holding another object's session is refused, naming
    session.json and the differing setting."""
    from hw.simulate import simulate

    out = tmp_path / "s"
    with pytest.raises(Exception):
        simulate(out, preset="soap", view="front", size="smoke", relight=(), progress=False, fail_after=5)
    code, err = cli(monkeypatch, capsys, "simulate", "--object", "orange", "--size", "smoke", "--out", str(out))
    assert code == 2 and "session.json" in err and "orange" in err, err


def test_config_argument_typo_and_out_of_range_values(monkeypatch, capsys, tmp_path, smoke_dataset):
    """`paper.py:smoke,step=4` (a typo) names the unused argument; steps 0 or -1, a negative lr, an
    unknown learning-rate schedule and a negative warm-up name the config key; a config file with
    a syntax error names the file and line, one whose get_config raises any exception names the
    file (no traceback), and a JSON file (a run's config.json) is refused as no config file."""
    from sssjax.config import load_config
    from sssjax.train import validate_config

    with pytest.raises(ValueError, match=r"argument\(s\) step not used"):
        load_config(str(REPO / "experiments" / "paper.py") + ":smoke,step=4")
    for key, val, pat in (
        ("train__steps", -1, r"train\.steps=-1"),
        ("train__steps", 0, r"train\.steps=0: expected an integer >= 1"),
        ("optim__lr", -1e-3, r"optim\.lr=-0\.001"),
        ("train__log_every", 0, r"train\.log_every=0"),
        ("optim__schedule", "linear", r"optim\.schedule='linear': expected one of constant, cosine"),
        ("optim__warmup_steps", -5, r"optim\.warmup_steps=-5: expected an integer >= 0"),
    ):
        with pytest.raises(ValueError, match=pat):
            validate_config(smoke_train_config(smoke_dataset, **{key: val}))
    bad = tmp_path / "bad.py"
    bad.write_text("def get_config(arg=None):\n    return (\n")
    code, err = cli(monkeypatch, capsys, "train", "--config", str(bad), "--workdir", str(tmp_path / "w"))
    assert code == 2 and "bad.py" in err and "line" in err, err
    boom = tmp_path / "boom.py"
    boom.write_text("def get_config(arg=None):\n    raise RuntimeError('boom')\n")
    code, err = cli(monkeypatch, capsys, "train", "--config", str(boom), "--workdir", str(tmp_path / "w"))
    assert code == 2 and "boom.py" in err and "RuntimeError: boom" in err, err
    record = tmp_path / "config.json"  # a run folder's record of its config, passed as one
    record.write_text("{}\n")
    code, err = cli(monkeypatch, capsys, "train", "--config", str(record), "--workdir", str(tmp_path / "w"))
    assert code == 2 and "config.json: not a config file" in err and "get_config" in err, err
    assert not (tmp_path / "w").exists()


def test_adapt_cli_names_the_bad_argument(monkeypatch, capsys, tmp_path):
    """`sssjax adapt` reports bad input as exit 2 naming it, without a traceback: a --run folder
    without config.json, a negative --steps, a non-positive --lr, and the source run as --out
    (its checkpoints would be overwritten); nothing is written to --out."""
    run, out = tmp_path / "notarun", tmp_path / "out"
    run.mkdir()
    base = ["adapt", "--run", str(run), "--session", str(tmp_path / "s"), "--out", str(out)]
    for extra, pat in (
        ((), f"{run / 'config.json'}: missing"),
        (("--steps", "-1"), "argument --steps: expected an integer >= 0, got -1"),
        (("--lr", "0"), "argument --lr: expected a positive finite number"),
    ):
        code, err = cli(monkeypatch, capsys, *base, *extra)
        assert code == 2 and f"sssjax adapt: error: {pat}" in err, err
    code, err = cli(monkeypatch, capsys, *base[:5], "--out", str(run))
    assert code == 2 and "is the source run folder" in err, err
    assert not out.exists()


def test_malformed_session_json_names_the_file(tmp_path, full_dots_session):
    """session.json that is a list, or has white_level null / black_level "abc", is an error
    naming the file and the field."""
    from sssjax.io.session import Session, SessionError

    meta = json.loads((Path(full_dots_session) / "session.json").read_text())
    for name, text in (
        ("list", "[1, 2]"),
        ("null", json.dumps(dict(meta, camera=dict(meta["camera"], white_level=None)))),
        ("abc", json.dumps(dict(meta, camera=dict(meta["camera"], black_level="abc")))),
    ):
        s = tmp_path / name
        shutil.copytree(full_dots_session, s)
        (s / "session.json").write_text(text)
        with pytest.raises(SessionError, match=r"session\.json"):
            Session(s)


def test_malformed_frame_lines_name_the_line(tmp_path, full_dots_session):
    """A psp line whose period is null, a NaN step, a step outside 0..steps-1 or a non-integer steps
    is an error naming frames.jsonl's line and the key (it used to end in a TypeError traceback)."""
    from sssjax.io.session import Session, SessionError

    lines = (Path(full_dots_session) / "frames.jsonl").read_text().splitlines()
    i = next(n for n, line in enumerate(lines) if json.loads(line).get("sequence") == "psp")
    for name, change, match in (
        ("period", {"period": None}, "period must be a finite non-negative number, got None"),
        ("nan", {"step": float("nan")}, "step must be a finite non-negative integer, got nan"),
        ("step", {"step": 7}, "0 <= step < steps"),
        ("steps", {"steps": "3"}, "steps must be a finite non-negative integer"),
    ):
        s = tmp_path / name
        shutil.copytree(full_dots_session, s)
        bad = list(lines)
        bad[i] = json.dumps(dict(json.loads(lines[i]), **change))
        (s / "frames.jsonl").write_text("\n".join(bad) + "\n")
        with pytest.raises(SessionError, match=rf"frames\.jsonl:{i + 1}: .*{match}"):
            Session(s)


def test_malformed_dataset_json_names_the_file(crop_dataset, tmp_path):
    """dataset.json that is a list or not JSON at all is a DatasetError naming it (a list used to
    end in an AttributeError traceback)."""
    from sssjax.io.dataset import DatasetError, FootprintDataset

    for name, text in (("list", "[1, 2]"), ("garbage", "{not json")):
        ds = tmp_path / name
        shutil.copytree(crop_dataset, ds)
        (ds / "dataset.json").write_text(text)
        with pytest.raises(DatasetError, match=r"dataset\.json: (expected a JSON object|not valid JSON)"):
            FootprintDataset(ds)


def test_unwritable_output_is_a_clear_error(monkeypatch, capsys, full_dots_session, tmp_path):
    """An --out that is an existing file gives exit 2 naming it, not a traceback."""
    target = tmp_path / "file"
    target.write_text("x")
    code, err = cli(monkeypatch, capsys, "decode", str(full_dots_session), "--out", str(target))
    assert code == 2 and str(target) in err, err


def _copy_session(src, dst):
    shutil.copytree(src, dst)
    return dst, [json.loads(line) for line in (Path(dst) / "frames.jsonl").read_text().splitlines() if line.strip()]


def test_frames_of_another_type_or_range_are_errors(full_dots_session, tmp_path):
    """A uint8 frame in a 12-bit session, a bool frame, and float frames in sensor units (not
    [0, 1]) are errors naming the file, not frames that decode to a collapsed valid area."""
    from sssjax.io.session import Session, SessionError

    s, recs = _copy_session(full_dots_session, tmp_path / "s")
    rec = next(r for r in recs if r["sequence"] == "psp")
    session = Session(s)
    h, w = session.camera_shape
    for name, arr, pat in (
        ("u8", np.full((h, w), 100, np.uint8), "cannot hold"),
        ("bool", np.ones((h, w), bool), "type bool"),
        ("float", np.full((h, w), 300.0, np.float32), r"float frames hold normalised values"),
    ):
        path = s / f"{name}.npy"
        np.save(path, arr)
        with pytest.raises(SessionError, match=pat):
            session.read(dict(rec, file=f"{name}.npy"))


def test_relight_pattern_path_may_not_leave_the_session(full_dots_session, tmp_path):
    """A relight line whose pattern path climbs out of the session (../../x.png) is refused when
    the session is opened, naming frames.jsonl and the path."""
    from sssjax.io.session import Session, SessionError

    s, recs = _copy_session(full_dots_session, tmp_path / "s")
    lines = []
    for r in recs:
        if r.get("sequence") == "relight":
            r = dict(r, pattern="../../outside.exr")
        lines.append(json.dumps(r))
    (s / "frames.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError, match=r"frames\.jsonl.*pattern '\.\./\.\./outside\.exr'"):
        Session(s)


def test_writer_never_writes_through_a_planted_symlink(tmp_path):
    """A symlink planted at a frame's temporary name, or a frame folder that links outside the
    session, is refused; the file outside stays untouched."""
    from sssjax.io.session import SessionError, SessionWriter

    meta = {"camera": {"height": 4, "width": 4, "cfa": None}, "projector": {"height": 4, "width": 4}}
    writer = SessionWriter(tmp_path / "s", meta)
    outside = tmp_path / "outside.npy"
    outside.write_bytes(b"precious")
    (tmp_path / "s" / "black").mkdir()
    (tmp_path / "s" / "black" / "0000.partial.npy").symlink_to(outside)
    with pytest.raises(SessionError, match="symbolic link"):
        writer.write_frame({"sequence": "black", "file": "black/0000.npy"}, np.zeros((4, 4, 3), np.float32))
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "s" / "dots").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(SessionError, match="outside"):
        writer.write_frame({"sequence": "black", "file": "dots/0001.npy"}, np.zeros((4, 4, 3), np.float32))
    assert outside.read_bytes() == b"precious" and not list((tmp_path / "elsewhere").iterdir())


def test_decoding_a_dark_or_noise_session_says_why(monkeypatch, capsys, full_dots_session, tmp_path):
    """A session whose fringe frames are all black, or pure noise, decodes (almost) no pixel:
    exit 2 with the reason (dark frames; fringe periods that disagree), and no decode folder."""
    from sssjax.io import images

    rng = np.random.default_rng(0)
    for kind, reason in (("dark", "dark"), ("noise", "fringe periods disagree")):
        s, recs = _copy_session(full_dots_session, tmp_path / kind)
        cam = json.loads((s / "session.json").read_text())["camera"]
        shape, lo, hi = (cam["height"], cam["width"]), cam["black_level"], cam["white_level"]
        for r in recs:
            if r["sequence"] == "psp":
                img = np.full(shape, lo) if kind == "dark" else rng.integers(lo, (lo + hi) // 2, shape)
                images.write_image(s / r["file"], img.astype(np.uint16))
        code, err = cli(monkeypatch, capsys, "decode", str(s), "--out", str(tmp_path / f"dec-{kind}"))
        assert code == 2 and reason in err and "not a usable decode" in err, err
        assert not (tmp_path / f"dec-{kind}").exists()


def test_a_dataset_moved_with_its_sessions_finds_them(crop_dataset, full_dots_session, tmp_path):
    """dataset.json records each session's path relative to the dataset too: a dataset copied
    elsewhere together with its sessions (the recorded absolute path gone) opens them there."""
    from sssjax.io.dataset import FootprintDataset

    moved = tmp_path / "moved"
    shutil.copytree(full_dots_session, moved / "sessions" / "soap")
    shutil.copytree(crop_dataset, moved / "dataset")
    meta = json.loads((moved / "dataset" / "dataset.json").read_text())
    assert meta["views"][0]["session_relative"]  # written by extract
    meta["views"][0].update(session=str(tmp_path / "gone"), session_relative="../sessions/soap")
    (moved / "dataset" / "dataset.json").write_text(json.dumps(meta))
    assert FootprintDataset(moved / "dataset").meta["views"][0]["session"] == str(
        (moved / "sessions" / "soap").resolve()
    )


def test_dot_lines_with_a_repeated_or_outside_shift_are_refused(full_dots_session, tmp_path):
    """Two dot frames with the same shift, or a shift outside the grid, are errors naming
    frames.jsonl and the shift (they would pick a wrong frame or drop tiles)."""
    from sssjax.io.session import Session, SessionError

    for name, change, pat in (
        ("repeat", lambda d: [d[0], dict(d[1], shift=d[0]["shift"])], "same shift"),
        ("outside", lambda d: [dict(d[0], shift=[0, 99])], "outside the grid"),
    ):
        s, recs = _copy_session(full_dots_session, tmp_path / name)
        dots = [r for r in recs if r["sequence"] == "dots"]
        new = change(dots)
        others = [r for r in recs if r["sequence"] != "dots"]
        (s / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in others + new + dots[len(new) :]))
        with pytest.raises(SessionError, match=rf"frames\.jsonl.*{pat}"):
            Session(s)


def test_dataset_whose_k_does_not_match_its_arrays_is_refused(crop_dataset, tmp_path):
    """dataset.json's k must match the tile arrays (else training and relighting use a wrong K)."""
    from sssjax.io.dataset import DatasetError, FootprintDataset

    ds = tmp_path / "ds"
    shutil.copytree(crop_dataset, ds)
    meta = json.loads((ds / "dataset.json").read_text())
    (ds / "dataset.json").write_text(json.dumps(dict(meta, k=8)))
    with pytest.raises(DatasetError, match=r"inputs\.npy: tiles of 16x16, dataset\.json says k=8"):
        FootprintDataset(ds)


def test_extract_with_a_bad_k_names_it(monkeypatch, capsys, full_dots_session, tmp_path):
    """`extract --k 0` or `--k -1` is an error about K, before any work."""
    for k in ("0", "-1"):
        code, err = cli(
            monkeypatch, capsys, "extract", "--session", str(full_dots_session), "--out", str(tmp_path / "ds"), "--k", k
        )
        assert code == 2 and "argument --k" in err and "tile size K" in err and repr(k) in err, err


def test_extract_with_a_bad_light_demosaic_names_it(monkeypatch, capsys, full_dots_session, tmp_path):
    """`extract --light-demosaic hue` is an error naming the flag and the choices, and writes no
    dataset."""
    out = tmp_path / "ds"
    argv = ["extract", f"--session={full_dots_session}", f"--out={out}", "--light-demosaic=hue"]
    code, err = cli(monkeypatch, capsys, *argv)
    assert code != 0 and "--light-demosaic='hue'" in err and "constant_hue" in err, err
    assert not (out / "dataset.json").exists()


def test_decode_is_kept_and_redone_when_a_frame_changes(full_dots_session, tmp_path):
    """decode_session keeps its result in SESSION/decoded/: a second call reads it back equal
    (bit for bit); rewriting a PSP frame or asking another threshold decodes afresh; a damaged
    cache file is decoded again, not trusted."""
    from sssjax.io import images
    from sssjax.io.session import Session
    from sssjax.jobs.decode import DecodeConfig, cache_key, decode_session

    s, recs = _copy_session(full_dots_session, tmp_path / "s")
    session = Session(s)
    first = decode_session(session, cache=False)
    kept = decode_session(session)
    again = decode_session(session)
    for name in ("correspondence", "mask", "object_mask", "direct", "global_"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
    assert (s / "decoded" / f"{cache_key(session, DecodeConfig())}.npz").is_file()
    assert cache_key(session, DecodeConfig(min_modulation=0.02)) != cache_key(session, DecodeConfig())
    rec = next(r for r in recs if r["sequence"] == "psp")
    old = cache_key(session, DecodeConfig())
    time.sleep(0.01)
    images.write_image(s / rec["file"], images.read_image(s / rec["file"]))
    assert cache_key(session, DecodeConfig()) != old
    (s / "decoded" / f"{cache_key(session, DecodeConfig())}.npz").write_bytes(b"damaged")
    np.testing.assert_array_equal(decode_session(session).mask, kept.mask)


def test_dense_model_on_crop_targets_is_a_clear_error(tmp_path, crop_dataset):
    """Training the dense predictor on a crop-target dataset (no coefficient maps) stops before
    anything is written, naming the missing file and the tile model that trains on crop targets."""
    from sssjax.io.dataset import DatasetError
    from sssjax.jobs.train import train_and_evaluate

    cfg = smoke_train_config(crop_dataset, train__steps=2)
    cfg.model.name, cfg.model.norm = "dense_attention_unet", "layer"
    with pytest.raises(DatasetError, match=r"dense_inputs\.npy: missing.*crop targets.*attention_unet"):
        train_and_evaluate(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "config.json").exists()


# --- outputs never inside a session; one file per frame line ---------------------------------


def test_relight_into_the_session_folder_is_refused_and_keeps_its_frames(
    monkeypatch, capsys, short_run, full_dots_session, tmp_path
):
    """``relight --out S/relight`` (where the session keeps its raw relight captures, which share
    the relit images' names) is refused before any work and the session is byte-identical; so is
    every other verb's output inside a session, except decode's ``S/decoded``."""
    from sssjax.io.session import refuse_output_in_session

    work, _ = short_run
    s, _ = _copy_session(full_dots_session, tmp_path / "s")
    before = digest(s)
    pattern = s / "patterns" / "gradient.exr"
    assert pattern.is_file()
    code, err = relight_cli(monkeypatch, capsys, work, s, [pattern], s / "relight")
    assert code == 2 and "--out" in err and "inside the capture session" in err, err
    assert digest(s) == before
    for argv in (
        ["evaluate", "--run", str(work), "--out", str(s / "eval")],
        ["extract", "--session", str(s), "--out", str(s / "dataset")],
        ["decode", str(s), "--out", str(s / "relight")],
    ):
        code, err = cli(monkeypatch, capsys, *argv)
        assert code == 2 and "inside the capture session" in err, (argv, err)
    assert digest(s) == before
    refuse_output_in_session(s / "decoded" / "x", "--out", allow="decoded")  # decode's own folder
    refuse_output_in_session(tmp_path / "elsewhere", "--out")
    with pytest.raises(ValueError, match="--workdir .*inside the capture session"):
        refuse_output_in_session(s / "gt" / "run", "--workdir")


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_relight_never_overwrites_a_file_it_did_not_write(monkeypatch, capsys, short_run, full_dots_session, tmp_path):
    """A file of the relit images' names that an earlier relight did not write (listed in its
    relight.json) is refused, naming the file, and kept; a folder a relight wrote is relit again."""
    from sssjax.io import images

    work, _ = short_run
    pat = tmp_path / "gradient.exr"
    images.write_image(pat, np.full((48, 48, 3), 0.5, np.float32))
    out = tmp_path / "out"
    out.mkdir()
    (out / "gradient.png").write_bytes(b"mine")
    code, err = relight_cli(monkeypatch, capsys, work, full_dots_session, [pat], out)
    assert code == 2 and "gradient.png exists and was not written by sssjax relight" in err, err
    assert (out / "gradient.png").read_bytes() == b"mine"
    (out / "gradient.png").unlink()
    for _ in range(2):  # the second relight overwrites only what the first wrote
        code, err = relight_cli(monkeypatch, capsys, work, full_dots_session, [pat], out)
        assert code == 0, err
    listed = json.loads((out / "relight.json").read_text())["files"]
    assert {"gradient.exr", "gradient.png", "relight.json", "color_matrix.json"} <= set(listed)


def test_two_frame_lines_naming_one_file_or_a_line_without_sequence_are_refused(full_dots_session, tmp_path):
    """A PSP step-1 line pointing at step 0's image file is an error naming both lines (it used to
    decode to 42.7 % valid with no reason given); a line without ``sequence`` is an error naming the
    line and the missing key, not a complaint about the PSP schedule."""
    from sssjax.io.session import Session, SessionError

    s, recs = _copy_session(full_dots_session, tmp_path / "dup")
    i0 = next(n for n, r in enumerate(recs) if r["sequence"] == "psp" and r["step"] == 0)
    i1 = next(n for n, r in enumerate(recs) if r["sequence"] == "psp" and r["step"] == 1)
    bad = [dict(r) for r in recs]
    bad[i1]["file"] = "./" + bad[i0]["file"]
    (s / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in bad))
    with pytest.raises(SessionError, match=rf"lines {i0 + 1} and {i1 + 1} name the same image file"):
        Session(s)
    bad = [dict(r) for r in recs]
    del bad[i1]["sequence"]
    (s / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in bad))
    with pytest.raises(SessionError, match=rf"frames\.jsonl:{i1 + 1}: frame .* has no 'sequence'"):
        Session(s)


@pytest.mark.parametrize("value", ["nan", "-0.1", "2"])
def test_decode_with_a_bad_min_modulation_names_it_before_decoding(
    monkeypatch, capsys, full_dots_session, tmp_path, value
):
    """``decode --min-modulation nan`` (or outside [0, 1]) is an error naming the flag before any
    decoding (it used to be reported after decoding as 'no projector light reaches the object'),
    and nothing is written."""
    code, err = cli(
        monkeypatch, capsys, "decode", str(full_dots_session), "--out", str(tmp_path / "d"), "--min-modulation", value
    )
    assert code == 2 and f"--min-modulation {float(value)!r}" in err and "expected a number from 0 to 1" in err, err
    assert not (tmp_path / "d").exists()


@pytest.mark.slow  # over 10 s: `make test-fast` leaves it out
def test_extract_without_colour_flats_warns_that_unmixing_is_off(full_dots_session, tmp_path, capsys):
    """A session without the R/G/B calibration frames cannot have its cross-talk undone although
    ``target_fit.unmix`` is true: the fit says so on stderr, naming the session (it used to turn
    unmixing off silently)."""
    from conftest import filtered_session
    from sssjax.dotfit import TargetFitConfig
    from sssjax.io.session import Session
    from sssjax.jobs.extract import extract_session, fit_consistent

    s = Session(filtered_session(Path(full_dots_session), tmp_path / "nocalib", drop=("calib",)))
    from sssjax.basis import fit_basis

    part = extract_session(s, k=16)
    basis = fit_basis(part["targets"], 2, deltas=1)
    capsys.readouterr()
    fit_consistent(s, part, basis, k=16, config=TargetFitConfig(iterations=1, gain_iterations=1))
    err = capsys.readouterr().err
    assert "no red, green and blue calibration frames" in err and str(s.root) in err, err


def test_a_config_k_that_disagrees_with_the_dataset_is_an_error_naming_both(smoke_dataset, tmp_path):
    """``--config.data.k=7`` on a K = 16 dataset is refused before training, naming the key, both
    values and the dataset (it used to train at 16 and record 7); nothing is checkpointed."""
    from sssjax.jobs.train import train_and_evaluate

    cfg = smoke_train_config(smoke_dataset, train__steps=1)
    cfg.data.k = 7
    with pytest.raises(ValueError, match=r"config data.k=7 but the dataset .* was extracted with k=16"):
        train_and_evaluate(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "checkpoints").exists()


# --- interrupts -------------------------------------------------------------------------------


@pytest.mark.parametrize("how", ["keyboard", "sigterm"])
def test_an_interrupted_verb_says_what_was_kept_and_exits_130(monkeypatch, capsys, how):
    """Ctrl-C (KeyboardInterrupt) or SIGTERM during a verb ends it with one line saying what was
    kept and how to resume, exit code 130 and no traceback."""
    from sssjax import cli as cli_lib

    def interrupted(args):
        if how == "keyboard":
            raise KeyboardInterrupt
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises before this ends
        raise AssertionError("SIGTERM did not interrupt the verb")

    def add_train(sub):  # the train verb's arguments, running `interrupted`
        p = sub.add_parser("train")
        p.add_argument("--config")
        p.add_argument("--workdir")
        p.set_defaults(func=interrupted)

    monkeypatch.setattr(cli_lib, "_add_train", add_train)
    code, err = cli(monkeypatch, capsys, "train", "--config", "paper:smoke", "--workdir", "x")
    assert code == 130, err
    assert err.strip().splitlines() == [
        "sssjax train: interrupted; the run keeps its last checkpoint; rerun the same command to resume from it"
    ]
    assert signal.getsignal(signal.SIGTERM) is not cli_lib._raise_interrupt  # restored after the verb


def test_a_resumed_run_drops_the_interrupted_save_and_the_replayed_metric_rows(short_run, tmp_path):
    """After an interrupt, a run folder may hold a half-written checkpoint folder
    (``N.orbax-checkpoint-tmp-*``) and metric rows of steps after its last checkpoint; resuming
    removes the former and replaces the latter, so every (step, split) row appears once."""
    from sssjax.io.run import read_metrics
    from sssjax.jobs.train import train_and_evaluate

    work, cfg = short_run
    run = tmp_path / "run"
    shutil.copytree(work, run)
    (run / "checkpoints" / "4.orbax-checkpoint-tmp-1234").mkdir()
    with open(run / "metrics.jsonl", "a") as f:  # what steps 4-5 logged before the interrupt
        for step in (4, 5):
            f.write(json.dumps({"step": step, "split": "train", "loss": 1.0}) + "\n")
    more = smoke_train_config(cfg.data.dataset, train__steps=5, train__ckpt_every=2, train__eval_every=3)
    more.train.log_every = 1
    train_and_evaluate(more, run, progress=False)
    assert not list((run / "checkpoints").glob("*orbax-checkpoint-tmp*"))
    rows = [(r["step"], r["split"]) for r in read_metrics(run)]
    assert len(rows) == len(set(rows)), rows
    assert all(r["loss"] != 1.0 for r in read_metrics(run) if r["split"] == "train" and r["step"] in (4, 5))


def test_a_resume_after_editing_config_json_is_refused_by_the_checkpoints_record(short_run, tmp_path):
    """Editing the run's config.json (the learning rate) and resuming with a matching
    ``--config.optim.lr`` used to pass the check against config.json; the fingerprint recorded
    beside each checkpoint (checkpoints/provenance.json) refuses it, naming the checkpoint, and
    the unedited config still resumes."""
    from sssjax.io.run import config_fingerprint
    from sssjax.jobs.train import train_and_evaluate

    work, cfg = short_run
    run = tmp_path / "run"
    shutil.copytree(work, run)
    rec = json.loads((run / "checkpoints" / "provenance.json").read_text())
    assert rec["3"] == config_fingerprint(cfg)
    edited = json.loads((run / "config.json").read_text())
    edited["optim"]["lr"] = 0.5
    (run / "config.json").write_text(json.dumps(edited))
    other = smoke_train_config(cfg.data.dataset, train__steps=4, train__ckpt_every=2, optim__lr=0.5)
    other.train.eval_every, other.train.log_every = cfg.train.eval_every, cfg.train.log_every
    with pytest.raises(ValueError, match=r"checkpoint 3 was trained with another config .* was config.json edited"):
        train_and_evaluate(other, run, progress=False)
    (run / "config.json").write_text((work / "config.json").read_text())
    same = smoke_train_config(cfg.data.dataset, train__steps=4, train__ckpt_every=2)
    same.train.eval_every, same.train.log_every = cfg.train.eval_every, cfg.train.log_every
    train_and_evaluate(same, run, progress=False)
    assert "4" in json.loads((run / "checkpoints" / "provenance.json").read_text())


def test_a_run_resumes_under_other_relight_settings_and_old_records(short_run, tmp_path):
    """The relight and evaluation settings are not read by the training, so a resume may change
    them (a run trained before a change of their defaults resumes under the new base config) and
    config.json then holds the new ones; a run whose config.json lacks a relight key and whose
    provenance record was written with the fingerprint of that time (every field but the step
    counts and intervals) resumes too, while the same old record still refuses an edited
    training field."""
    import hashlib

    from sssjax.io.run import _resolved_flat, resumable
    from sssjax.jobs.train import train_and_evaluate

    work, cfg = short_run
    run = tmp_path / "run"
    shutil.copytree(work, run)

    def resume(steps, **over):
        c = smoke_train_config(cfg.data.dataset, train__steps=steps, train__ckpt_every=2, **over)
        c.train.eval_every, c.train.log_every = cfg.train.eval_every, cfg.train.log_every
        return c

    assert resumable("relight.iterations") and resumable("eval.workers") and not resumable("optim.lr")
    other = resume(4, relight__iterations=3, relight__refinement="local", eval__workers=1)
    train_and_evaluate(other, run, progress=False)
    written = json.loads((run / "config.json").read_text())
    assert (written["relight"]["iterations"], written["relight"]["refinement"]) == (3, "local")

    # A run from before: no relight.iterations in its config.json, fingerprints of that time.
    old = tmp_path / "old"
    shutil.copytree(work, old)
    trained = json.loads((old / "config.json").read_text())
    del trained["relight"]["iterations"]
    (old / "config.json").write_text(json.dumps(trained))
    legacy = ("train.steps", "train.epochs", "train.log_every", "train.eval_every", "train.ckpt_every")
    flat = {k: v for k, v in _resolved_flat(trained).items() if k not in legacy + ("eval.max_samples",)}
    fp = hashlib.sha256(json.dumps(flat, sort_keys=True, default=str).encode()).hexdigest()[:16]
    (old / "checkpoints" / "provenance.json").write_text(json.dumps({"2": fp, "3": fp}))
    train_and_evaluate(resume(4), old, progress=False)
    assert "4" in json.loads((old / "checkpoints" / "provenance.json").read_text())

    edited = tmp_path / "edited"
    shutil.copytree(work, edited)
    (edited / "checkpoints" / "provenance.json").write_text(json.dumps({"2": fp, "3": fp}))
    trained["optim"]["lr"] = 0.5
    (edited / "config.json").write_text(json.dumps(trained))
    with pytest.raises(ValueError, match=r"checkpoint 3 was trained with another config .* was config.json edited"):
        train_and_evaluate(resume(4, optim__lr=0.5), edited, progress=False)


def test_nan_in_a_datasets_arrays_is_found_when_it_is_opened(crop_dataset, tmp_path):
    """A NaN in a dataset's inputs (or targets) is an error naming the array's file and NaN when the
    dataset is opened (it used to surface ten training steps in without naming either)."""
    from sssjax.io.dataset import DatasetError, FootprintDataset

    for name in ("inputs", "targets"):
        ds = tmp_path / name
        shutil.copytree(crop_dataset, ds)
        arr = np.load(ds / f"{name}.npy")
        arr[len(arr) - 1, 0, 0, 0] = np.nan
        np.save(ds / f"{name}.npy", arr)
        with pytest.raises(DatasetError, match=rf"{name}\.npy: NaN values \(row {len(arr) - 1} among them\)"):
            FootprintDataset(ds)


def test_relight_checks_its_patterns_before_loading_the_run(
    monkeypatch, capsys, short_run, full_dots_session, tmp_path
):
    """A directory or a missing file given as ``--pattern`` is named as such before the run's
    checkpoint is restored (the checkpoints are removed from a copy of the run, so a later check
    would fail on them instead)."""
    work, _ = short_run
    run = tmp_path / "run"
    shutil.copytree(work, run, ignore=shutil.ignore_patterns("checkpoints"))
    (tmp_path / "pats").mkdir()
    for pattern, match in (
        (tmp_path / "pats", "a directory; a pattern is an image file"),
        (tmp_path / "no.exr", "no such pattern file"),
    ):
        code, err = relight_cli(monkeypatch, capsys, run, full_dots_session, [pattern], tmp_path / "out")
        assert code == 2 and str(pattern) in err and match in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["decode", "S", "--out", "O", "--median", "4"], "--median"),
        (["decode", "S", "--out", "O", "--demosaic", "foo"], "--demosaic"),
        (["extract", "--session", "S", "--out", "O", "--median", "-1"], "--median"),
        (["extract", "--session", "S", "--out", "O", "--demosaic", "menon"], "--demosaic"),
        (["adapt", "--run", "R", "--session", "S", "--out", "O", "--steps", "-3"], "--steps"),
        (["adapt", "--run", "R", "--session", "S", "--out", "O", "--lr", "nan"], "--lr"),
        (["adapt", "--run", "R", "--session", "S", "--out", "O", "--crop", "0"], "--crop"),
        (
            ["relight", "--run", "R", "--session", "S", "--pattern", "p.png", "--out", "O", "--band-rows", "0"],
            "--band-rows",
        ),
        (["simulate", "--object", "soap", "--out", "O", "--spp", "0"], "--spp"),
        (["simulate", "--object", "soap", "--out", "O", "--dot-stride", "0"], "--dot-stride"),
        (["simulate", "--renderer", "blender", "--object", "soap", "--out", "O"], "--renderer"),
    ],
)
def test_a_bad_flag_value_is_named_as_the_flag_before_any_work(monkeypatch, capsys, tmp_path, argv, flag):
    """A bad value of a flag is reported as ``argument --flag`` (not an internal parameter such as
    ``median_size``), by the parser, before any folder is read or written (the folders named
    here do not exist)."""
    monkeypatch.chdir(tmp_path)
    code, err = cli(monkeypatch, capsys, *argv)
    assert code == 2 and f"argument {flag}:" in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("flag", [("--spp", "8"), ("--paths", "common")])
def test_sample_counts_on_the_virtual_renderer_are_refused_before_any_work(monkeypatch, capsys, tmp_path, flag):
    """``--spp`` / ``--truth-spp`` / ``--paths`` belong to ``--renderer mitsuba``; given to the
    virtual rig they are an error naming the flags, and no session folder is created."""
    monkeypatch.chdir(tmp_path)
    code, err = cli(monkeypatch, capsys, "simulate", "--object", "soap", "--out", "S", "--smoke", *flag)
    assert code == 2 and "--spp, --truth-spp and --paths apply to --renderer mitsuba only" in err, err
    assert list(tmp_path.iterdir()) == []


def test_decode_never_overwrites_a_file_it_did_not_write(monkeypatch, capsys, full_dots_session, tmp_path):
    """``decode --out`` into a folder holding a file of the name decode writes (here a
    ``decode.json`` and a ``mask.png`` of the user's) is an error naming that file, raised before
    decoding, and the file is unchanged; decoding twice into a folder decode wrote works (its
    manifest lists the files), and other files there are kept."""
    from sssjax.io.outputs import MANIFEST

    for name in ("decode.json", "mask.png"):
        out = tmp_path / name.replace(".", "_")
        out.mkdir()
        (out / name).write_bytes(b"precious")
        code, err = cli(monkeypatch, capsys, "decode", str(full_dots_session), "--out", str(out))
        assert code == 2 and f"{out / name} exists and was not written by `sssjax decode`" in err, err
        assert (out / name).read_bytes() == b"precious" and sorted(p.name for p in out.iterdir()) == [name]
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    for _ in range(2):
        code, err = cli(monkeypatch, capsys, "decode", str(full_dots_session), "--out", str(out))
        assert code == 0, err
    assert (out / "notes.txt").read_text() == "mine"
    assert "decode.json" in json.loads((out / MANIFEST).read_text())["files"]


def test_train_evaluate_and_adapt_never_overwrite_files_they_did_not_write(smoke_dataset, tmp_path):
    """A train ``--workdir``, an evaluate ``--out`` or an adapt ``--out`` holding a file of a name
    the verb writes (config.json, report.json, adapt.json), not written by that verb, is an error
    naming the file, before any work; the file is unchanged. A folder another verb wrote (a
    training run as evaluate's ``--out``) is refused naming that verb."""
    from sssjax.io.outputs import OutputError
    from sssjax.jobs.adapt import run_adapt
    from sssjax.jobs.evaluate import run_evaluate
    from sssjax.jobs.train import train_and_evaluate

    cases = [
        ("config.json", lambda out: train_and_evaluate(smoke_train_config(smoke_dataset), out, progress=False)),
        ("report.json", lambda out: run_evaluate(tmp_path / "no-run", out, progress=False)),
        (
            "adapt.json",
            lambda out: run_adapt(str(tmp_path / "no-run"), str(tmp_path / "no-session"), str(out), steps=1, lr=1e-4),
        ),
    ]
    for name, verb in cases:
        out = tmp_path / f"out_{name}"
        out.mkdir()
        (out / name).write_text("precious")
        with pytest.raises(OutputError, match=f"{out / name} exists and was not written by"):
            verb(out)
        assert (out / name).read_text() == "precious" and [p.name for p in out.iterdir()] == [name]
    run = tmp_path / "run"
    run.mkdir()
    (run / ".sssjax-outputs.json").write_text(json.dumps({"verb": "train", "files": ["config.json"]}))
    with pytest.raises(OutputError, match="written by `sssjax train`"):
        run_evaluate(tmp_path / "no-run", run, progress=False)


def test_extract_never_replaces_a_folder_whose_dataset_json_it_did_not_write(full_dots_session, tmp_path):
    """Extracting into a folder whose only file is a ``dataset.json`` of the user's (a dataset
    file name, but not an sssjax dataset) is refused before the fit, and the file is kept (the
    swap used to replace the folder whole)."""
    from sssjax.io.dataset import DatasetError
    from sssjax.jobs.extract import run_extract

    (tmp_path / "dataset.json").write_text('{"mine": 1}')
    with pytest.raises(DatasetError, match="no sssjax-footprints/1 dataset.json"):
        run_extract([str(full_dots_session)], str(tmp_path), k=16, targets="crop", progress=False)
    assert (tmp_path / "dataset.json").read_text() == '{"mine": 1}'


def test_the_resume_refusal_says_which_value_was_trained_and_which_is_given(tmp_path):
    """A refused resume names each changed key as 'trained with OLD, now given NEW' (it used to
    print 'old -> new', read by users as the change to make)."""
    from sssjax.io.run import check_resume

    old = smoke_train_config(str(tmp_path / "ds"), optim__lr=1e-3)
    (tmp_path / "config.json").write_text(old.to_json_best_effort())
    (tmp_path / "checkpoints" / "3").mkdir(parents=True)
    new = smoke_train_config(str(tmp_path / "ds"), optim__lr=1e-4)
    with pytest.raises(ValueError, match=r"optim\.lr: trained with 0\.001, now given 0\.0001"):
        check_resume(tmp_path, new)


def test_extract_takes_a_config_and_its_overrides(monkeypatch, capsys, full_dots_session, tmp_path):
    """``sssjax extract --config NAME --config.data.x=...`` takes its tile size, storage type,
    targets and fit options from the config (here the paper's smoke config with K = 12 and float32
    crop targets, by override), a flag wins over the config (``--k 14``), and an override without
    ``--config`` is an error saying so."""
    import json as json_lib

    base = ["extract", "--session", str(full_dots_session)]
    over = [
        "--config",
        "paper:smoke",
        "--config.data.k=12",
        "--config.data.dtype=float32",
        "--config.data.targets=crop",
    ]
    code, err = cli(monkeypatch, capsys, *base, "--out", str(tmp_path / "a"), *over)
    assert code == 0, err
    meta = json_lib.loads((tmp_path / "a" / "dataset.json").read_text())
    assert (meta["k"], meta["dtype"], meta["targets"]) == (12, "float32", "crop"), meta
    code, err = cli(monkeypatch, capsys, *base, "--out", str(tmp_path / "b"), *over, "--k", "14")
    assert code == 0 and json_lib.loads((tmp_path / "b" / "dataset.json").read_text())["k"] == 14, err
    code, err = cli(monkeypatch, capsys, *base, "--out", str(tmp_path / "c"), "--config.data.k=12")
    assert code == 2 and "needs --config" in err, err


@pytest.mark.parametrize("verb", ["extract", "evaluate"])
def test_workers_flag_below_one_is_refused_naming_it(monkeypatch, capsys, tmp_path, verb):
    """``--workers 0`` (views at once) on extract and evaluate is an argument error naming the
    flag, before any work: nothing is written."""
    first = ["--session", str(tmp_path / "s")] if verb == "extract" else ["--run", str(tmp_path / "r")]
    code, err = cli(monkeypatch, capsys, verb, *first, "--out", str(tmp_path / "out"), "--workers", "0")
    assert code == 2 and "argument --workers: expected an integer >= 1, got 0" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "flag, value, expected",
    [
        ("--object", "1.5", "--object 1.5: expected the object's share of the view, in (0, 1]"),
        ("--object", "0", "--object 0.0: expected the object's share of the view, in (0, 1]"),
        ("--object", "-0.2", "--object -0.2: expected the object's share of the view, in (0, 1]"),
        ("--workers", "0", "--workers 0: expected the bands computed at a time, at least 1"),
        ("--workers", "-1", "--workers -1: expected the bands computed at a time, at least 1"),
        ("--rows", "0", "--rows 0: expected the camera's rows, at least 1"),
        ("--periods", "0", "--periods 0: expected how many of the 9 PSP periods to fit, 1 to 9"),
        ("--periods", "10", "--periods 10: expected how many of the 9 PSP periods to fit, 1 to 9"),
    ],
)
def test_full_method_benchmark_refuses_a_bad_flag_before_any_work(flag, value, expected) -> None:
    """experiments/benchmarks/bench_full_method.py with --object outside (0, 1], --workers or
    --rows below 1, or --periods outside 1..9 exits with argparse's code 2 and an error naming the
    flag and what it expects, before any work (no traceback, no view built)."""
    script = REPO / "experiments" / "benchmarks" / "bench_full_method.py"
    res = subprocess.run(
        [sys.executable, str(script), flag, value], capture_output=True, text=True, timeout=CHILD_TIMEOUT
    )
    assert res.returncode == 2, res.stderr[-2000:]
    assert expected in res.stderr
    assert "Traceback" not in res.stderr and "device:" not in res.stdout


@pytest.mark.parametrize(
    "flag, value, expected",
    [
        ("--width", "10", "--width 10: expected at least 64"),
        ("--frames", "0", "--frames 0: expected at least 1"),
        ("--repeats", "0", "--repeats 0: expected at least 1"),
    ],
)
def test_gather_band_benchmark_refuses_a_bad_flag_before_any_work(flag, value, expected) -> None:
    """experiments/benchmarks/bench_gather_band.py with a band narrower than 64 columns, no frames
    or no timed runs exits with argparse's code 2 and an error naming the flag and what it expects,
    before any work (no traceback, nothing timed)."""
    script = REPO / "experiments" / "benchmarks" / "bench_gather_band.py"
    res = subprocess.run(
        [sys.executable, str(script), flag, value], capture_output=True, text=True, timeout=CHILD_TIMEOUT
    )
    assert res.returncode == 2, res.stderr[-2000:]
    assert expected in res.stderr
    assert "Traceback" not in res.stderr and "band " not in res.stdout


@pytest.mark.parametrize(
    "script, key, value, expected",
    [
        *[("ablate_row_basis.py", "ranks", v, "principal-component counts >= 1") for v in ("a", "0", "17,x")],
        *[("ablate_source_margin.py", "margins", v, "pixel counts >= 0") for v in ("x", "-1", "0,a")],
    ],
)
def test_an_ablation_refuses_a_bad_list_argument_before_any_work(script, key, value, expected) -> None:
    """experiments/ablate_row_basis.py ``ranks=`` (principal-component counts >= 1) and
    experiments/ablate_source_margin.py ``margins=`` (pixel counts >= 0) not a list of such
    integers exit with an error naming the argument and what it expects, before they load a run
    (no traceback)."""
    res = subprocess.run(
        [sys.executable, str(REPO / "experiments" / script), "run=/nonexistent/run", f"{key}={value}"],
        capture_output=True, text=True, timeout=CHILD_TIMEOUT,
    )  # fmt: skip
    assert res.returncode == 1, res.stderr[-2000:]
    assert f"{key}={value!r}: expected comma-separated {expected}" in res.stderr
    assert "Traceback" not in res.stderr


def test_compare_gather_refuses_a_missing_report(tmp_path) -> None:
    """experiments/compare_gather.py ``report=`` naming no file exits with an error naming the
    argument and what it expects (no traceback), and writes nothing."""
    script = REPO / "experiments" / "compare_gather.py"
    missing = tmp_path / "none" / "report.json"
    res = subprocess.run(
        [sys.executable, str(script), f"report={missing}"], capture_output=True, text=True, timeout=CHILD_TIMEOUT
    )
    assert res.returncode == 1, res.stderr[-2000:]
    assert f"report={str(missing)!r}: no such report.json" in res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "none").exists()


def test_simulate_refuses_a_transport_for_the_mitsuba_renderer(tmp_path) -> None:
    """``sssjax simulate --renderer mitsuba --transport reciprocal`` exits with argparse's code 2 and
    an error naming the flag and the renderer it applies to, before anything is rendered."""
    out = tmp_path / "s"
    res = subprocess.run(
        [sys.executable, "-m", "sssjax.cli", "simulate", "--renderer", "mitsuba", "--object", "pair",
         "--transport", "reciprocal", "--out", str(out)],
        capture_output=True, text=True, timeout=CHILD_TIMEOUT, cwd=REPO,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr[-2000:]
    assert "--transport applies to --renderer virtual only" in res.stderr
    assert not out.exists()


def test_fit_transport_ablation_refuses_a_folder_without_a_dataset(tmp_path) -> None:
    """experiments/ablate_fit_transport.py with ``demos=`` naming a folder that holds no
    ``dataset/dataset.json`` exits with an error naming the argument and the folder (no
    traceback), and writes no table."""
    script = REPO / "experiments" / "ablate_fit_transport.py"
    res = subprocess.run(
        [sys.executable, str(script), f"demos={tmp_path}"], capture_output=True, text=True, timeout=CHILD_TIMEOUT
    )
    assert res.returncode == 1, res.stderr[-2000:]
    assert f"demos: {tmp_path} has no dataset/dataset.json" in res.stderr
    assert "Traceback" not in res.stderr


def test_fit_transport_ablation_refuses_a_bad_cut(tmp_path) -> None:
    """experiments/ablate_fit_transport.py with ``cut=`` other than 0 or 1 exits with an error naming
    the argument and its choices before any work (no traceback)."""
    script = REPO / "experiments" / "ablate_fit_transport.py"
    res = subprocess.run(
        [sys.executable, str(script), "cut=yes", f"demos={tmp_path}"], capture_output=True, text=True,
        timeout=CHILD_TIMEOUT,
    )  # fmt: skip
    assert res.returncode == 1, res.stderr[-2000:]
    assert "cut='yes': expected 0 (the demo's sessions) or 1" in res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize(
    "spec, expected",
    [
        ("paper:rim=hard", "paper.py: rim='hard', expected 'soft' (default) or 'cut'"),
        ("paper:model=mlp", "paper.py: model='mlp', expected 'dense' (default) or 'tile'"),
        ("paper:fit=half", "paper.py: fit='half', expected 'default' or 'full'"),
    ],
)
def test_the_paper_config_refuses_an_unknown_choice(spec, expected) -> None:
    """``experiments/paper.py``'s arguments (``rim``, ``model``, ``fit``) outside their choices are
    refused when the config is loaded, with an error naming the argument and the choices."""
    from sssjax.config import load_config

    with pytest.raises(ValueError, match=re.escape(expected)):
        load_config(spec)
