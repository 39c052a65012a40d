"""The refinement's solvers on a trained run's scored views: the default (preconditioned CG, the
run's ``relight.iterations`` steps: ``solver="pcg"``) beside the reference (plain CG, 60 iterations), both inference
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

# "default": the run's own steps (relight.iterations, gain_options)
SOLVERS = {"reference": dict(solver="cg", iterations=60), "default": dict(solver="pcg")}


def main(argv: list[str]) -> str:
    import jax

    from sssjax.io.session import Session
    from sssjax.jobs.relight import gain_options, lowrank_relighter, refined_coefficients, view_inputs

    r = common.scored_run(argv)
    run, config, predictor, params, scale = r.run, r.config, r.predictor, r.params, r.scale
    lines = [
        f"# The refinement's solvers on {run.name} (step {r.step}): default (PCG, "
        f"{gain_options(config)['iterations']}) vs reference (CG, 60)",
        "",
        "Refined U-Net, relit PSNR (dB) against the noiseless image, colour-corrected, inside the object mask.",
        "",
        "| view | pattern | reference | default | default - reference |",
        "|---|---|---|---|---|",
    ]
    gaps, seconds = [], {n: [] for n in SOLVERS}
    for v in r.views:
        session = Session(v["session"], pipeline=r.pipeline)
        view = view_inputs(session)
        coeffs, basis = predictor.coefficients(params, view, scale=scale, batch=256), predictor.basis
        psnr = {}
        for name, opts in SOLVERS.items():
            t0 = time.time()
            refined = jax.block_until_ready(
                refined_coefficients(session, view, coeffs, basis, scale=scale, **{**gain_options(config), **opts})
            )
            seconds[name].append(time.time() - t0)
            methods = {"unet_refined": lowrank_relighter(refined, basis, view, scale=scale)}
            psnr[name] = common.relit_psnr(v["name"], session, view, r.ds, scale, methods)["unet_refined"]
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
    return common.write_table(run.parent / "refine_solver.md", lines)


if __name__ == "__main__":
    main(sys.argv[1:])
