"""The refinement's solvers on a trained run's scored views: the default (preconditioned CG, 15
iterations: ``solver="pcg"``) beside the reference (plain CG, 60 iterations), both inference
steps (energy gains, shape refinement), every test pattern relit and scored against the noiseless
image as ``sssjax evaluate`` does (colour-corrected, inside the object mask).

    python experiments/compare_refine_solver.py [run=runs/demo/run]

The views: the run's validation views and its held-out views and objects
(``config.data.split``). Prints a table (and writes ``RUN/../refine_solver.md``) with each
pattern's PSNR by both and the difference, and each solve's seconds.
"""

from __future__ import annotations

import sys
import time

import common

SOLVERS = {"reference": dict(solver="cg", iterations=60), "default": dict(solver="pcg", iterations=15)}


def main(argv: list[str]) -> str:
    import jax

    from sssjax.config import parse_arg
    from sssjax.io.dataset import FootprintDataset
    from sssjax.io.session import RawPipeline, Session
    from sssjax.jobs.evaluate import evaluate_view
    from sssjax.jobs.relight import gain_options, lowrank_relighter, refined_coefficients, view_inputs
    from sssjax.io.run import load_run

    run = common.run_folder(parse_arg(argv[0] if argv else ""))
    config, meta, params, predictor, step = load_run(run)
    ds = FootprintDataset(config.data.dataset)
    views = common.scored_views(config, ds.meta["views"])
    scale = float(meta["target_scale"])
    pipeline = RawPipeline.from_meta(ds.meta, f"{ds.root}/dataset.json")
    lines = [
        f"# The refinement's solvers on {run.name} (step {step}): default (PCG, 15) vs reference (CG, 60)",
        "",
        "Refined U-Net, relit PSNR (dB) against the noiseless image, colour-corrected, inside the object mask.",
        "",
        "| view | pattern | reference | default | default - reference |",
        "|---|---|---|---|---|",
    ]
    gaps, seconds = [], {n: [] for n in SOLVERS}
    for v in views:
        session = Session(v["session"], pipeline=pipeline)
        view = view_inputs(session)
        coeffs, basis = predictor.coefficients(params, view, scale=scale, batch=256), predictor.basis
        psnr = {}
        for name, opts in SOLVERS.items():
            t0 = time.time()
            refined = jax.block_until_ready(
                refined_coefficients(session, view, coeffs, basis, scale=scale, **{**gain_options(config), **opts})
            )
            seconds[name].append(time.time() - t0)
            res = evaluate_view(
                v["name"], session, predictors={}, view=view, k=ds.k, scale=scale, band_rows=16, batch=256,
                fig_dir=None, image_methods={"unet_refined": lowrank_relighter(refined, basis, view, scale=scale)},
            )  # fmt: skip
            psnr[name] = {p: m["noiseless"]["psnr"] for p, m in res["unet_refined"].items()}
        for p in psnr["reference"]:
            d = psnr["default"][p] - psnr["reference"][p]
            gaps.append(d)
            lines.append(f"| {v['name']} | {p} | {psnr['reference'][p]:.2f} | {psnr['default'][p]:.2f} | {d:+.3f} |")
        ref_s, new_s = seconds["reference"][-1], seconds["default"][-1]
        print(f"{v['name']}: done ({ref_s:.0f} s reference, {new_s:.0f} s default)", flush=True)
    lines += [
        "",
        f"Default minus reference: {min(gaps):+.3f} to {max(gaps):+.3f} dB over {len(gaps)} view-patterns. "
        f"Seconds per view (both steps, first includes compiles): reference "
        + ", ".join(f"{s:.0f}" for s in seconds["reference"])
        + "; default "
        + ", ".join(f"{s:.0f}" for s in seconds["default"])
        + ".",
    ]
    table = "\n".join(lines) + "\n"
    (run.parent / "refine_solver.md").write_text(table)
    print(table)
    return table


if __name__ == "__main__":
    main(sys.argv[1:])
