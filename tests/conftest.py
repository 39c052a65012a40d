"""Shared fixtures: small virtual-rig sessions, simulated once per test run."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import pytest

# One persistent XLA compilation cache for the whole run, before anything imports JAX: the suite
# builds the same programs many times (every short training compiles the same step; CLI and
# device-count tests start fresh processes), and compiles dominate its time. A fresh folder per
# run, so nothing carries over between runs; set JAX_COMPILATION_CACHE_DIR to choose one.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="sssjax-test-xla-cache-")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

SMOKE_SHIFTS = [(0, 0), (0, 6), (6, 0), (6, 6)]

# A child process's limit (CLI, device-count and layer checks): a guard against a hung child, not a
# speed test, so generous enough that a busy machine never fails a test (one took over 300 s on a
# loaded 2-core machine). SSSJAX_TEST_CHILD_TIMEOUT overrides it (seconds).
CHILD_TIMEOUT = float(os.environ.get("SSSJAX_TEST_CHILD_TIMEOUT", "1800"))


def load_experiment(name: str):
    """The module of ``experiments/NAME.py``, imported from its file (the experiments folder is no
    package; its ``import common`` resolves while it loads)."""
    import importlib.util
    import sys

    from sssjax.config import experiments_dir

    path = experiments_dir() / f"{name}.py"
    sys.path.insert(0, str(path.parent))
    try:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.pop(0)
    return module


@pytest.fixture(scope="module", autouse=True)
def _xla_optimizations(request):
    """A compile-bound test file (module attribute ``XLA_UNOPTIMIZED = True``) compiles with most
    of XLA's optimizations off (``jax_disable_most_optimizations``): alone in one process,
    test_models.py took 86 s instead of 164 s, and test_dense.py 79 s (163 s in the 2-worker
    suite). Execution-bound files keep them: two of the dot fit's solver tests took 265 s instead
    of 143 s without them, and test_relit_loss.py got slower and its finite-difference gradient
    check met a NaN. Every session fixture is built before this one, so with them too."""
    if not getattr(request.module, "XLA_UNOPTIMIZED", False):
        yield
        return
    import jax

    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", False)


@pytest.fixture(scope="session")
def rgb_session(tmp_path_factory):
    """A noiseless RGB smoke session of the soap (front) with four dot shifts."""
    from hw.simulate import simulate

    out = tmp_path_factory.mktemp("sessions") / "soap-front-rgb"
    return simulate(
        out, preset="soap", view="front", size="smoke", cfa=None, noise=False, dot_shifts=SMOKE_SHIFTS, progress=False
    )


@pytest.fixture(scope="session")
def full_dots_session(tmp_path_factory):
    """A noisy raw (RGGB) smoke session of the soap (front) with the full dot grid."""
    from hw.simulate import simulate

    out = tmp_path_factory.mktemp("sessions") / "soap-front-raw"
    return simulate(out, preset="soap", view="front", size="smoke", cfa="RGGB", noise=True, progress=False)


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory, full_dots_session):
    """The footprint dataset of the full-dot raw smoke session (float32)."""
    from sssjax.jobs.extract import run_extract

    out = tmp_path_factory.mktemp("datasets") / "soap"
    return run_extract([str(full_dots_session)], str(out), k=16, dtype="float32", progress=False)


def smoke_train_config(dataset, **overrides):
    """The paper experiment's smoke config on a dataset, with overrides like train__steps=20."""
    from sssjax.config import load_config

    c = load_config("experiments/paper.py:smoke")
    # The paper's tile model: the tests of parameterisations, losses and training mechanics are
    # about it; tests/test_dense.py (and the demo and notebooks, on the default) cover the dense one.
    c.model.name = "attention_unet"
    c.model.norm = "group"
    c.data.dataset = str(dataset)
    for key, value in overrides.items():
        section, name = key.split("__")
        c[section][name] = value
    return c


def filtered_session(src: Path, dst: Path, drop: tuple[str, ...]) -> Path:
    """A copy of a session (frames linked, not copied) without the frame lines of ``drop``."""
    dst.mkdir(parents=True)
    shutil.copy(src / "session.json", dst / "session.json")
    lines = [l for l in (src / "frames.jsonl").read_text().splitlines() if json.loads(l)["sequence"] not in drop]
    (dst / "frames.jsonl").write_text("\n".join(lines) + "\n")
    for sub in src.iterdir():
        if sub.is_dir() and sub.name != "gt":
            (dst / sub.name).symlink_to(sub.resolve(), target_is_directory=True)
    return dst
