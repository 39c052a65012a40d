"""Self-supervised adaptation: fine-tune a trained model on a view without dot captures, using
only that view's PSP HF frames (and relight captures not held out) through the relit-image loss,
and report the relit PSNR of its held-out relight patterns before and after (issue
"self-supervised adaptation"; :func:`sssjax.jobs.adapt.run_adapt`).

    .venv/bin/python experiments/adapt.py --size smoke        # a few minutes on 2 cores
    .venv/bin/python experiments/adapt.py --size default

The source model is the footprint-only run of ``experiments/relit_loss.py`` (trained on
soap/front; reused from ``runs/relit_loss/SIZE/footprint`` if that sweep ran, trained here
otherwise). The adaptation views are simulated without dots (``ARG views=soap/back+soap2/front``
picks them: the held-out view of the same object and the unseen soap2). Each
``runs/adapt/SIZE/VIEW`` is an adapted run folder (``sssjax relight --run`` loads it) with its
report ``adapt.json``; a rerun resumes it (more ``steps=``) or refuses other settings (use another
``--workdir``). The summary table goes to ``runs/adapt/SIZE/table.md``.

Arguments: ``size=smoke|default``, ``steps=``, ``lr=``, ``holdout=gradient`` (``+``-separated),
``views=`` (``+``-separated), ``crop=``.

Measured (source: the 100-step default footprint run; 150 steps, lr 1e-4, crop 8; held-out
relit PSNR before -> after): soap/back gradient 27.47 -> 29.28, soap2/front gradient
25.34 -> 26.79; holding out the fine checker_8 instead: 26.45 -> 26.53. Smoke (60 steps):
soap/back gradient 29.13 -> 30.61. The gain is in energy (smooth patterns, held out or not,
+1.4-1.9 dB) far more than in shape (8 px checker, +0.1-0.6 dB).
"""

import argparse
import json
import time
from pathlib import Path

import ml_collections
import relit_loss as relit_exp

from sssjax.config import parse_arg


def get_config(arg=None):
    a = parse_arg(arg)
    size = a.get("size", "smoke" if a.get("smoke") else "default")
    c = relit_exp.get_config(f"size={size},weights=footprint")
    smoke = size == "smoke"
    c.adapt = ml_collections.ConfigDict(
        dict(
            views=str(a.get("views", "soap/back")).split("+"),
            steps=int(a.get("steps", 60 if smoke else 200)),
            lr=float(a.get("lr", 1e-4)),
            holdout=str(a.get("holdout", "gradient")).split("+"),
            crop=int(a.get("crop", c.loss.relit.crop)),
            patterns_per_step=int(a.get("patterns_per_step", 0)),
            seed=0,
        )
    )
    return c


def source_run(size: str, workdir: Path) -> Path:
    """The relit_loss sweep's footprint-only run (trained here if missing)."""
    run = workdir / size / "footprint"
    if not (run / "final_metrics.json").is_file():
        relit_exp.main(["--size", size, "--workdir", str(workdir), "--variants", "footprint"])
    return run


def nodots_session(root: Path, name: str, config) -> Path:
    obj, view = name.split("/")
    path = root / "sessions" / f"{obj}-{view}-nodots"
    relit_exp.simulate_view(path, name, config, dots=False)
    return path


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="smoke", choices=("smoke", "default"))
    ap.add_argument("--workdir", default="runs/adapt")
    ap.add_argument("--source-workdir", default="runs/relit_loss", help="where experiments/relit_loss.py ran")
    ap.add_argument("--arg", default="", help="extra config arguments, e.g. steps=100,lr=3e-4")
    args = ap.parse_args(argv)
    from sssjax.jobs.adapt import run_adapt

    t0 = time.time()
    c = get_config(f"size={args.size}" + (f",{args.arg}" if args.arg else ""))
    run = source_run(args.size, Path(args.source_workdir))
    root = Path(args.workdir) / args.size
    rows = []
    for name in c.adapt.views:
        session = nodots_session(root, name, c)
        rep = run_adapt(
            run,
            session,
            root / name.replace("/", "-"),
            steps=int(c.adapt.steps),
            lr=float(c.adapt.lr),
            holdout=tuple(c.adapt.holdout),
            crop=int(c.adapt.crop),
            patterns_per_step=int(c.adapt.patterns_per_step) or None,
            seed=int(c.adapt.seed),
        )
        rows.append((name, rep))
    lines = [
        f"Self-supervised adaptation (virtual rig size {args.size}): source run {run} (footprint loss on "
        f"soap/front); {c.adapt.steps} Adam steps at lr {c.adapt.lr:g} on the relit loss of each view's PSP HF "
        f"frames and relight captures except {list(c.adapt.holdout)}; relit PSNR (dB, camera units, 3x3 colour "
        f"fit on calib, object mask). Total {time.time() - t0:.0f} s.",
        "",
        "| view | pattern | held out | PSNR before | PSNR after | change |",
        "|---|---|---|---|---|---|",
    ]
    for name, rep in rows:
        for p, b in rep["before"]["patterns"].items():
            a = rep["after"]["patterns"][p]
            lines.append(
                f"| {name} | {p} | {'yes' if p in rep['holdout'] else 'no'} | {b['psnr']:.2f} | "
                f"{a['psnr']:.2f} | {a['psnr'] - b['psnr']:+.2f} |"
            )
    table = "\n".join(lines) + "\n"
    root.mkdir(parents=True, exist_ok=True)
    (root / "table.md").write_text(table)
    (root / "summary.json").write_text(
        json.dumps(
            {
                n: {
                    k: r[k]
                    for k in ("heldout_psnr_before", "heldout_psnr_after", "seen_psnr_before", "seen_psnr_after")
                }
                for n, r in rows
            },
            indent=2,
        )
        + "\n"
    )
    print(table)
    print(f"table -> {root / 'table.md'}")
    return table


if __name__ == "__main__":
    main()
