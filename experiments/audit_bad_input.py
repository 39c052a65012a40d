"""Replay the bad-input audit (issue 17) against a checkout and tabulate what each case does.

Every case runs the real CLI (``python -m sssjax.cli``, or ``python -m hw.acquire``) of the
checkout under test in a subprocess, on copies of one smoke session, dataset and run built by that
same checkout, and is classified:

- ``clear error``: non-zero exit, no traceback, the message names the file, argument or key;
- ``unnamed error``: non-zero exit without a traceback, but the message names nothing;
- ``traceback``: a Python traceback reached the user;
- ``silently accepted``: exit 0 (or ran until the case's time limit) on input that is wrong;
- ``correct``: a case whose right answer is to work (the last step checkpointed, a planted
  symlink left alone) did so;
- ``silently wrong``: such a case exited 0 but the result was wrong;
- ``data kept``: a case about a crash (SIGKILL) left the data written before it loadable and
  unchanged;
- ``data lost``: data written before the case (a dataset, a run, a session) changed or stopped
  loading, whatever the exit.

    python experiments/audit_bad_input.py --repo . --label after --out runs/audit
    git worktree add /tmp/before <rev>
    python experiments/audit_bad_input.py --repo /tmp/before --label before --out runs/audit
    python experiments/audit_bad_input.py --compare runs/audit/before.json runs/audit/after.json

The last form writes ``table.md`` beside the first file: case -> before -> after, and the counts.
Smoke sizes: about five minutes per checkout on 2 cores.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

HERE = Path(__file__).resolve().parents[1]
if str(HERE) not in sys.path:  # this checkout's image writer prepares the bad files
    sys.path.insert(0, str(HERE))

BAD = ("traceback", "silently accepted", "silently wrong", "data lost", "unnamed error")


def digest(path: Path) -> dict[str, str]:
    """SHA-256 of every file under ``path`` (relative names)."""
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


@dataclass
class Ctx:
    """The checkout under test and the shared inputs it built."""

    repo: Path
    work: Path
    python: str = sys.executable
    session: Path = field(init=False)
    dataset: Path = field(init=False)
    run: Path = field(init=False)

    def __post_init__(self):
        self.session = self.work / "base" / "S"
        self.dataset = self.work / "base" / "D"
        self.run = self.work / "base" / "R"

    def config(self, arg: str) -> str:
        return f"{self.repo / 'experiments' / 'paper.py'}:{arg}"

    def cli(
        self,
        argv: list[str],
        cwd: Path,
        *,
        module: str = "sssjax.cli",
        timeout: float = 240.0,
        kill_after: float | None = None,
        file_limit: int | None = None,
    ) -> tuple[int | None, str]:
        """Run the checkout's CLI; returns (exit code or None if it hit ``timeout``, stdout+stderr).
        ``kill_after``: SIGKILL the process that many seconds in (exit code -9). ``file_limit``: a
        file-size limit in bytes (``ulimit -f``, SIGXFSZ ignored): writes past it fail as on a full disk."""
        env = dict(os.environ, PYTHONPATH=str(self.repo), PYTHONDONTWRITEBYTECODE="1")
        env.pop("XLA_FLAGS", None)
        proc = subprocess.Popen(
            [self.python, "-m", module, *argv],
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=None if file_limit is None else _file_limit(file_limit),
        )
        limit = kill_after if kill_after is not None else timeout
        t0, chunks = time.time(), []
        # Poll: the time limit, the SIGKILL point, and a memory cap (an 18 GiB ask must not take the machine).
        while True:
            try:
                out, _ = proc.communicate(timeout=0.5)
                return proc.returncode, b"".join(chunks + [out]).decode(errors="replace")
            except subprocess.TimeoutExpired:
                pass
            rss = _rss(proc.pid)
            if time.time() - t0 > limit or rss > MAX_RSS:
                os.killpg(proc.pid, signal.SIGKILL)
                out, _ = proc.communicate()
                text = out.decode(errors="replace")
                if kill_after is not None:
                    return -9, text
                why = f"{rss / 2**30:.1f} GiB resident" if rss > MAX_RSS else f"still running after {limit:.0f} s"
                return None, text + f"\n(stopped by the audit: {why})"


MAX_RSS = 6 << 30


def _rss(pid: int) -> int:
    """Resident bytes of a process (0 if gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _file_limit(nbytes: int):
    import resource

    def setup():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    return setup


@dataclass
class Case:
    """One audit case: ``run(ctx, dir)`` -> (exit code, output, names, intact, right)."""

    id: str
    item: int  # the numbered item
    what: str
    run: Callable[[Ctx, Path], dict]
    expect: str = "error"  # "error", "works", or "survives" (a crash that must keep the data)


def classify(case: Case, r: dict) -> str:
    if r.get("intact") is False:
        return "data lost"
    if case.expect == "survives":
        return "data kept"
    code, out = r["code"], r["out"]
    if "Traceback (most recent call last)" in out:
        return "traceback"
    named = any(n.lower() in out.lower() for n in r["names"])
    if case.expect == "works":  # working is right; so is refusing with a clear error
        if code == 0:
            return "correct" if r.get("right", True) else "silently wrong"
        return "clear error" if code is not None and named else "unnamed error"
    if code in (0, None):
        return "silently accepted"
    return "clear error" if named else "unnamed error"


# --- helpers that make bad inputs ------------------------------------------------------------


def copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def records(session: Path) -> list[dict]:
    return [json.loads(line) for line in (session / "frames.jsonl").read_text().splitlines() if line.strip()]


def write_records(session: Path, recs: list[dict]) -> None:
    (session / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))


def edit_json(path: Path, fn: Callable[[dict], object]) -> None:
    path.write_text(json.dumps(fn(json.loads(path.read_text()))))


def meta(session: Path) -> dict:
    return json.loads((session / "session.json").read_text())


def kept(before: dict[str, str], after: dict[str, str]) -> bool:
    """Every file that existed before is still there, byte-identical (new files may be added)."""
    return all(after.get(k) == v for k, v in before.items())


def _python(ctx: Ctx, code: str, cwd: Path) -> int | None:
    env = dict(os.environ, PYTHONPATH=str(ctx.repo))
    return subprocess.run([ctx.python, "-c", code], cwd=cwd, env=env, capture_output=True).returncode


def decode(ctx: Ctx, s: Path, d: Path) -> tuple[int | None, str]:
    return ctx.cli(["decode", str(s), "--out", str(d / "dec")], d)


# --- the cases -------------------------------------------------------------------------------


def c_extract_bad_dtype_keeps(ctx, d):
    ds = copy(ctx.dataset, d / "D")
    before = digest(ds)
    code, out = ctx.cli(["extract", "--session", str(ctx.session), "--out", str(ds), "--k", "16", "--dtype", "int8"], d)
    return dict(code=code, out=out, names=["dtype", "int8"], intact=kept(before, digest(ds)) and _opens(ctx, ds, d))


def _opens(ctx, ds, d):
    return _python(ctx, f"from sssjax.io.dataset import FootprintDataset as F; F({str(ds)!r}).meta", d) == 0


def c_extract_killed_keeps(ctx, d):
    """SIGKILL a re-extraction at 40-97 % of its run time (five points); after each the folder must
    load and hold the old dataset bit for bit or a complete new one."""
    argv = ["extract", "--session", str(ctx.session), "--k", "16", "--out"]
    t0 = time.time()
    ctx.cli(argv + [str(d / "timing")], d)
    full = time.time() - t0
    ds = copy(ctx.dataset, d / "D")
    before = digest(ds)
    ok = []
    for frac in (0.4, 0.6, 0.8, 0.9, 0.97):
        ctx.cli(argv + [str(ds)], d, kill_after=frac * full)
        now = digest(ds)  # the old dataset bit for bit, or a complete new one (the kill came after the swap)
        ok.append(_opens(ctx, ds, d) and (kept(before, now) or set(now) == set(before)))
    note = ", ".join(f"{f:.0%}: {'loads' if o else 'LOST'}" for f, o in zip((0.4, 0.6, 0.8, 0.9, 0.97), ok))
    return dict(code=-9, out=f"killed at {note} of {full:.0f} s", names=[], intact=all(ok))


def c_full_disk(verb):
    """Writes capped at 256 KiB (a file-size limit standing in for a full disk) while ``verb``
    writes over existing data: a clear error, and the data kept."""

    def run(ctx, d):
        if verb == "extract":
            target = copy(ctx.dataset, d / "D")
            argv = ["extract", "--session", str(ctx.session), "--out", str(target), "--k", "16"]
        else:
            target = copy(ctx.run, d / "R")
            argv = [
                "train",
                "--config",
                ctx.config("smoke,steps=8"),
                "--workdir",
                str(target),
                "--dataset",
                str(ctx.dataset),
            ]
        before = {k: v for k, v in digest(target).items() if k != "config.json"}
        code, out = ctx.cli(argv, d, file_limit=1 << 18)
        return dict(code=code, out=out, names=[str(target)], intact=kept(before, digest(target)))

    return run


def c_train_resume_other_config(ctx, d):
    run = copy(ctx.run, d / "R")
    before = digest(run)
    code, out = ctx.cli(
        [
            "train",
            "--config",
            ctx.config("smoke,steps=6,loss=msle"),
            "--workdir",
            str(run),
            "--dataset",
            str(ctx.dataset),
        ],
        d,
    )
    return dict(code=code, out=out, names=["config", "loss"], intact=kept(before, digest(run)))


def _patterns(ctx):
    return sorted((ctx.session / "patterns").glob("*.exr"))


def relight(ctx, d, patterns, *extra, run=None) -> tuple[int | None, str]:
    """``sssjax relight`` of ``patterns`` with the shared run (or ``run``) and session."""
    argv = ["relight", "--run", str(run or ctx.run), "--session", str(ctx.session), "--out", str(d / "out")]
    for p in patterns:
        argv += ["--pattern", str(p)]
    return ctx.cli(argv + list(extra), d)


def c_relight_same_stem(ctx, d):
    a, b = d / "a", d / "b"
    a.mkdir(), b.mkdir()
    pats = _patterns(ctx)
    shutil.copy(pats[0], a / "same.exr")
    shutil.copy(pats[1], b / "same.exr")
    code, out = relight(ctx, d, [a / "same.exr", b / "same.exr"])
    return dict(code=code, out=out, names=["same.exr", "same name"])


def c_relight_band_rows_negative(ctx, d):
    run = copy(ctx.run, d / "R")
    before = digest(run)
    code, out = relight(ctx, d, _patterns(ctx)[:1], "--band-rows", "-3", run=run)
    return dict(code=code, out=out, names=["--band-rows", "band_rows"], intact=kept(before, digest(run)))


def c_relight_band_rows_huge(ctx, d):
    code, out = relight(ctx, d, _patterns(ctx)[:1], "--band-rows", "100000")
    return dict(code=code, out=out, names=["--band-rows"])


def _config_file(ctx, d, body: str, arg: str = "smoke,steps=4") -> Path:
    """A config file ``d/cfg.py``: the checkout's ``paper.py:ARG`` with ``body`` applied to ``c``."""
    cfg = d / "cfg.py"
    cfg.write_text(
        "import importlib.util, sys\n"
        f"sys.path.insert(0, {str(ctx.repo / 'experiments')!r})\n"
        f"s = importlib.util.spec_from_file_location('paper', {str(ctx.repo / 'experiments' / 'paper.py')!r})\n"
        "m = importlib.util.module_from_spec(s); s.loader.exec_module(m)\n"
        "def get_config(arg=None):\n"
        f"    c = m.get_config({arg!r})\n" + "".join(f"    {line}\n" for line in body.splitlines()) + "    return c\n"
    )
    return cfg


def c_last_step_checkpointed(ctx, d):
    cfg = _config_file(ctx, d, "c.train.ckpt_every = 2", arg="smoke,steps=5")
    code, out = ctx.cli(["train", "--config", str(cfg), "--workdir", str(d / "R"), "--dataset", str(ctx.dataset)], d)
    steps = sorted(int(p.name) for p in (d / "R" / "checkpoints").iterdir() if p.name.isdigit()) if code == 0 else []
    return dict(code=code, out=out + f"\ncheckpointed steps: {steps}", names=[], right=bool(steps) and steps[-1] == 5)


def train_with(ctx, d, body=None, arg=None, names=()):
    cfg = str(_config_file(ctx, d, body)) if body is not None else ctx.config(arg)
    code, out = ctx.cli(["train", "--config", cfg, "--workdir", str(d / "R"), "--dataset", str(ctx.dataset)], d)
    return dict(code=code, out=out, names=list(names))


def c_extract_dtype(dtype):
    def run(ctx, d):
        code, out = ctx.cli(
            ["extract", "--session", str(ctx.session), "--out", str(d / "D"), "--k", "16", "--dtype", dtype], d
        )
        return dict(code=code, out=out, names=["dtype", dtype])

    return run


def c_simulate_other_object(ctx, d):
    s = copy(ctx.session, d / "S")
    keep = [r["file"] for r in records(s)][40:]
    for f in keep:  # a partial session: the later frames are still to capture
        (s / f).unlink()
    write_records(s, records(s)[:40])
    before = digest(s)
    code, out = ctx.cli(["simulate", "--object", "orange", "--smoke", "--out", str(s)], d)
    return dict(code=code, out=out, names=["object", "orange", "session.json"], intact=kept(before, digest(s)))


def _replace_frame(ctx, d, fn, seq="psp"):
    s = copy(ctx.session, d / "S")
    recs = records(s)
    rec = next(r for r in recs if r["sequence"] == seq)
    new = fn(s, rec)
    if new is not None:
        for i, r in enumerate(recs):
            if r is rec:
                recs[i] = dict(rec, file=new)
        write_records(s, recs)
    return s, rec


def c_frame_uint8(ctx, d):
    from sssjax.io import images

    m = meta(ctx.session)["camera"]
    s, rec = _replace_frame(
        ctx, d, lambda s, r: images.write_image(s / r["file"], np.full((m["height"], m["width"]), 100, np.uint8))
    )
    code, out = decode(ctx, s, d)
    return dict(code=code, out=out, names=[rec["file"]])


def c_frame_npy(dtype, value):
    def run(ctx, d):
        m = meta(ctx.session)["camera"]

        def put(s, r):
            np.save(s / "psp" / "bad.npy", np.full((m["height"], m["width"]), value, dtype))
            return "psp/bad.npy"

        s, rec = _replace_frame(ctx, d, put)
        code, out = decode(ctx, s, d)
        return dict(code=code, out=out, names=["bad.npy"])

    return run


def c_dots(change, names):
    def run(ctx, d):
        s = copy(ctx.session, d / "S")
        recs = records(s)
        dots = [i for i, r in enumerate(recs) if r["sequence"] == "dots"]
        change(recs, dots)
        write_records(s, recs)
        code, out = ctx.cli(["extract", "--session", str(s), "--out", str(d / "D"), "--k", "16"], d)
        return dict(code=code, out=out, names=names)

    return run


def _same_shift(recs, dots):
    recs[dots[1]] = dict(recs[dots[1]], shift=recs[dots[0]]["shift"])


def _outside_shift(recs, dots):
    recs[dots[0]] = dict(recs[dots[0]], shift=[0, 99])


def c_dataset_k_mismatch(ctx, d):
    ds = copy(ctx.dataset, d / "D")
    edit_json(ds / "dataset.json", lambda j: dict(j, k=8))
    code, out = ctx.cli(
        ["train", "--config", ctx.config("smoke,steps=4"), "--workdir", str(d / "R"), "--dataset", str(ds)], d
    )
    return dict(code=code, out=out, names=["dataset.json"])


def c_pattern(fill):
    def run(ctx, d):
        from sssjax.io import images

        pm = meta(ctx.session)["projector"]
        img = np.full((pm["height"], pm["width"], 3), 0.5, np.float32)
        img[3, 3] = fill
        images.write_image(d / "bad.exr", img)
        code, out = relight(ctx, d, [d / "bad.exr"])
        return dict(code=code, out=out, names=["bad.exr"])

    return run


def c_decode_all(kind):
    def run(ctx, d):
        from sssjax.io import images

        s = copy(ctx.session, d / "S")
        m = meta(s)["camera"]
        rng = np.random.default_rng(0)
        for r in records(s):
            if r["sequence"] != "psp":
                continue
            shape = (m["height"], m["width"])
            img = {
                "dark": np.full(shape, m["black_level"], np.uint16),
                "saturated": np.full(shape, m["white_level"], np.uint16),
                "noise": rng.integers(m["black_level"], m["white_level"], shape).astype(np.uint16),
            }[kind]
            images.write_image(s / r["file"], img)
        code, out = decode(ctx, s, d)
        if code == 0 and (d / "dec").exists():  # exit 0 with nothing usable is not a clear answer
            out += "\n(decode exited 0)"
        return dict(code=code, out=out, names=["dark", "saturat", "modulation", "noise", "no pixel", "0.0%"])

    return run


def c_out_is_file(ctx, d):
    (d / "file").write_text("x")
    code, out = ctx.cli(["decode", str(ctx.session), "--out", str(d / "file")], d)
    return dict(code=code, out=out, names=[str(d / "file")])


def c_session_json(fn, names):
    def run(ctx, d):
        s = copy(ctx.session, d / "S")
        edit_json(s / "session.json", fn)
        code, out = decode(ctx, s, d)
        return dict(code=code, out=out, names=names)

    return run


def _camera(**kw):
    return lambda j: dict(j, camera=dict(j["camera"], **kw))


def c_psp_period_null(ctx, d):
    s = copy(ctx.session, d / "S")
    recs = records(s)
    i = next(i for i, r in enumerate(recs) if r["sequence"] == "psp")
    recs[i] = dict(recs[i], period=None)
    write_records(s, recs)
    code, out = decode(ctx, s, d)
    return dict(code=code, out=out, names=["frames.jsonl"])


def c_dataset_missing(key):
    def run(ctx, d):
        ds = copy(ctx.dataset, d / "D")
        edit_json(ds / "dataset.json", lambda j: {k: v for k, v in j.items() if k != key})
        code, out = ctx.cli(
            ["train", "--config", ctx.config("smoke,steps=4"), "--workdir", str(d / "R"), "--dataset", str(ds)], d
        )
        return dict(code=code, out=out, names=["dataset.json"])

    return run


def c_config_source(text):
    def run(ctx, d):
        (d / "cfg.py").write_text(text)
        code, out = ctx.cli(
            ["train", "--config", str(d / "cfg.py"), "--workdir", str(d / "R"), "--dataset", str(ctx.dataset)], d
        )
        return dict(code=code, out=out, names=["cfg.py"])

    return run


def c_acquire_steps(ctx, d):
    rig = (ctx.repo / "experiments" / "rigs" / "virtual.yaml").read_text()
    rig = rig.replace("plan:\n", "plan:\n  steps: 100000\n", 1)
    (d / "rig.yaml").write_text(rig)
    code, out = ctx.cli(
        ["acquire", "--rig", str(d / "rig.yaml"), "--plan", "quick", "--out", str(d / "S")], d, timeout=90
    )
    return dict(code=code, out=out, names=["steps"])


def c_extract_k(k):
    def run(ctx, d):
        code, out = ctx.cli(["extract", "--session", str(ctx.session), "--out", str(d / "D"), "--k", str(k)], d)
        return dict(code=code, out=out, names=["--k", "K "])

    return run


def c_pattern_traversal(ctx, d):
    s = copy(ctx.session, d / "in" / "S")
    shutil.copy(_patterns(ctx)[0], d / "outside.exr")
    recs = [dict(r, pattern="../../outside.exr") if r["sequence"] == "relight" else r for r in records(s)]
    write_records(s, recs)
    code, out = decode(ctx, s, d)
    return dict(code=code, out=out, names=["outside.exr"])


def c_planted_symlink(ctx, d):
    s = copy(ctx.session, d / "S")
    recs = records(s)
    victim = next(r for r in recs if r["sequence"] == "relight")
    (s / victim["file"]).unlink()
    write_records(s, [r for r in recs if r is not victim])
    outside = d / "precious.png"
    outside.write_bytes(b"precious")
    stem, ext = os.path.splitext(victim["file"])
    for name in (f"{stem}.partial{ext}", f"{victim['file']}.partial"):
        (s / name).symlink_to(outside)
    code, out = ctx.cli(["simulate", "--object", "soap", "--smoke", "--out", str(s)], d)
    return dict(
        code=code, out=out, names=["symbolic link", "symlink", ".partial"], intact=outside.read_bytes() == b"precious"
    )


# --- round three (issue 33; items numbered 31 onwards) ----------------------------------------


def c_relight_into_session(ctx, d):
    """``relight --out S/relight`` with the session's own pattern file: the session must stay intact."""
    s = copy(ctx.session, d / "S")
    before = digest(s)
    argv = ["relight", "--run", str(ctx.run), "--session", str(s), "--out", str(s / "relight")]
    code, out = ctx.cli(argv + ["--pattern", str(sorted((s / "patterns").glob("*.exr"))[0])], d)
    return dict(code=code, out=out, names=["--out", "inside the capture session"], intact=kept(before, digest(s)))


def c_duplicate_frame_file(ctx, d):
    s = copy(ctx.session, d / "S")
    recs = records(s)
    i0 = next(i for i, r in enumerate(recs) if r["sequence"] == "psp" and r["step"] == 0)
    i1 = next(i for i, r in enumerate(recs) if r["sequence"] == "psp" and r["step"] == 1)
    recs[i1]["file"] = recs[i0]["file"]
    write_records(s, recs)
    code, out = decode(ctx, s, d)
    return dict(code=code, out=out, names=[f"lines {i0 + 1} and {i1 + 1}", "same image file"])


def c_line_without_sequence(ctx, d):
    s = copy(ctx.session, d / "S")
    recs = records(s)
    i = next(i for i, r in enumerate(recs) if r["sequence"] == "psp")
    del recs[i]["sequence"]
    write_records(s, recs)
    code, out = decode(ctx, s, d)
    return dict(code=code, out=out, names=[f"frames.jsonl:{i + 1}", "'sequence'"])


def c_decode_min_modulation_nan(ctx, d):
    code, out = ctx.cli(["decode", str(ctx.session), "--out", str(d / "dec"), "--min-modulation", "nan"], d)
    return dict(code=code, out=out, names=["--min-modulation"])


def c_train_k_mismatch(ctx, d):
    argv = ["train", "--config", ctx.config("smoke,steps=2"), "--workdir", str(d / "R"), "--dataset", str(ctx.dataset)]
    code, out = ctx.cli(argv + ["--config.data.k=7"], d)
    return dict(code=code, out=out, names=["data.k=7", "k=16"])


def c_resume_edited_config(ctx, d):
    """Edit the run's config.json learning rate, then resume with a matching override."""
    run = copy(ctx.run, d / "R")
    edit_json(run / "config.json", lambda c: {**c, "optim": {**c["optim"], "lr": 0.5}})
    before = digest(run / "checkpoints")
    argv = ["train", "--config", ctx.config("smoke,steps=8"), "--workdir", str(run), "--dataset", str(ctx.dataset)]
    code, out = ctx.cli(argv + ["--config.optim.lr=0.5"], d)
    intact = kept(before, digest(run / "checkpoints"))
    return dict(code=code, out=out, names=["checkpoint", "config.json"], intact=intact)


def c_dataset_nan_inputs(ctx, d):
    ds = copy(ctx.dataset, d / "D")
    arr = np.load(ds / "inputs.npy")
    arr[0, 0, 0, 0] = np.nan
    np.save(ds / "inputs.npy", arr)
    argv = ["train", "--config", ctx.config("smoke,steps=12"), "--workdir", str(d / "R"), "--dataset", str(ds)]
    code, out = ctx.cli(argv, d)
    return dict(code=code, out=out, names=["inputs.npy", "NaN"])


def c_relight_pattern_directory(ctx, d):
    (d / "pats").mkdir()
    code, out = relight(ctx, d, [d / "pats"])
    return dict(code=code, out=out, names=["a directory"])


def c_train_interrupted(ctx, d):
    """SIGINT 25 s into a resumed training run: one line, exit 130, no checkpoint temp left, and
    the resumed run's metrics hold each step once."""
    run = copy(ctx.run, d / "R")
    argv = ["train", "--config", ctx.config("smoke,steps=400"), "--workdir", str(run), "--dataset", str(ctx.dataset)]
    env = dict(os.environ, PYTHONPATH=str(ctx.repo), PYTHONDONTWRITEBYTECODE="1")
    env.pop("XLA_FLAGS", None)
    proc = subprocess.Popen(
        [ctx.python, "-m", "sssjax.cli", *argv], cwd=d, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    time.sleep(25)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=120)
    text = out.decode(errors="replace")
    temps = list((run / "checkpoints").glob("*orbax-checkpoint-tmp*"))
    code2, out2 = ctx.cli(argv[:2] + [ctx.config("smoke,steps=6")] + argv[3:], d)  # resume to a done state
    rows = [(r["step"], r["split"]) for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r]
    right = proc.returncode == 130 and "Traceback" not in text and len(rows) == len(set(rows))
    return dict(code=0 if right else proc.returncode, out=text, names=["interrupted"], right=right and not temps)


def c_foreign_file(verb: str, name: str):
    """``verb`` into a folder holding the user's file of a name the verb writes: refused, kept."""

    def run(ctx, d):
        out = d / "O"
        out.mkdir()
        (out / name).write_bytes(b"precious")
        argv = {
            "decode": ["decode", str(ctx.session), "--out", str(out)],
            "extract": ["extract", "--session", str(ctx.session), "--out", str(out)],
            "train": ["train", "--config", ctx.config("smoke,steps=2"), "--workdir", str(out)]
            + ["--dataset", str(ctx.dataset)],
            "evaluate": ["evaluate", "--run", str(ctx.run), "--out", str(out)],
            "adapt": ["adapt", "--run", str(ctx.run), "--session", str(ctx.session), "--out", str(out)],
        }[verb]
        code, out_text = ctx.cli(argv, d)
        intact = (out / name).read_bytes() == b"precious"
        return dict(code=code, out=out_text, names=[str(out / name), name], intact=intact)

    return run


def c_flag(argv_tail: list[str], flag: str):
    """A bad flag value: named as the flag (``argument --flag``), not an internal parameter."""

    def run(ctx, d):
        code, out = ctx.cli([a.replace("SESSION", str(ctx.session)).replace("RUN", str(ctx.run)) for a in argv_tail], d)
        return dict(code=code, out=out, names=[f"argument {flag}"])

    return run


CASES = [
    Case(
        "extract-bad-dtype-keeps-dataset", 1, "re-extract into a dataset with --dtype int8", c_extract_bad_dtype_keeps
    ),
    Case(
        "extract-killed-keeps-dataset",
        1,
        "SIGKILL at 5 points of a re-extraction",
        c_extract_killed_keeps,
        expect="survives",
    ),
    Case("extract-full-disk", 10, "re-extract with writes capped at 256 KiB (full disk)", c_full_disk("extract")),
    Case("train-full-disk", 10, "resume training with writes capped at 256 KiB (full disk)", c_full_disk("train")),
    Case("train-resume-other-config", 2, "resume a run with another loss", c_train_resume_other_config),
    Case("relight-same-stem", 3, "two patterns a/same.exr b/same.exr", c_relight_same_stem),
    Case("relight-band-rows-negative", 3, "--band-rows -3", c_relight_band_rows_negative),
    Case("last-step-checkpointed", 4, "steps 5, ckpt_every 2", c_last_step_checkpointed, expect="works"),
    Case("extract-dtype-int8", 5, "--dtype int8", c_extract_dtype("int8")),
    Case("extract-dtype-uint8", 5, "--dtype uint8", c_extract_dtype("uint8")),
    Case("simulate-resume-other-object", 6, "resume a soap session as orange", c_simulate_other_object),
    Case("frame-uint8-in-12bit", 7, "one uint8 PSP frame in a 12-bit session", c_frame_uint8),
    Case("frame-bool-npy", 7, "a bool .npy PSP frame", c_frame_npy(bool, True)),
    Case("frame-int8-npy", 7, "an int8 .npy PSP frame", c_frame_npy(np.int8, 5)),
    Case("frame-complex-npy", 7, "a complex .npy PSP frame", c_frame_npy(np.complex64, 0.5)),
    Case("frame-float-sensor-units", 7, "a float frame in sensor units (300.0)", c_frame_npy(np.float32, 300.0)),
    Case("dots-same-shift", 7, "two dot lines with one shift", c_dots(_same_shift, ["frames.jsonl", "shift"])),
    Case("dots-shift-outside", 7, "a dot shift outside the grid", c_dots(_outside_shift, ["frames.jsonl", "shift"])),
    Case("dataset-k-mismatch", 7, "dataset.json k 8 over K=16 arrays", c_dataset_k_mismatch),
    Case("pattern-nan", 7, "a NaN pattern pixel", c_pattern(np.nan)),
    Case("pattern-inf", 7, "an Inf pattern pixel", c_pattern(np.inf)),
    Case("pattern-negative", 7, "a negative pattern pixel", c_pattern(-1.0)),
    Case(
        "config-unknown-key",
        8,
        "paper.py:smoke,step=4 (typo)",
        lambda c, d: train_with(c, d, arg="smoke,step=4", names=["step"]),
    ),
    Case("config-steps-zero", 8, "train.steps 0", lambda c, d: train_with(c, d, "c.train.steps = 0", names=["steps"])),
    Case(
        "config-steps-negative",
        8,
        "train.steps -1",
        lambda c, d: train_with(c, d, "c.train.steps = -1", names=["steps"]),
    ),
    Case("config-lr-negative", 8, "optim.lr -1e-3", lambda c, d: train_with(c, d, "c.optim.lr = -1e-3", names=["lr"])),
    Case(
        "config-test-fraction-negative",
        8,
        "data.split.test_fraction -0.1",
        lambda c, d: train_with(c, d, "c.data.split.test_fraction = -0.1", names=["test_fraction"]),
    ),
    Case("decode-dark", 9, "every PSP frame black", c_decode_all("dark")),
    Case("decode-saturated", 9, "every PSP frame saturated", c_decode_all("saturated")),
    Case("decode-noise", 9, "every PSP frame pure noise", c_decode_all("noise")),
    Case("out-is-a-file", 10, "decode --out an existing file", c_out_is_file),
    Case("session-json-list", 10, "session.json is a list", c_session_json(lambda j: [1, 2], ["session.json"])),
    Case(
        "white-level-null",
        10,
        "camera.white_level null",
        c_session_json(_camera(white_level=None), ["session.json", "white_level"]),
    ),
    Case(
        "black-level-abc",
        10,
        'camera.black_level "abc"',
        c_session_json(_camera(black_level="abc"), ["session.json", "black_level"]),
    ),
    Case("psp-period-null", 10, "a psp line with period null", c_psp_period_null),
    Case("dataset-missing-count", 10, "dataset.json without count", c_dataset_missing("count")),
    Case("dataset-missing-k", 10, "dataset.json without k", c_dataset_missing("k")),
    Case("dataset-missing-views", 10, "dataset.json without views", c_dataset_missing("views")),
    Case(
        "config-raises",
        10,
        "get_config raises",
        c_config_source("def get_config(arg=None):\n    raise RuntimeError('boom')\n"),
    ),
    Case("config-syntax-error", 10, "a config with a SyntaxError", c_config_source("def get_config(arg=None)\n")),
    Case(
        "config-log-every-zero",
        10,
        "train.log_every 0",
        lambda c, d: train_with(c, d, "c.train.log_every = 0", names=["log_every"]),
    ),
    Case("relight-band-rows-huge", 11, "--band-rows 100000", c_relight_band_rows_huge),
    Case("acquire-plan-steps-huge", 11, "rig plan.steps 100000", c_acquire_steps),
    Case("extract-k-zero", 11, "--k 0", c_extract_k(0)),
    Case("extract-k-negative", 11, "--k -1", c_extract_k(-1)),
    Case("pattern-path-traversal", 12, "a relight line's pattern ../../outside.exr", c_pattern_traversal),
    Case(
        "planted-partial-symlink",
        12,
        "a .partial symlink planted in a session being resumed",
        c_planted_symlink,
        expect="works",
    ),
    Case("relight-out-inside-session", 31, "relight --out S/relight (its raw captures)", c_relight_into_session),
    Case("frames-duplicate-file", 32, "a PSP step-1 line naming step 0's file", c_duplicate_frame_file),
    Case("frames-no-sequence", 33, "a frames.jsonl line without sequence", c_line_without_sequence),
    Case("decode-min-modulation-nan", 34, "decode --min-modulation nan", c_decode_min_modulation_nan),
    Case("train-k-mismatch", 35, "--config.data.k=7 on a K = 16 dataset", c_train_k_mismatch),
    Case("resume-edited-config", 36, "config.json's lr edited, resumed to match it", c_resume_edited_config),
    Case("dataset-nan-inputs", 37, "a NaN in the dataset's inputs.npy", c_dataset_nan_inputs),
    Case("relight-pattern-directory", 38, "a directory as --pattern", c_relight_pattern_directory),
    Case("train-interrupted", 39, "SIGINT during training, then resume", c_train_interrupted, expect="works"),
    Case(
        "decode-foreign-file",
        40,
        "decode --out a folder holding the user's decode.json",
        c_foreign_file("decode", "decode.json"),
    ),
    Case(
        "extract-foreign-file",
        40,
        "extract --out a folder holding only the user's dataset.json",
        c_foreign_file("extract", "dataset.json"),
    ),
    Case(
        "train-foreign-file",
        40,
        "train --workdir a folder holding the user's config.json",
        c_foreign_file("train", "config.json"),
    ),
    Case(
        "evaluate-foreign-file",
        40,
        "evaluate --out a folder holding the user's report.json",
        c_foreign_file("evaluate", "report.json"),
    ),
    Case(
        "adapt-foreign-file",
        40,
        "adapt --out a folder holding the user's adapt.json",
        c_foreign_file("adapt", "adapt.json"),
    ),
    Case(
        "decode-median-even",
        41,
        "decode --median 4",
        c_flag(["decode", "SESSION", "--out", "O", "--median", "4"], "--median"),
    ),
    Case(
        "extract-demosaic-unknown",
        41,
        "extract --demosaic menon",
        c_flag(["extract", "--session", "SESSION", "--out", "O", "--demosaic", "menon"], "--demosaic"),
    ),
    Case(
        "adapt-steps-negative",
        41,
        "adapt --steps -3",
        c_flag(["adapt", "--run", "RUN", "--session", "SESSION", "--out", "O", "--steps", "-3"], "--steps"),
    ),
]


def build_base(ctx: Ctx) -> None:
    """The shared smoke session, dataset and 6-step run, made by the checkout under test."""
    base = ctx.work / "base"
    if (ctx.run / "config.json").is_file():
        return
    shutil.rmtree(base, ignore_errors=True)
    base.mkdir(parents=True)
    for argv in (
        ["simulate", "--object", "soap", "--smoke", "--out", str(ctx.session)],
        ["extract", "--session", str(ctx.session), "--out", str(ctx.dataset), "--k", "16"],
        ["train", "--config", ctx.config("smoke,steps=6"), "--workdir", str(ctx.run), "--dataset", str(ctx.dataset)],
    ):
        code, out = ctx.cli(argv, base)
        if code != 0:
            raise SystemExit(f"audit: setting up with {argv[0]} failed in {ctx.repo}:\n{out[-3000:]}")


def run_audit(repo: Path, work: Path, only: list[str] | None = None) -> list[dict]:
    ctx = Ctx(repo.resolve(), work.resolve())
    ctx.work.mkdir(parents=True, exist_ok=True)
    print(f"audit: building the smoke session, dataset and run with {ctx.repo}", flush=True)
    build_base(ctx)
    rows = []
    for case in CASES:
        if only and case.id not in only:
            continue
        d = ctx.work / "cases" / case.id
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)
        t0 = time.time()
        try:
            r = case.run(ctx, d)
        except Exception as e:  # the case itself could not be set up on this checkout
            r = dict(
                code=None, out=f"audit could not run the case: {type(e).__name__}: {e}", names=[], setup_error=True
            )
        outcome = "not run" if r.get("setup_error") else classify(case, r)
        last = [line for line in r["out"].strip().splitlines() if line.strip()][-1:] or [""]
        rows.append(
            dict(
                id=case.id,
                item=case.item,
                what=case.what,
                outcome=outcome,
                code=r["code"],
                message=last[0],
                seconds=round(time.time() - t0, 1),
            )
        )
        print(f"  [{outcome:>17}] {case.id}: {last[0][:160]}", flush=True)
    return rows


def relative(message: str) -> str:
    """A message with the audit's machine paths cut to what the user gave (no folder names)."""
    message = re.sub(r"/\S*?/cases/[^/\s]+/", "", message)
    message = re.sub(r"/\S*?/work-[^/\s]+/", "", message)
    return re.sub(r"/\S*?/(experiments|sssjax)/", r"\1/", message)


def compare(before_path: Path, after_path: Path) -> str:
    before = {r["id"]: r for r in json.loads(before_path.read_text())["cases"]}
    after = json.loads(after_path.read_text())
    lines = [
        f"Bad-input audit replay: before = {json.loads(before_path.read_text())['repo_rev']}, "
        f"after = {after['repo_rev']}",
        "",
        "| # | case | input | before | after | after: the message |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(after["cases"], key=lambda r: r["item"]):  # stable: the case order within an item
        b = before.get(r["id"], {}).get("outcome", "-")
        msg = relative(r["message"])[:200].replace("|", "\\|")
        lines.append(f"| {r['item']} | {r['id']} | {r['what']} | {b} | **{r['outcome']}** | {msg} |")
    lines.append("")
    for label, rows in (("before", list(before.values())), ("after", after["cases"])):
        counts = {k: sum(r["outcome"] == k for r in rows) for k in ("clear error", "correct", "data kept") + BAD}
        lines.append(f"- {label}: " + ", ".join(f"{k} {v}" for k, v in counts.items()) + f" (of {len(rows)})")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repo", type=Path, default=HERE, help="the checkout whose CLI is audited")
    ap.add_argument("--label", default="after")
    ap.add_argument("--out", type=Path, default=HERE / "runs" / "audit", help="where LABEL.json (and work files) go")
    ap.add_argument("--case", action="append", help="only these case ids")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    a = ap.parse_args(argv)
    if a.compare:
        table = compare(*a.compare)
        (a.compare[0].parent / "table.md").write_text(table)
        print(table)
        return 0
    if not (a.repo / "sssjax" / "cli.py").is_file():
        ap.error(f"--repo {a.repo}: not an sssjax checkout (no sssjax/cli.py)")
    rev = subprocess.run(
        ["git", "-C", str(a.repo), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    rows = run_audit(a.repo, a.out / f"work-{a.label}", a.case)
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / f"{a.label}.json"
    if a.case and path.is_file():  # a rerun of some cases updates them in the earlier table
        new = {r["id"]: r for r in rows}
        old = json.loads(path.read_text())["cases"]
        rows = [new.pop(r["id"], r) for r in old] + list(new.values())
        order = [c.id for c in CASES]
        rows.sort(key=lambda r: order.index(r["id"]) if r["id"] in order else len(order))
    (a.out / f"{a.label}.json").write_text(json.dumps(dict(repo_rev=rev, cases=rows), indent=2) + "\n")
    bad = [r for r in rows if r["outcome"] in BAD]
    print(f"audit {a.label} ({rev}): {len(rows)} cases, {len(bad)} not a clear error or correct behaviour")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
