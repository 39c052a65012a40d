"""Training-target ablation (docs/fidelity.md): the paper's crop targets vs dot-consistent targets
(footprints whose splat reproduces every dot frame) at basis rank r = 4 / 8 / 16, and the
consistent r = 8 targets with the relit-image loss on the dot frames added (``dots`` sequence).
Same sessions, same model and step budget for every variant; each is scored on the held-out
view (soap/back) and the unseen object (soap2) against the noiseless expected capture, beside
the pipeline ceiling (true footprints through the decoded geometry).

    python experiments/ablate_targets.py [size=smoke|default] [steps=N] [only=crop,r8]
        [data_from=runs/demo]   # reuse the demo's sessions

Writes runs/ablate_targets/table.md (rewritten after every variant).
"""

import json
import sys
import time
from pathlib import Path

import common
from sssjax.config import parse_arg

RIM_FREE = dict(background="free", gain_residual="all")
VARIANTS = {
    "crop": dict(targets="crop"),
    "r4": dict(targets="consistent", rank=4),
    "r8": dict(targets="consistent", rank=8),
    "r16": dict(targets="consistent", rank=16),
    "r8_dots": dict(targets="consistent", rank=8, dots=0.5),
    "r8_full": dict(targets="consistent", rank=8, fit="full"),  # common.FULL_FIT: every capture fitted
    # Session 8's fit: background pixels with the whole basis, gains compared everywhere
    # (docs/fidelity.md, "The object's rim").
    "r8_rimfree": dict(targets="consistent", rank=8, fit="rimfree"),
}


def get_config(arg=None):
    a = parse_arg(arg)
    c = common.use_tile_model(common.get_base_config(smoke=bool(a.get("smoke", False))))  # crop targets: tiles only
    if "steps" in a:
        c.train.steps = int(a["steps"])
    return c


def _means(ev, method, against):
    out = {}
    for view, info in ev["relit"].items():
        role = ev["roles"][view]
        if role not in ("heldout_view", "heldout_object") or method not in info:
            continue
        for pn, m in info[method].items():
            v = m.get("noiseless", {}).get("psnr") if against == "noiseless" else m.get("psnr")
            if v is not None:
                out.setdefault((role, m["kind"]), []).append(v)
    return {k: sum(v) / len(v) for k, v in out.items()}


def main(argv):
    opts = parse_arg(",".join(argv))
    if "jax" not in sys.modules:
        from sssjax.hostdevices import configure_host_devices

        configure_host_devices()
    from hw.simulate import simulate
    from sssjax import dotfit, relit_loss
    from sssjax.jobs import relit_views
    from sssjax.io.dataset import FootprintDataset
    from sssjax.io.session import RawPipeline
    from sssjax.jobs.evaluate import run_evaluate
    from sssjax.jobs.extract import run_extract
    from sssjax.train import train_and_evaluate

    size = opts.get("size", "default")
    smoke = size == "smoke"
    root = Path(__file__).resolve().parent.parent / "runs" / "ablate_targets"
    root.mkdir(parents=True, exist_ok=True)
    base = get_config("smoke" if smoke else None)
    views = list(base.sim.train_views) + list(base.sim.test_views) + list(base.sim.unseen_views)
    src = Path(opts["data_from"]) / "sessions" if "data_from" in opts else root / "sessions"
    sessions = []
    for v in views:
        obj, view = v.split("/")
        p = src / f"{obj}-{view}"
        simulate(
            p,
            preset=obj,
            view=view,
            seed=base.sim.seed,
            size=base.sim.size,
            cfa=base.sim.cfa,
            relight=list(base.sim.relight),
            progress=False,
        )
        sessions.append(str(p))
    pipeline = RawPipeline(median_size=base.data.median_size, demosaic=base.data.demosaic)
    only = str(opts.get("only", "")).split("+") if opts.get("only") else list(VARIANTS)
    rows = []
    for name in only:
        spec = VARIANTS[name]
        t0 = time.time()
        ds_name = (
            "crop"
            if spec["targets"] == "crop"
            else f"consistent_r{spec['rank']}" + (f"_{spec['fit']}" if spec.get("fit") else "")
        )
        ds_dir = root / f"dataset_{ds_name}"
        if not (ds_dir / "dataset.json").exists():
            extra = {"full": common.FULL_FIT, "rimfree": RIM_FREE}.get(spec.get("fit"), {})
            fit = dotfit.TargetFitConfig(**dict(base.data.target_fit, rank=int(spec.get("rank", 8)), **extra))
            run_extract(
                sessions,
                str(ds_dir),
                k=base.data.k,
                dtype=base.data.dtype,
                pipeline=pipeline,
                targets=spec["targets"],
                fit=fit,
                progress=False,
            )
        c = get_config(("smoke," if smoke else "") + (f"steps={opts['steps']}" if "steps" in opts else ""))
        c.data.dataset = str(ds_dir)
        c.data.targets = spec["targets"]
        c.data.split.heldout_views = list(base.sim.test_views)
        c.data.split.heldout_objects = sorted({v.split("/")[0] for v in base.sim.unseen_views})
        extra = None
        if spec.get("dots"):
            c.loss.weights.relit = float(spec["dots"])
            c.loss.relit_sequences = ("dots",)
            meta = FootprintDataset(ds_dir).meta
            rv = [
                relit_views.load_relit_view(v["session"], target_scale=meta["target_scale"], sequences=("dots",))
                for v in meta["views"]
                if v["name"] in base.sim.train_views
            ]
            extra = {"relit": relit_loss.make_relit_term(rv, k=int(meta["k"]), patterns_per_step=8)}
        work = root / name
        train_and_evaluate(c, work, extra_terms=extra, progress=False)
        ev = run_evaluate(work, work / "eval", progress=False)
        target_method = "crop" if spec["targets"] == "crop" else "consistent"
        rows.append(
            (
                name,
                _means(ev, "unet", "noiseless"),
                _means(ev, target_method, "noiseless"),
                _means(ev, "ceiling_pipeline", "noiseless"),
                time.time() - t0,
            )
        )
        (root / "table.md").write_text(table(rows, size, c.train.steps))
        print(f"{name}: done in {time.time() - t0:.0f} s", flush=True)
    print(table(rows, size, c.train.steps))
    (root / "rows.json").write_text(json.dumps([(r[0], {str(k): v for k, v in r[1].items()}) for r in rows], indent=1))


def table(rows, size, steps):
    keys = [
        ("heldout_view", "smooth"),
        ("heldout_view", "fine"),
        ("heldout_object", "smooth"),
        ("heldout_object", "fine"),
    ]
    head = " | ".join(f"{r.replace('heldout_', '')} {k}" for r, k in keys)
    lines = [
        f"# Target ablation ({size}, {steps} steps); relit PSNR (dB) vs the noiseless capture, mean per kind",
        "",
        f"| variant | U-Net: {head} | targets: {head} | ceiling: {head} | s |",
        "|---|" + "---|" * (3 * len(keys) + 1),
    ]
    for name, unet, tgt, ceil, sec in rows:
        cells = [f"{d.get(k, float('nan')):.2f}" for d in (unet, tgt, ceil) for k in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {sec:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main(sys.argv[1:])
