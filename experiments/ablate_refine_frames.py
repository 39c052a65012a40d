"""Fewer light frames for the local refinement: which PSP periods the gather form needs.

The local refinement (:func:`sssjax.jobs.relight.local_rows`, the one that scales to the paper's
views) pays for each light frame it fits: one set of basis features and one outer product per
pixel (docs/measurements.md, "The full method at the paper's scale"). This fits the white frame
and the PSP frames of the ``n`` shortest periods of each direction only, for every ``n`` the
sessions hold, on a trained run's scored views, and scores each view's relit test patterns as
``sssjax evaluate`` does (against the noiseless image, colour-corrected, inside the object mask).
A choice of ``n`` is made on the validation view; the test views are shown beside it, not used.

    python experiments/ablate_refine_frames.py [run=runs/demo/run]

Prints a table (and writes ``RUN/../refine_frames.md``): each view's mean relit PSNR over its
test patterns per ``n``, the frames fitted after the span and the refinement's seconds.
"""

from __future__ import annotations

import sys
import time

import common


def period_subsets(records: list[dict]) -> list[list[int]]:
    """For ``n = 1 .. N`` (the fewest periods of a direction), the indices into ``records`` (a
    session's PSP frame lines) of the frames whose period is among their direction's ``n``
    shortest."""
    by_dir: dict[str, list[float]] = {}
    for r in records:
        by_dir.setdefault(r["direction"], [])
        if float(r["period"]) not in by_dir[r["direction"]]:
            by_dir[r["direction"]].append(float(r["period"]))
    most = min(len(p) for p in by_dir.values())
    out = []
    for n in range(1, most + 1):
        keep = {d: set(sorted(p)[:n]) for d, p in by_dir.items()}
        out.append([i for i, r in enumerate(records) if float(r["period"]) in keep[r["direction"]]])
    return out


def main(argv: list[str]) -> str:
    import jax
    import numpy as np

    from sssjax import gather
    from sssjax.io.session import Session
    from sssjax.jobs import relight as rl

    r = common.scored_run(argv)
    opts, damping = rl.gain_options(r.config), rl.local_options(r.config)["local_damping"]
    rows_md, counts = [], None
    for v in r.views:
        session = Session(v["session"], pipeline=r.pipeline)
        view = rl.view_inputs(session)
        coeffs = r.predictor.coefficients(r.params, view, scale=r.scale, batch=256)
        captures, w = rl.gain_captures(
            session, view, scale=r.scale, frames="psp", demosaic=opts["demosaic"], span=False
        )
        subsets = period_subsets(session.select("psp"))
        white = len(captures) - 1  # view_light_captures: the PSP frames, then the white frame
        means, secs, sizes = [], [], []
        mask = np.asarray(view["mask"], bool)
        for keep in subsets:
            idx = np.asarray(keep + [white])
            w_k, cap_k = gather.span(w[idx], captures[idx], mask)
            t0 = time.time()
            rows = jax.block_until_ready(
                rl.local_rows(session, view, coeffs, r.predictor.basis, scale=r.scale, gains=opts, damping=damping,
                              light=(cap_k, w_k))
            )  # fmt: skip
            secs.append(time.time() - t0)
            relight = rl.gather_relighter(rows, r.predictor.basis, view, scale=r.scale)
            psnr = common.relit_psnr(v["name"], session, view, r.ds, r.scale, {"local": relight})
            means.append(float(np.mean(list(psnr["local"].values()))))
            sizes.append(f"{len(idx)} -> {len(w_k)}")
        counts = counts or sizes
        role = "validation" if v["name"] in r.config.data.split.validation_views else "test"
        rows_md.append(f"| {v['name']} | {role} | " + " | ".join(f"{m:.2f}" for m in means) + " |")
        print(
            f"{v['name']}: " + ", ".join(f"n={i + 1} {m:.2f} dB {s:.1f} s" for i, (m, s) in enumerate(zip(means, secs)))
        )
    n = len(counts)
    lines = [
        f"# The local refinement's light frames on {r.run.name} (step {r.step})",
        "",
        "Mean relit PSNR (dB) over each view's test patterns, against the noiseless image, "
        "colour-corrected, inside the object mask; the white frame and the PSP frames of the n "
        "shortest periods of each direction (frames -> after the span).",
        "",
        "| view | role | " + " | ".join(f"n = {i + 1} ({c})" for i, c in enumerate(counts)) + " |",
        "|---|---|" + "---|" * n,
        *rows_md,
    ]
    return common.write_table(r.run.parent / "refine_frames.md", lines)


if __name__ == "__main__":
    main(sys.argv[1:])
