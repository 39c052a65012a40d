"""The main job on the virtual rig (``make demo`` / ``sssjax demo``): from nothing to the report.

1. simulate the training views (with dot grids), the held-out view and the unseen object
   (their dots are ground truth for evaluation only) through the acquisition runner;
2. decode every session (correspondence, masks, direct/global pictures);
3. extract one footprint dataset (held-out view and unseen object become their own splits);
4. train the configured model (resumable);
5. evaluate: relight every view with every method, write ``report/report.md``.

It lives in ``hw`` because step 1 drives the virtual rig through the runner (``sssjax`` never
imports ``hw``). Every stage writes files the next one reads, so each can be rerun alone with
its own verb; rerunning the demo reuses finished sessions and resumes training.
"""

from __future__ import annotations

import time
from pathlib import Path

from hw.simulate import SIZES, simulate
from sssjax.config import load_config
from sssjax.dotfit import TargetFitConfig
from sssjax.io.session import RawPipeline
from sssjax.jobs.decode import run_decode
from sssjax.jobs.evaluate import run_evaluate
from sssjax.jobs.extract import run_extract
from sssjax.train import train_and_evaluate


def run_demo(out: str | Path, *, config_spec: str = "paper", smoke: bool = False, progress: bool = True) -> dict:
    """Run the main job into ``out``; returns the evaluation result."""
    t0 = time.time()
    out = Path(out)
    spec = config_spec + (":smoke" if smoke and ":" not in config_spec else "")
    config = load_config(spec)
    pipeline = RawPipeline(median_size=int(config.data.median_size), demosaic=str(config.data.demosaic))
    views = list(config.sim.train_views) + list(config.sim.test_views) + list(config.sim.unseen_views)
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
        )
        sessions.append(str(path))
    print(f"  ({time.time() - t0:.0f} s)")
    print(f"[2/5] decoding -> {out / 'decoded'}")
    for s in sessions:
        run_decode(s, str(out / "decoded" / Path(s).name), pipeline=pipeline)
    print(f"  ({time.time() - t0:.0f} s)")
    print(f"[3/5] extracting footprints -> {out / 'dataset'}")
    run_extract(
        sessions,
        str(out / "dataset"),
        k=int(config.data.k),
        dtype=str(config.data.dtype),
        targets=str(config.data.get("targets", "consistent")),
        fit=TargetFitConfig(**config.data.get("target_fit", {})),
        pipeline=pipeline,
        progress=progress,
    )
    config.data.dataset = str((out / "dataset").resolve())
    config.data.split.heldout_views = list(config.sim.test_views)
    config.data.split.heldout_objects = sorted({v.split("/")[0] for v in config.sim.unseen_views})
    print(f"  ({time.time() - t0:.0f} s)")
    print(
        f"[4/5] training {config.model.name} ({config.model.parameterisation}, loss {config.loss.name}) "
        f"-> {out / 'run'}"
    )
    train_and_evaluate(config, out / "run", progress=progress)
    print(f"  ({time.time() - t0:.0f} s)")
    print(f"[5/5] evaluating -> {out / 'report'}")
    result = run_evaluate(out / "run", out / "report", progress=progress)
    print(f"demo finished in {time.time() - t0:.0f} s; report: {out / 'report' / 'report.md'}")
    result["seconds"] = time.time() - t0
    return result
