"""The image-wide refinement (:func:`sssjax.jobs.relight.refined_coefficients`: energy gains, then
the coefficients, by preconditioned CG) solved on the object mask's box
(:func:`sssjax.inference.support_box`, the default) beside the same solves on the whole image (the
code before the box), on a trained run's scored views: each view's seconds (compiled ahead: each
is run twice, the second timed) and every test pattern's relit PSNR against the noiseless image,
as ``sssjax evaluate`` scores it (colour-corrected, inside the object mask).

    python experiments/compare_refine_box.py [run=runs/demo/run]

Prints a table (and writes ``RUN/../refine_box.md``).
"""

from __future__ import annotations

import sys
import time

import common


def _timed(fn, repeats: int = 2):
    """``fn()``'s result and the wall seconds of its last call (the first compiles)."""
    import jax

    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        seconds = time.perf_counter() - t0
    return out, seconds


def main(argv: list[str]) -> str:
    from sssjax.io.session import Session
    from sssjax.jobs import relight as rl

    r = common.scored_run(argv)
    run, predictor, params, scale = r.run, r.predictor, r.params, r.scale
    opts = rl.gain_options(r.config)
    lines = [
        f"# The image-wide refinement on the mask's box against the whole image, {run.name} (step {r.step})",
        "",
        "Relit PSNR (dB) against the noiseless image, colour-corrected, inside the object mask.",
        "",
        "| view | box (rows x cols of H x W) | whole image s | box s | pattern | whole image | box | box - whole |",
        "|---|---|---|---|---|---|---|---|",
    ]
    gaps, ratios = [], []
    for v in r.views:
        session = Session(v["session"], pipeline=r.pipeline)
        view = rl.view_inputs(session)
        coeffs, basis = predictor.coefficients(params, view, scale=scale, batch=256), predictor.basis
        light = rl.gain_captures(session, view, scale=scale, frames=opts["frames"], demosaic=opts["demosaic"])
        maps, secs = {}, {}
        for name in ("whole", "box"):
            maps[name], secs[name] = _timed(
                lambda: rl.refined_coefficients(
                    session, view, coeffs, basis, scale=scale, light=light, box=name == "box", **opts
                )
            )
        rows, cols = rl.support_box(view["mask"])
        h, w = view["mask"].shape
        shape = f"{rows.stop - rows.start} x {cols.stop - cols.start} of {h} x {w}"
        methods = {n: rl.lowrank_relighter(c, basis, view, scale=scale) for n, c in maps.items()}
        psnr = common.relit_psnr(v["name"], session, view, r.ds, scale, methods)
        ratios.append(secs["whole"] / secs["box"])
        for i, p in enumerate(psnr["box"]):
            d = psnr["box"][p] - psnr["whole"][p]
            gaps.append(d)
            head = f"{v['name']} | {shape} | {secs['whole']:.1f} | {secs['box']:.1f}" if i == 0 else " | | |"
            lines.append(f"| {head} | {p} | {psnr['whole'][p]:.2f} | {psnr['box'][p]:.2f} | {d:+.3f} |")
        print(f"{v['name']}: whole {secs['whole']:.1f} s, box {secs['box']:.1f} s", flush=True)
    lines += [
        "",
        f"Box minus whole image: {min(gaps):+.3f} to {max(gaps):+.3f} dB over {len(gaps)} view-patterns; "
        f"the box is {min(ratios):.1f}-{max(ratios):.1f}x faster.",
    ]
    return common.write_table(run.parent / "refine_box.md", lines)


if __name__ == "__main__":
    main(sys.argv[1:])
