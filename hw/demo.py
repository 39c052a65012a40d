"""The main job on the virtual rig (``make demo`` / ``sssjax demo``): from nothing to the report.

1. simulate the training views (with dot grids), the held-out view and the unseen object
   (their dots are ground truth for evaluation only) through the acquisition runner;
2. decode every session (correspondence, masks, direct/global pictures);
3. extract one footprint dataset (held-out view and unseen object become their own splits);
4. train the configured model (resumable);
5. evaluate: relight every view with every method, write ``report/report.md``.

Step 1 drives the virtual rig through the acquisition runner, so it lives in ``hw`` (``sssjax``
never imports ``hw``); steps 2-5 are :func:`sssjax.jobs.pipeline.run_pipeline`, the same stages a
lab runs on its own sessions. Rerunning the demo reuses finished sessions and resumes training.
"""

from __future__ import annotations

import time
from pathlib import Path

from hw.simulate import config_views, simulate_views
from sssjax.config import apply_overrides, load_config
from sssjax.io.session import refuse_output_in_session
from sssjax.jobs import config_workers
from sssjax.jobs.pipeline import run_pipeline


def run_demo(
    out: str | Path,
    *,
    config_spec: str = "paper",
    smoke: bool = False,
    progress: bool = True,
    overrides: list[str] | tuple[str, ...] = (),
) -> dict:
    """Run the main job into ``out``; returns the evaluation result."""
    t0 = time.time()
    refuse_output_in_session(out, "--out")
    out = Path(out)
    spec = config_spec + (":smoke" if smoke and ":" not in config_spec else "")
    config = apply_overrides(load_config(spec), list(overrides))
    val_views = list(config.sim.val_views)
    views = config_views(config)
    print(f"[1/5] simulating {len(views)} sessions ({config.sim.size}, cfa {config.sim.cfa}) in {out / 'sessions'}")
    sessions = simulate_views(config, out / "sessions", progress=progress, workers=config_workers(config))
    print(f"  ({time.time() - t0:.0f} s)")
    result = run_pipeline(
        config,
        sessions,
        out,
        heldout_views=list(config.sim.test_views),
        heldout_objects={v.split("/")[0] for v in config.sim.unseen_views},
        validation_views=val_views,
        progress=progress,
        t0=t0,
        first_stage=2,
        stages=5,
    )
    print(f"demo finished in {time.time() - t0:.0f} s; report: {out / 'report' / 'report.md'}")
    result["seconds"] = time.time() - t0
    return result
