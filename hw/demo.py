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

from hw.simulate import SIZES, simulate
from sssjax.config import apply_overrides, load_config
from sssjax.io.session import refuse_output_in_session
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
    val_views = list(config.sim.get("val_views", []))
    views = list(config.sim.train_views) + val_views + list(config.sim.test_views) + list(config.sim.unseen_views)
    sessions = []
    stride = int(config.sim.get("dot_stride", 1))
    m = int(SIZES[str(config.sim.size)]["dot_spacing"])
    shifts = None if stride == 1 else [(y, x) for y in range(0, m, stride) for x in range(0, m, stride)]
    print(f"[1/5] simulating {len(views)} sessions ({config.sim.size}, cfa {config.sim.cfa}) in {out / 'sessions'}")
    for v in views:
        obj, view = v.split("/")
        path = out / "sessions" / f"{obj}-{view}"
        simulate(
            path,
            preset=obj,
            view=view,
            seed=int(config.sim.seed),
            size=str(config.sim.size),
            cfa=config.sim.cfa,
            relight=list(config.sim.relight),
            dot_shifts=shifts,
            progress=progress,
            # the views the report scores: their noiseless frames give the oracle ceiling
            noiseless_frames=v not in config.sim.train_views,
        )
        sessions.append(str(path))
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
