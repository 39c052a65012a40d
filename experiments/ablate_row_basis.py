"""The local refinement's rows in a basis of their own: is the gather form's gap to the image-wide
refinement the footprint basis' reach for rows?

The local refinement (:mod:`sssjax.gather`) holds each receiver's row of the light transport
(``G_y[t] = F_{y - t + K//2}[t]``, :func:`sssjax.gather.transport_rows`) in the footprint basis,
which was fitted to footprints (the sources' columns). This measures, on a trained run's dataset
and scored views:

1. how much of the rows' variance the footprint basis holds, beside the footprints' own (the
   dot-fitted coefficient fields of every view, and the dataset's targets), and a basis fitted to
   the *training* views' rows (principal components, ``ranks``);
2. the rows' representation ceiling: the exact rows of each scored view's dot-fitted field
   projected onto a basis and relit, against the splat of the same field (PSNR over the mask,
   peak of the splat's images);
3. the local refinement in each row basis (its prior: the predicted field's rows projected onto
   it), beside the footprint basis' and the image-wide refinement, relit PSNR scored as ``sssjax
   evaluate`` does (against the noiseless image, colour-corrected, inside the object mask).

    python experiments/ablate_row_basis.py [run=runs/demo/run] [ranks=17,31,53]

(``ranks``: each row basis' principal components beside the mean; its own argument, after ``run=``.)

Prints the tables (and writes ``RUN/../row_basis.md``). docs/fidelity.md, "A local refinement".
"""

from __future__ import annotations

import sys

import common


def field(coeffs, basis, mask):
    """``(H, W, K, K, C)`` footprints of a coefficient map, zero off ``mask``."""
    import numpy as np

    f = np.einsum("hwrc,rkjc->hwkjc", np.asarray(coeffs, np.float32), np.asarray(basis, np.float32))
    return f * np.asarray(mask, np.float32)[:, :, None, None, None]


def main(argv: list[str]) -> str:
    import jax.numpy as jnp
    import numpy as np

    from sssjax import patterns
    from sssjax.basis import explained_variance, fit_basis
    from sssjax.gather import transport_rows
    from sssjax.io.session import Session
    from sssjax.jobs import relight as rl

    args = dict(a.split("=", 1) for a in argv if "=" in a)
    ranks = common.int_list(args, "ranks", "17,31,53", least=1, what="principal-component counts", example="17,31")
    r = common.scored_run([f"run={args['run']}"] if "run" in args else [])
    root = r.ds.root
    basis = np.load(f"{root}/basis.npy")
    dense, dmask = np.load(f"{root}/dense_coeffs.npy", mmap_mode="r"), np.load(f"{root}/dense_mask.npy")
    names = [v["name"] for v in r.ds.meta["views"]]
    train = [names.index(n) for n in r.ds.meta["basis_views"]]
    rows_of = {i: transport_rows(field(dense[i], basis, dmask[i]), dmask[i])[dmask[i]] for i in range(len(names))}
    bases = {"footprint": basis}
    bases.update({f"rows {k + 1}": fit_basis(np.concatenate([rows_of[i] for i in train]), rank=k) for k in ranks})
    targets, view_id = np.load(f"{root}/targets.npy", mmap_mode="r"), np.load(f"{root}/view_id.npy")
    lines = [f"# The local refinement's rows in a basis of their own ({r.run.name}, step {r.step})", "",
             "## 1. Variance held (row bases fitted on the training views' rows: "
             + ", ".join(r.ds.meta["basis_views"]) + ")", "",
             "| view | targets, footprint basis | rows, " + " | rows, ".join(bases) + " |",
             "|---|---" + "|---" * len(bases) + "|"]  # fmt: skip
    for i, n in enumerate(names):
        sel = view_id == i
        held_t = explained_variance(np.asarray(targets[sel], np.float32), basis) if sel.any() else float("nan")
        cells = " | ".join(f"{100 * explained_variance(rows_of[i], b):.2f} %" for b in bases.values())
        lines.append(f"| {n}{' (train)' if i in train else ''} | {100 * held_t:.2f} % | {cells} |")
    del rows_of
    opts, damping = rl.gain_options(r.config), rl.local_options(r.config)["local_damping"]
    ceiling, scores = {}, {}
    for v in r.views:
        i = names.index(v["name"])
        session = Session(v["session"], pipeline=r.pipeline)
        view = rl.view_inputs(session)
        proj = session.meta["projector"]
        pats = patterns.relight_test_patterns(proj["height"], proj["width"])
        stack = np.stack([pats[p] for p in patterns.TEST_PATTERNS]).astype(np.float32)
        # 2. The ceiling: the exact rows of the dot-fitted field, projected and relit.
        fitted = np.where(dmask[i][..., None, None], dense[i], 0).astype(np.float32)
        ref = rl.lowrank_relighter(jnp.asarray(fitted), jnp.asarray(basis), view, scale=1.0)(stack)
        m = np.asarray(view["mask"]) & dmask[i]
        g = transport_rows(field(fitted, basis, dmask[i]), dmask[i])
        ceiling[v["name"]] = {}
        for bn, b in bases.items():
            rows = np.einsum("hwkjc,rkjc->hwrc", g, b).astype(np.float32)
            out = rl.gather_relighter(jnp.asarray(rows), jnp.asarray(b), view, scale=1.0)(stack)
            err = [np.mean((out[p][m] - ref[p][m]) ** 2) for p in range(len(stack))]
            ceiling[v["name"]][bn] = [float(10 * np.log10(ref.max() ** 2 / e)) for e in err]
        del g
        # 3. The local refinement in each basis, beside the image-wide one.
        coeffs = r.predictor.coefficients(r.params, view, scale=r.scale, batch=256)
        pb = r.predictor.basis
        light = rl.gain_captures(session, view, scale=r.scale, frames=opts["frames"], demosaic=opts["demosaic"])
        image = rl.refined_coefficients(session, view, coeffs, pb, scale=r.scale, light=light, **opts)
        methods = {"image-wide": rl.lowrank_relighter(image, pb, view, scale=r.scale)}
        pred_rows = transport_rows(field(coeffs, pb, view["mask"]), np.asarray(view["mask"]))
        for bn, b in bases.items():
            prior = coeffs if bn == "footprint" else jnp.asarray(np.einsum("hwkjc,rkjc->hwrc", pred_rows, b))
            rows = rl.local_rows(session, view, prior, jnp.asarray(b), scale=r.scale, gains=opts, damping=damping,
                                 light=light)  # fmt: skip
            methods[f"local, {bn}"] = rl.gather_relighter(rows, jnp.asarray(b), view, scale=r.scale)
        del pred_rows
        scores[v["name"]] = common.relit_psnr(v["name"], session, view, r.ds, r.scale, methods)
        print(f"{v['name']}: done", flush=True)
    lines += ["", "## 2. The rows' ceiling: exact rows projected and relit, against the splat (dB, "
              + ", ".join(patterns.TEST_PATTERNS) + ")", "", "| view | " + " | ".join(bases) + " |",
              "|---" + "|---" * len(bases) + "|"]  # fmt: skip
    for name, c in ceiling.items():
        lines.append(f"| {name} | " + " | ".join(" / ".join(f"{x:.1f}" for x in c[b]) for b in bases) + " |")
    cols = list(next(iter(scores.values())))
    lines += ["", "## 3. Relit PSNR, mean over the test patterns (worst pattern minus image-wide)", "",
              "| view | " + " | ".join(cols) + " |", "|---" + "|---" * len(cols) + "|"]  # fmt: skip
    for name, s in scores.items():
        ref = s["image-wide"]
        cells = [f"{np.mean(list(s[c].values())):.2f}" + ("" if c == "image-wide" else
                 f" ({min(s[c][p] - ref[p] for p in ref):+.2f})") for c in cols]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return common.write_table(r.run.parent / "row_basis.md", lines)


if __name__ == "__main__":
    main(sys.argv[1:])
