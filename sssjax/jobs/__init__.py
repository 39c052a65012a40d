"""Jobs: one orchestration place per CLI verb (read files, call pure functions, write files)."""

from __future__ import annotations

from typing import Any

import numpy as np


def check_workers(value: Any, *, name: str = "workers", what: str = "views at once") -> int:
    """``value`` as a count of views a job runs at once in threads (docs/measurements.md, "Views
    at once"): an integer >= 1, else a :class:`ValueError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}={value!r}: expected an integer >= 1 ({what})")
    return int(value)


def config_workers(config: Any) -> int:
    """``config.eval.workers``, checked (1 for a config that predates it): the views the demo's
    simulation, target fit and evaluation run at once."""
    return check_workers(config.eval.get("workers", 1), name="eval.workers")
