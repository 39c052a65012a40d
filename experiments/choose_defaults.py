"""Choose the inference (relight) defaults on the validation view, never on the test views.

A trained run (by default the demo's, ``runs/demo/run``) relights its validation view(s)
(``config.data.split.validation_views``; the demo: orange/back) with the refined U-Net once per
variant of the relight options, each variant changing one option of the run's config, and scores
every test pattern against the noiseless image (colour-corrected, inside the object mask, as
``sssjax evaluate`` does). The test views are not read. The row with the best mean decides each
option (docs/fidelity.md, "Defaults chosen on the validation view").

    python experiments/choose_defaults.py [run=runs/demo/run] [only=refine_damping_0.01+hf]

Writes ``RUN/../choose_defaults.md`` (and ``.json``) and prints the table.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

# name: the relight options that differ from the run's config
VARIANTS = {
    "run_defaults": {},
    "light_demosaic_session": {"light_demosaic": ""},
    "light_frames_hf": {"light_frames": "hf"},
    "gain_residual_all": {"gain_residual": "all"},
    "no_shape_refinement": {"refine_shapes": False},
    "refine_damping_0.003": {"refine_damping": 0.003},
    "refine_damping_0.01": {"refine_damping": 0.01},
    "refine_damping_0.1": {"refine_damping": 0.1},
    "gain_damping_0.003": {"gain_damping": 0.003},
    "gain_damping_0.03": {"gain_damping": 0.03},
}


def main(argv: list[str]) -> str:
    from sssjax.config import parse_arg

    args = parse_arg(argv[0] if argv else "")
    run = Path(str(args.get("run", Path(__file__).resolve().parents[1] / "runs" / "demo" / "run"))).resolve()
    only = [v for v in str(args.get("only", "")).split("+") if v]
    unknown = [v for v in only if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"only={'+'.join(unknown)}: unknown variant(s); choose from {sorted(VARIANTS)}")
    if not (run / "config.json").is_file():
        raise SystemExit(f"run={run}: not a training run folder (no config.json); run `make demo` first")

    import numpy as np

    from sssjax.io.dataset import FootprintDataset
    from sssjax.io.session import RawPipeline, Session
    from sssjax.jobs.evaluate import evaluate_view
    from sssjax.jobs.relight import gain_options, lowrank_relighter, refined_coefficients, view_inputs
    from sssjax.io.run import load_run

    config, meta, params, predictor, step = load_run(run)
    views = list(config.data.split.validation_views)
    if not views:
        raise SystemExit(f"run={run}: its config names no validation view (data.split.validation_views)")
    ds = FootprintDataset(config.data.dataset)
    scale = float(meta["target_scale"])
    pipeline = RawPipeline.from_meta(ds.meta, f"{ds.root}/dataset.json")
    by_name = {v["name"]: v for v in ds.meta["views"]}
    variants = {n: VARIANTS[n] for n in (only or VARIANTS)}
    rows: dict[str, dict[str, dict[str, float]]] = {}
    for name in views:
        session = Session(by_name[name]["session"], pipeline=pipeline)
        view = view_inputs(session)
        coeffs, basis = predictor.coefficients(params, view, scale=scale, batch=256), predictor.basis
        for variant, change in variants.items():
            t0 = time.time()
            c = config.copy_and_resolve_references()
            c.relight.update(change)
            refined = refined_coefficients(session, view, coeffs, basis, scale=scale, **gain_options(c))
            res = evaluate_view(
                name,
                session,
                predictors={},
                view=view,
                k=ds.k,
                scale=scale,
                band_rows=16,
                batch=256,
                fig_dir=None,
                image_methods={"unet_refined": lowrank_relighter(refined, basis, view, scale=scale)},
            )
            psnr = {p: m["noiseless"]["psnr"] for p, m in res["unet_refined"].items()}
            rows.setdefault(variant, {})[name] = psnr
            print(f"{name} {variant}: mean {np.mean(list(psnr.values())):.2f} dB ({time.time() - t0:.0f} s)")
    table = _table(run, step, views, variants, rows)
    out = run.parent / "choose_defaults.md"
    out.write_text(table)
    out.with_suffix(".json").write_text(json.dumps({"run": str(run), "step": step, "rows": rows}, indent=2) + "\n")
    print(table)
    return table


def _table(run, step, views, variants, rows) -> str:
    import numpy as np

    pats = list(next(iter(next(iter(rows.values())).values())))
    lines = [
        f"# Relight defaults on the validation view(s) {', '.join(views)} ({run.name}, step {step})",
        "",
        "Refined U-Net, relit PSNR (dB) against the noiseless image, colour-corrected, inside the object mask; "
        "each row changes one relight option of the run's config.",
        "",
        "| variant | change | view | " + " | ".join(pats) + " | mean |",
        "|---|---|---|" + "---|" * (len(pats) + 1),
    ]
    for variant, change in variants.items():
        for view, psnr in rows.get(variant, {}).items():
            vals = [psnr[p] for p in pats]
            lines.append(
                f"| {variant} | {json.dumps(change) if change else '-'} | {view} | "
                + " | ".join(f"{v:.2f}" for v in vals)
                + f" | {np.mean(vals):.2f} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main(sys.argv[1:])
