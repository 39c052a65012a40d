"""Light from outside the object mask: both refinements with their sources grown past the mask.

The refinements and the relighting model only the light the object mask's pixels send
(``m w`` in docs/fidelity.md). Where pixels beside the mask send light into it (a reciprocal
transport's table beside the object, a lit table's inter-reflection, a mask that misses the
object's rim), the captures hold light no modelled source can explain. This refines and relights
each scored view of a trained run with the sources grown by ``n`` px past the decoded mask (the
U-Net's prediction there is the prior, as inside), for every ``n`` of ``margins``, and scores
inside the decoded mask as ``sssjax evaluate`` does (against the noiseless image, colour-corrected).

    python experiments/ablate_source_margin.py [run=runs/demo/run] [margins=0,2,4]

Prints a table (and writes ``RUN/../source_margin.md``): each view's mean relit PSNR over its test
patterns, image-wide and local, per margin. docs/fidelity.md, "The gap is the virtual rig's
transport".
"""

from __future__ import annotations

import sys

import common


def main(argv: list[str]) -> str:
    import numpy as np
    from scipy import ndimage

    from sssjax.io.session import Session
    from sssjax.jobs import relight as rl

    args = dict(a.split("=", 1) for a in argv if "=" in a)
    margins = common.int_list(args, "margins", "0,2,4", least=0, what="pixel counts", example="0,2,4")
    r = common.scored_run([f"run={args['run']}"] if "run" in args else [])
    opts, damping = rl.gain_options(r.config), rl.local_options(r.config)["local_damping"]
    cols = [f"{kind}, {n} px" for n in margins for kind in ("image-wide", "local")]
    lines = [f"# Sources grown past the object mask ({r.run.name}, step {r.step})", "",
             "Mean relit PSNR (dB) over the test patterns, against the noiseless image, inside the decoded mask.",
             "", "| view | " + " | ".join(cols) + " |", "|---" + "|---" * len(cols) + "|"]  # fmt: skip
    for v in r.views:
        session = Session(v["session"], pipeline=r.pipeline)
        view = rl.view_inputs(session)
        coeffs = r.predictor.coefficients(r.params, view, scale=r.scale, batch=256)
        pb = r.predictor.basis
        methods = {}
        for n in margins:
            grown = dict(view, mask=ndimage.binary_dilation(view["mask"], iterations=n) if n else view["mask"])
            light = rl.gain_captures(session, grown, scale=r.scale, frames=opts["frames"], demosaic=opts["demosaic"])
            image = rl.refined_coefficients(session, grown, coeffs, pb, scale=r.scale, light=light, **opts)
            methods[f"image-wide, {n} px"] = rl.lowrank_relighter(image, pb, grown, scale=r.scale)
            rows = rl.local_rows(session, grown, coeffs, pb, scale=r.scale, gains=opts, damping=damping, light=light)
            methods[f"local, {n} px"] = rl.gather_relighter(rows, pb, grown, scale=r.scale)
        psnr = common.relit_psnr(v["name"], session, view, r.ds, r.scale, methods)
        lines.append(f"| {v['name']} | " + " | ".join(f"{np.mean(list(psnr[c].values())):.2f}" for c in cols) + " |")
        print(lines[-1], flush=True)
    return common.write_table(r.run.parent / "source_margin.md", lines)


if __name__ == "__main__":
    main(sys.argv[1:])
