"""The refinement in the gather form (:mod:`sssjax.gather`: each pixel's transport row refined in
closed form) beside the image-wide default (:func:`sssjax.jobs.relight.refined_coefficients`:
energy gains, then the coefficients, by preconditioned CG over the whole view), on a trained run's
scored views, every test pattern relit and scored against the noiseless image as ``sssjax
evaluate`` does (colour-corrected, inside the object mask).

    python experiments/compare_gather.py [run=runs/demo/run]
    python experiments/compare_gather.py report=runs/mitsuba-common/report/report.json [report=...]

Prints a table (and writes ``RUN/../gather_solver.md``): each pattern's PSNR by both, the raw
prediction's, and each refinement's seconds. With ``report=`` (repeatable) it recomputes nothing:
it reads ``sssjax evaluate``'s ``report.json`` files, which score both refinements
(``unet_refined``, ``unet_local``), and prints each scored view's local - image-wide per pattern
against the noiseless image (e.g. the Mitsuba scenes beside the virtual rig's demo).
"""

from __future__ import annotations

import sys
import time

import common


def report_gaps(paths: list[str]) -> str:
    """The table of ``report=`` mode (module docstring): one row per report and scored view."""
    import json
    from pathlib import Path

    import numpy as np

    lines = ["| report | view | role | local - image-wide per pattern (dB) | mean | range |"]
    lines.append("|---|---|---|---|---|---|")
    for path in paths:
        f = Path(path)
        if not f.is_file():
            raise SystemExit(f"report={path!r}: no such report.json (sssjax evaluate writes REPORT/report.json)")
        rep = json.loads(f.read_text())
        for view, methods in rep["relit"].items():
            if "unet_local" not in methods or "unet_refined" not in methods:
                continue
            gaps = {
                p: methods["unet_local"][p]["noiseless"]["psnr"] - methods["unet_refined"][p]["noiseless"]["psnr"]
                for p in methods["unet_refined"]
            }
            cells = ", ".join(f"{p} {d:+.2f}" for p, d in gaps.items())
            d = list(gaps.values())
            role = rep.get("roles", {}).get(view, "")
            lines.append(f"| {f.parent.parent.name} | {view} | {role} | {cells} | {np.mean(d):+.2f} | "
                         f"{min(d):+.2f} to {max(d):+.2f} |")  # fmt: skip
    table = "\n".join(lines) + "\n"
    print(table)
    return table


def main(argv: list[str]) -> str:
    reports = [a.split("=", 1)[1] for a in argv if a.startswith("report=")]
    if reports:
        return report_gaps(reports)
    import jax
    import numpy as np

    from sssjax.io.session import Session
    from sssjax.jobs import relight as rl

    r = common.scored_run(argv)
    run, config, predictor, params, scale = r.run, r.config, r.predictor, r.params, r.scale
    opts, damping = rl.gain_options(config), rl.local_options(config)["local_damping"]
    lines = [
        f"# The refinement in the gather form on {run.name} (step {r.step})",
        "",
        "Relit PSNR (dB) against the noiseless image, colour-corrected, inside the object mask.",
        "",
        "| view | pattern | unet | image-wide (PCG) | gather | gather - image-wide |",
        "|---|---|---|---|---|---|",
    ]
    gaps, secs = [], {"image-wide": [], "gather": []}
    for v in r.views:
        session = Session(v["session"], pipeline=r.pipeline)
        view = rl.view_inputs(session)
        coeffs, basis = predictor.coefficients(params, view, scale=scale, batch=256), predictor.basis
        t0 = time.time()
        ref = jax.block_until_ready(rl.refined_coefficients(session, view, coeffs, basis, scale=scale, **opts))
        secs["image-wide"].append(time.time() - t0)
        t0 = time.time()
        rows = jax.block_until_ready(
            rl.local_rows(session, view, coeffs, basis, scale=scale, gains=opts, damping=damping)
        )
        secs["gather"].append(time.time() - t0)
        methods = {
            "unet": rl.lowrank_relighter(coeffs, basis, view, scale=scale),
            "image": rl.lowrank_relighter(ref, basis, view, scale=scale),
            "gather": rl.gather_relighter(rows, basis, view, scale=scale),
        }
        psnr = common.relit_psnr(v["name"], session, view, r.ds, scale, methods)
        for p in psnr["image"]:
            d = psnr["gather"][p] - psnr["image"][p]
            gaps.append(d)
            cells = " | ".join(f"{psnr[n][p]:.2f}" for n in methods)
            lines.append(f"| {v['name']} | {p} | {cells} | {d:+.2f} |")
        print(f"{v['name']}: image-wide {secs['image-wide'][-1]:.1f} s, gather {secs['gather'][-1]:.1f} s")
    lines += [
        "",
        f"Gather minus image-wide: {min(gaps):+.2f} to {max(gaps):+.2f} dB (mean {np.mean(gaps):+.2f}) over "
        f"{len(gaps)} view-patterns. Seconds per view (first includes compiles): image-wide "
        + ", ".join(f"{s:.0f}" for s in secs["image-wide"])
        + "; gather "
        + ", ".join(f"{s:.1f}" for s in secs["gather"])
        + ".",
    ]
    return common.write_table(run.parent / "gather_solver.md", lines)


if __name__ == "__main__":
    main(sys.argv[1:])
