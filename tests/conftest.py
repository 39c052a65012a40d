"""Shared fixtures: small virtual-rig sessions, simulated once per test run."""

from __future__ import annotations

import os

import pytest

# Tests run on the CPU; keep XLA from grabbing both cores' worth of threads per process.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

SMOKE_SHIFTS = [(0, 0), (0, 6), (6, 0), (6, 6)]


@pytest.fixture(scope="session")
def rgb_session(tmp_path_factory):
    """A noiseless RGB smoke session of the soap (front) with four dot shifts."""
    from sssjax.jobs.simulate import simulate

    out = tmp_path_factory.mktemp("sessions") / "soap-front-rgb"
    return simulate(out, preset="soap", view="front", size="smoke", cfa=None, noise=False,
                    dot_shifts=SMOKE_SHIFTS, progress=False)


@pytest.fixture(scope="session")
def full_dots_session(tmp_path_factory):
    """A noisy raw (RGGB) smoke session of the soap (front) with the full dot grid."""
    from sssjax.jobs.simulate import simulate

    out = tmp_path_factory.mktemp("sessions") / "soap-front-raw"
    return simulate(out, preset="soap", view="front", size="smoke", cfa="RGGB", noise=True, progress=False)
