"""Training-target ablation (docs/fidelity.md): the paper's crop targets vs dot-consistent targets
(footprints whose splat reproduces every dot frame) at basis rank r = 4 / 8 / 16, and the
consistent r = 8 targets with the relit-image loss on the dot frames added (``dots`` sequence).
Same sessions, same model and step budget for every variant; each is scored on the held-out
view (soap/back) and the unseen object (soap2) against the noiseless expected capture, beside
the pipeline ceiling (true footprints through the decoded geometry).

    python experiments/ablate_targets.py [size=smoke|default] [steps=N] [only=crop+r8]
        [data_from=runs/demo]   # reuse the demo's sessions

Each variant's row is kept in runs/ablate_targets/rows_SIZE.json (a rerun replaces it), and
runs/ablate_targets/table_SIZE.md is rewritten from every stored row after each variant, so
variants can be run in separate calls. A run with a relit-term variant (``r8_dots``) trains on
one XLA CPU device: on two, the replicated relit term's all-reduce exceeds XLA's 40 s
rendezvous timeout and aborts the process (docs/fidelity.md, "Target ablation").
"""

import hashlib
import json
import sys
import time
from pathlib import Path

import common
from sssjax.config import parse_arg

RIM_FREE = dict(background="free", gain_residual="all")
REDEMOSAIC = dict(redemosaic="malvar2004")
MALVAR_LIGHT = dict(light_demosaic="")  # the light frames as the session demosaics them (Malvar)
VARIANTS = {
    "crop": dict(targets="crop"),
    "r4": dict(targets="consistent", rank=4),
    "r8": dict(targets="consistent", rank=8),
    "r16": dict(targets="consistent", rank=16),
    "r8_dots": dict(targets="consistent", rank=8, dots=0.5),
    "r8_full": dict(targets="consistent", rank=8, fit="full"),  # common.FULL_FIT: every capture fitted
    # The fit before the rim changes: background pixels with the whole basis, gains compared everywhere
    # (docs/fidelity.md, "The object's rim").
    "r8_rimfree": dict(targets="consistent", rank=8, fit="rimfree"),
    # The captures demosaiced again around the fit (docs/fidelity.md, "The rim's error is the demosaic's").
    "r8_redemosaic": dict(targets="consistent", rank=8, fit="redemosaic"),
    # The light frames not demosaiced again by constant hue (docs/fidelity.md, "The light frames' demosaic").
    "r8_malvar_light": dict(targets="consistent", rank=8, fit="malvar_light"),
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
    only = str(opts.get("only", "")).split("+") if opts.get("only") else list(VARIANTS)
    unknown = [n for n in only if n not in VARIANTS]
    if unknown:
        raise SystemExit(
            f"only={opts['only']!r}: unknown variant(s) {unknown}; expected '+'-joined names of {list(VARIANTS)}"
        )
    if "jax" not in sys.modules:
        from sssjax.hostdevices import configure_host_devices

        configure_host_devices(count=1 if any(VARIANTS[n].get("dots") for n in only) else None)
    from hw.simulate import simulate_views
    from sssjax import dotfit
    from sssjax.io.session import RawPipeline
    from sssjax.jobs.evaluate import run_evaluate
    from sssjax.jobs.extract import run_extract
    from sssjax.jobs.train import train_and_evaluate

    size = opts.get("size", "default")
    smoke = size == "smoke"
    root = Path(__file__).resolve().parent.parent / "runs" / "ablate_targets"
    root.mkdir(parents=True, exist_ok=True)
    base = get_config("smoke" if smoke else None)
    views = list(base.sim.train_views) + list(base.sim.test_views) + list(base.sim.unseen_views)
    src = Path(opts["data_from"]) / "sessions" if "data_from" in opts else root / "sessions"
    sessions = simulate_views(base, src, views=views, noiseless=False, dot_stride=1)
    pipeline = RawPipeline(median_size=base.data.median_size, demosaic=base.data.demosaic)
    rows_file = root / f"rows_{size}.json"
    rows = json.loads(rows_file.read_text()) if rows_file.exists() else {}
    for name in only:
        spec = VARIANTS[name]
        t0 = time.time()
        ds_name = (
            "crop"
            if spec["targets"] == "crop"
            else f"consistent_r{spec['rank']}" + (f"_{spec['fit']}" if spec.get("fit") else "")
        )
        extra = {"full": common.FULL_FIT, "rimfree": RIM_FREE, "redemosaic": REDEMOSAIC, "malvar_light": MALVAR_LIGHT}
        extra = extra.get(spec.get("fit"), {})
        fit = dotfit.TargetFitConfig(**dict(base.data.target_fit, rank=int(spec.get("rank", 8)), **extra))
        # Folders named by what built them, so a changed default never reuses a stale dataset or run.
        recipe = {"size": size, "sessions": sessions, "pipeline": pipeline.to_dict(), "targets": spec["targets"]}
        if spec["targets"] != "crop":
            recipe["fit"] = fit._asdict()
        ds_dir = root / f"dataset_{ds_name}_{_digest(recipe)}"
        if not (ds_dir / "dataset.json").exists():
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
        if spec.get("fit") == "malvar_light":  # and at inference: the refinement's light frames too
            c.relight.light_demosaic = ""
        if spec.get("dots"):  # the relit-image loss on the training views' dot frames (sssjax.jobs.train.config_terms)
            c.loss.weights.relit = float(spec["dots"])
            c.loss.relit_sequences = ("dots",)
            c.loss.relit.update(dict(crop=16, patterns_per_step=8))
        work = root / f"{name}_{_digest([recipe, c.to_dict()])}"  # an interrupted run resumes
        train_and_evaluate(c, work, progress=False)
        ev = run_evaluate(work, work / "eval", progress=False)
        target_method = "crop" if spec["targets"] == "crop" else "consistent"
        rows[name] = {
            "steps": int(c.train.steps),
            "seconds": time.time() - t0,
            **{
                col: {"/".join(k): v for k, v in _means(ev, method, "noiseless").items()}
                for col, method in (
                    ("unet", "unet"),
                    ("unet_refined", "unet_refined"),
                    ("targets", target_method),
                    ("ceiling", "truth_decoded_geometry"),
                )
            },
        }
        rows_file.write_text(json.dumps(rows, indent=1))
        (root / f"table_{size}.md").write_text(table(rows, size))
        print(f"{name}: done in {time.time() - t0:.0f} s", flush=True)
    print(table(rows, size))


def _digest(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:8]


def table(rows, size):
    """Markdown of the stored rows (``{variant: {column: {"role/kind": dB}}}``), in VARIANTS order."""
    keys = ["heldout_view/smooth", "heldout_view/fine", "heldout_object/smooth", "heldout_object/fine"]
    cols = [("unet", "U-Net"), ("unet_refined", "U-Net refined"), ("targets", "targets"), ("ceiling", "ceiling")]
    head = " | ".join(k.replace("heldout_", "").replace("/", " ") for k in keys)
    lines = [
        f"# Target ablation ({size}); relit PSNR (dB) vs the noiseless capture, mean per kind",
        "",
        "| variant | steps | " + " | ".join(f"{label}: {head}" for _, label in cols) + " | s |",
        "|---|---|" + "---|" * (len(cols) * len(keys) + 1),
    ]
    for name in [n for n in VARIANTS if n in rows]:
        r = rows[name]
        cells = [f"{r.get(col, {}).get(k, float('nan')):.2f}" for col, _ in cols for k in keys]
        lines.append(f"| {name} | {r['steps']} | " + " | ".join(cells) + f" | {r['seconds']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main(sys.argv[1:])
