"""Loss ablation: footprint loss only, relit-image loss only, and both (issue "relit-image loss").

Train on soap/front (dots: footprint targets; its PSP HF frames and relight captures: relit
images), test on soap/back (held-out view). Every variant sees the same data and steps.

    .venv/bin/python experiments/relit_loss.py --size smoke     # the sweep: ~2.5 CPU-min, 7 min wall on a busy box
    .venv/bin/python experiments/relit_loss.py --size default   # ~7 CPU-min (2 cores), 12-14 min wall on a busy box

(``sssjax train --config experiments/relit_loss.py:weights=footprint`` trains the footprint-only
variant; the CLI passes no extra loss terms, so the relit variants run through this sweep,
which builds the term with :func:`relit_term`.)

The sweep simulates (or resumes) the two sessions on the virtual rig, extracts one dataset
(soap/back held out as a view), trains the three variants into ``runs/relit_loss/SIZE/VARIANT``
and writes ``runs/relit_loss/SIZE/table.md``: footprint MSE/PSNR (target units) on the test
split of soap/front and on the held-out view soap/back, and the relit PSNR of soap/back's
relight captures (whole view relit from predicted footprints, colour corrected with a 3x3
matrix fitted on the relit R/G/B calibration frames, inside the object mask, camera units;
:func:`sssjax.jobs.adapt.view_relit_metrics`).

Arguments (``get_config`` / ``--config experiments/relit_loss.py:ARG``): ``weights=footprint|relit|both``,
``size=smoke|default`` (or ``smoke``), ``relit_weight=`` (the relit term's weight in ``both``),
``crop=``, ``steps=``.

Measured (relit PSNR dB on soap/back, mean of its relight patterns; footprint PSNR on the
held-out view): smoke, 60 steps: footprint 26.8 (fp 30.4), relit 24.7 (fp 23.2), both 26.1
(fp 26.1); default, 100 steps: footprint 25.9 (fp 31.8), relit 23.7 (fp 17.7), both 25.7
(fp 29.1). At these CPU budgets the relit term does not beat the footprint loss on relit
PSNR and costs footprint PSNR; relit-only (no dot targets at all) gets within ~2 dB.
"""

import argparse
import json
import time
from pathlib import Path

import common
import ml_collections

from sssjax.config import parse_arg

# Relit MSE (images, target units) runs ~1000x the footprint MSE (tiles mostly near zero), so
# in "both" the relit term gets a weight that makes the two comparable (measured at smoke size).
RELIT_WEIGHT = 1e-3
VARIANTS = ("footprint", "relit", "both")


def get_config(arg=None):
    a = parse_arg(arg)
    size = a.get("size", "smoke" if a.get("smoke") else "default")
    if size not in ("smoke", "default"):
        raise ValueError(f"size must be 'smoke' or 'default', got {size!r}")
    smoke = size == "smoke"
    c = common.use_tile_model(common.get_base_config(smoke=smoke))
    c.sim.size = size
    c.sim.train_views = ["soap/front"]
    c.sim.test_views = ["soap/back"]
    c.sim.unseen_views = []
    c.data.split.heldout_views = ["soap/back"]
    weights = a.get("weights", "both")
    if weights not in VARIANTS:
        raise ValueError(f"weights must be one of {VARIANTS}, got {weights!r}")
    rw = float(a.get("relit_weight", RELIT_WEIGHT))
    c.variant = weights
    c.loss.weights = ml_collections.ConfigDict(
        {
            "footprint": {"footprint": 1.0, "relit": 0.0, "both": 1.0}[weights],
            "relit": {"footprint": 0.0, "relit": 1.0, "both": rw}[weights],
        }
    )
    # this experiment's own term (relit_terms below) also reads the views and their captures
    c.loss.relit.update(dict(crop=int(a.get("crop", 8)), patterns_per_step=0))  # 0: every pattern each step
    c.loss.relit.sequences = ["psp_hf", "relight"]  # relit images of the training views
    c.loss.relit.views = list(c.sim.train_views)
    # Same steps for every variant; a relit step costs ~(crop + K - 1)^2 / batch footprint steps
    # (every pixel reaching the crop is predicted), so budgets are small on 2 CPU cores.
    c.train.steps = int(a.get("steps", 60 if smoke else 100))
    c.train.log_every = 10 if smoke else 25
    c.train.eval_every = c.train.steps
    c.train.ckpt_every = c.train.steps
    return c


# ----------------------------------------------------------------------------- the sweep


def session_dirs(root: Path, config) -> dict[str, Path]:
    return {v: root / "sessions" / v.replace("/", "-") for v in [*config.sim.train_views, *config.sim.test_views]}


def simulate_view(path: Path, name: str, config, *, dots: bool = True, progress: bool = False) -> bool:
    """Simulate the view ``name`` ("object/view") of the config into ``path`` unless a complete
    session is there (a ``.done`` marker beside it, not inside it); True if it simulated."""
    from hw.simulate import simulate

    done = path.parent / f"{path.name}.done"
    if done.is_file() and (path / "gt" / "gt.json").is_file():
        return False
    obj, view = name.split("/")
    simulate(
        path,
        preset=obj,
        view=view,
        seed=int(config.sim.seed),
        size=config.sim.size,
        cfa=config.sim.cfa,
        dots=dots,
        relight=list(config.sim.relight),
        progress=progress,
    )
    done.write_text("")
    return True


def simulate_sessions(root: Path, config, *, progress: bool = True) -> dict[str, Path]:
    """Simulate (or resume: complete sessions are only checked) every view of the config."""
    out = session_dirs(root, config)
    for name, path in out.items():
        t = time.time()
        if simulate_view(path, name, config, progress=progress):
            print(f"simulated {name} in {time.time() - t:.0f} s -> {path}")
    return out


def relit_term(config, sessions: dict[str, Path], target_scale: float, pipeline):
    from sssjax import relit_loss as rl
    from sssjax.jobs import relit_views
    from sssjax.io.session import Session

    views = [
        relit_views.load_relit_view(
            Session(sessions[v], pipeline=pipeline),
            target_scale=target_scale,
            sequences=tuple(config.loss.relit.sequences),
        )
        for v in config.loss.relit.views
    ]
    pps = int(config.loss.relit.patterns_per_step) or None
    return rl.make_relit_term(views, k=int(config.data.k), crop=int(config.loss.relit.crop), patterns_per_step=pps)


def evaluate_relit(run: Path, config, session: Path, meta: dict, pipeline) -> dict:
    """Relit metrics of a trained run on a session's relight captures (colour fitted on calib)."""
    from sssjax.jobs import relit_views
    from sssjax.io.session import Session
    from sssjax.jobs.adapt import view_relit_metrics
    from sssjax.io.run import restore_run as restore

    k, scale = int(meta["k"]), float(meta["target_scale"])
    params, predict, _ = restore(run, config, meta)
    s = Session(session, pipeline=pipeline)
    seqs = ("relight", "calib")
    names = [n for n, _ in relit_views.relit_records(s, sequences=seqs)]
    view = relit_views.load_relit_view(s, target_scale=scale, sequences=seqs)
    return view_relit_metrics(params, predict, view, names, k=k, target_scale=scale)


def format_table(rows: list[dict], patterns: list[str], header: str) -> str:
    cols = [
        "variant",
        "steps",
        "train s",
        "test fp MSE",
        "test fp PSNR",
        "held-out view fp MSE",
        "held-out view fp PSNR",
        *[f"relit PSNR {p}" for p in patterns],
        "relit PSNR mean",
    ]
    lines = [header, "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        vals = [
            r["variant"],
            str(r["steps"]),
            f"{r['seconds']:.0f}",
            f"{r['test_mse']:.3g}",
            f"{r['test_psnr']:.2f}",
            f"{r['view_mse']:.3g}",
            f"{r['view_psnr']:.2f}",
            *[f"{r['relit'][p]:.2f}" for p in patterns],
            f"{r['relit_mean']:.2f}",
        ]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="smoke", choices=("smoke", "default"))
    ap.add_argument("--workdir", default="runs/relit_loss")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--arg", default="", help="extra config arguments, e.g. steps=100,relit_weight=0.01")
    args = ap.parse_args(argv)
    from sssjax.io.session import RawPipeline
    from sssjax.jobs.extract import run_extract
    from sssjax.jobs.train import train_and_evaluate

    t0 = time.time()
    arg = f"size={args.size}" + (f",{args.arg}" if args.arg else "")
    base = get_config(arg)
    root = Path(args.workdir) / args.size
    sessions = simulate_sessions(root, base)
    pipeline = RawPipeline(median_size=int(base.data.median_size), demosaic=base.data.demosaic)
    dataset = root / "dataset"
    if not (dataset / "dataset.json").is_file():
        run_extract(
            [str(sessions[v]) for v in [*base.sim.train_views, *base.sim.test_views]],
            str(dataset),
            k=int(base.data.k),
            dtype=base.data.dtype,
            pipeline=pipeline,
        )
    meta = json.loads((dataset / "dataset.json").read_text())
    term = relit_term(base, sessions, float(meta["target_scale"]), pipeline)
    test_view = base.sim.test_views[0]
    rows, patterns = [], None
    for variant in args.variants.split(","):
        config = get_config(f"{arg},weights={variant}")
        config.data.dataset = str(dataset)
        run = root / variant
        t = time.time()
        res = train_and_evaluate(config, run, extra_terms={"relit": term})
        seconds = time.time() - t
        rel = evaluate_relit(run, config, sessions[test_view], meta, pipeline)
        patterns = list(rel["patterns"])
        rows.append(
            {
                "variant": variant,
                "steps": int(config.train.steps),
                "seconds": seconds,
                "weights": config.loss.weights.to_dict(),
                "test_mse": res["test"]["mse"],
                "test_psnr": res["test"]["psnr"],
                "view_mse": res["heldout_view"]["mse"],
                "view_psnr": res["heldout_view"]["psnr"],
                "relit": {p: v["psnr"] for p, v in rel["patterns"].items()},
                "relit_mean": rel["mean_psnr"],
            }
        )
    header = (
        f"Relit-image loss ablation, virtual rig size {args.size}: train {list(base.sim.train_views)}, "
        f"test {test_view}; K={base.data.k}, relit crop {base.loss.relit.crop}, weights footprint/relit: "
        + ", ".join(f"{r['variant']}={r['weights']['footprint']:g}/{r['weights']['relit']:g}" for r in rows)
        + f". Footprint MSE in target units, PSNR peak 1; relit PSNR in camera units after the 3x3 colour fit, "
        f"inside the object mask. Total {time.time() - t0:.0f} s."
    )
    table = format_table(rows, patterns or [], header)
    (root / "table.md").write_text(table)
    (root / "table.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(table)
    print(f"table -> {root / 'table.md'}")
    return table


if __name__ == "__main__":
    main()
