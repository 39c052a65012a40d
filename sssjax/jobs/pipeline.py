"""The main job's stages after acquisition: decode every session, extract one footprint dataset,
train, evaluate (``sssjax demo`` runs it on the virtual rig's sessions; a lab runs it on its own).

Every stage writes files the next one reads, so each can be rerun alone with its own verb;
rerunning reuses the decodes' folders and resumes training.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import ml_collections

from sssjax.dotfit import TargetFitConfig
from sssjax.io.session import RawPipeline
from sssjax.jobs import config_workers
from sssjax.jobs.decode import run_decode
from sssjax.jobs.evaluate import run_evaluate
from sssjax.jobs.extract import run_extract
from sssjax.jobs.train import train_and_evaluate


def run_pipeline(
    config: ml_collections.ConfigDict,
    sessions: Sequence[str],
    out: str | Path,
    *,
    heldout_views: Sequence[str] = (),
    heldout_objects: Sequence[str] = (),
    validation_views: Sequence[str] = (),
    progress: bool = True,
    t0: float | None = None,
    first_stage: int = 1,
    stages: int = 4,
) -> dict[str, Any]:
    """Decode ``sessions`` into ``out/decoded``, extract ``out/dataset``, train ``out/run``, evaluate
    into ``out/report``; returns the evaluation result. Held-out views and objects become their own
    splits, and the basis and target scale are fitted on the other views only;
    ``validation_views`` are held out like ``heldout_views`` and reported apart (the views every
    default is chosen on). ``first_stage``/``stages`` number the progress lines (the demo's
    simulation is stage 1 of 5)."""
    t0 = time.time() if t0 is None else t0
    out = Path(out)
    pipeline = RawPipeline(median_size=int(config.data.median_size), demosaic=str(config.data.demosaic))
    n = first_stage

    def stage(text: str) -> None:
        nonlocal n
        print(f"[{n}/{stages}] {text}")
        n += 1

    stage(f"decoding -> {out / 'decoded'}")
    for s in sessions:
        run_decode(s, str(out / "decoded" / Path(s).name), pipeline=pipeline)
    print(f"  ({time.time() - t0:.0f} s)")
    stage(f"extracting footprints -> {out / 'dataset'}")
    run_extract(
        sessions,
        str(out / "dataset"),
        k=int(config.data.k),
        dtype=str(config.data.dtype),
        targets=str(config.data.targets),
        fit=TargetFitConfig(**config.data.target_fit),
        pipeline=pipeline,
        progress=progress,
        heldout=[*validation_views, *heldout_views, *heldout_objects],
        workers=config_workers(config),  # views at once, as the evaluation runs them
    )
    config.data.dataset = str((out / "dataset").resolve())
    config.data.split.heldout_views = list(heldout_views)
    config.data.split.heldout_objects = sorted(heldout_objects)
    config.data.split.validation_views = list(validation_views)
    print(f"  ({time.time() - t0:.0f} s)")
    stage(f"training {config.model.name} ({config.model.parameterisation}, loss {config.loss.name}) -> {out / 'run'}")
    train_and_evaluate(config, out / "run", progress=progress)
    print(f"  ({time.time() - t0:.0f} s)")
    stage(f"evaluating -> {out / 'report'}")
    return run_evaluate(out / "run", out / "report", progress=progress)
