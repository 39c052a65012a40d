"""Is the local refinement's gap to the image-wide one the virtual rig's transport?

The virtual rig renders every capture with the splat: pixel ``x`` sends out a footprint made from
its *own* material (``sssjax.sim.scene``). So its light transport ``T[y, x] = F_x[y - x + K//2]``
is built by columns, which is exactly how the image-wide refinement models it; the local
refinement (:mod:`sssjax.gather`) models it by rows, ``G_y``. Physical transport is reciprocal,
``T[y, x] = T[x, y]`` up to the light's entry and exit factors, so its rows and columns are alike;
the virtual rig's is not.

This takes each scored view of a trained run, its true footprints (``gt/footprints.npy``) on the
decoded object mask and two transports made from them:
- ``rig``: the rig's own (by columns);
- ``reciprocal``: ``(T + T^T) / 2`` (:func:`sssjax.sim.footprints.reciprocal`; the simulator's
  ``SimConfig.reciprocal`` makes the same of each source's light per unit entering light);

renders the view's light frames from each (noiseless unless ``noise``, on their span; the same weights as the
captures'), refines the U-Net's prediction from them by both solvers with the run's options, and
scores the relit test patterns against the same transport's own relighting (PSNR inside the mask,
the peak of each true image), with the raw prediction beside them.

    python experiments/reciprocal_transport.py [run=runs/demo/run] [noise=0.01]

``noise``: Gaussian noise of this standard deviation, relative to each frame's peak, added to the
rendered light frames (a fixed key; default 0, noiseless).

Prints a table (and writes ``RUN/../reciprocal_transport.md``). docs/fidelity.md, "A local refinement".
"""

from __future__ import annotations

import sys

import common


def symmetric_part(footprints):
    """``(H, W, K, K, C)`` footprints of ``(T + T^T) / 2`` for the transport ``T`` of
    ``footprints`` (:func:`sssjax.sim.footprints.reciprocal`, in the tile layout), and
    ``||T - T^T|| / ||T||`` (over the offsets both keep)."""
    import numpy as np

    from sssjax.sim.footprints import reciprocal

    om = np.transpose(footprints, (2, 3, 0, 1, 4))
    sym = np.asarray(reciprocal(om))
    kept = np.array(om)
    lo = 2 * (om.shape[0] // 2) - (om.shape[0] - 1)  # an even K's offset -K/2 is dropped (reciprocal)
    kept[:lo], kept[:, :lo] = 0, 0
    asym = 2 * np.linalg.norm(kept - sym) / np.linalg.norm(kept)  # sym = (T + T^T) / 2 of the kept offsets
    return np.transpose(sym, (2, 3, 0, 1, 4)), float(asym)


def main(argv: list[str]) -> str:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sssjax import patterns
    from sssjax.io.ground_truth import read_ground_truth
    from sssjax.io.session import Session
    from sssjax.jobs import relight as rl
    from sssjax.splat import projector_light, splat

    args = dict(a.split("=", 1) for a in argv if "=" in a)
    try:
        noise = float(args.get("noise", 0))
    except ValueError:
        noise = -1.0
    if not noise >= 0:
        raise SystemExit(f"noise={args['noise']!r}: expected a standard deviation >= 0, relative to a frame's peak")
    r = common.scored_run([f"run={args['run']}"] if "run" in args else [])
    key = jax.random.key(0)
    opts, damping = rl.gain_options(r.config), rl.local_options(r.config)["local_damping"]
    names = ", ".join(patterns.TEST_PATTERNS)
    lines = [f"# Local against image-wide refinement on the rig's and on a reciprocal transport ({r.run.name})",
             "", "Relit PSNR (dB) against the same transport's relighting, inside the object mask, light "
             f"frames with noise {noise:g} of their peak; mean over {names} (and the worst pattern's "
             "local - image-wide).", "",
             "| view | transport | asymmetry | unet | image-wide | local | local - image-wide (worst) |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for v in r.views:
        session = Session(v["session"], pipeline=r.pipeline)
        view = rl.view_inputs(session)
        m = np.asarray(view["mask"], bool)
        f_rig = np.asarray(read_ground_truth(v["session"])["footprints"], np.float32) * m[:, :, None, None, None]
        f_sym, asym = symmetric_part(f_rig)
        _, w = rl.gain_captures(session, view, scale=r.scale, frames=opts["frames"], demosaic=opts["demosaic"])
        corr = jnp.asarray(np.where(m[..., None], view["correspondence"], np.nan), jnp.float32)
        proj = session.meta["projector"]
        pats = patterns.relight_test_patterns(proj["height"], proj["width"])
        stack = jnp.asarray(np.stack([pats[p] for p in patterns.TEST_PATTERNS]), jnp.float32)
        wp = projector_light(stack, corr, rl.view_extent(view))
        coeffs = r.predictor.coefficients(r.params, view, scale=r.scale, batch=256)
        pb = r.predictor.basis
        for name, f in (("rig", f_rig), ("reciprocal", f_sym)):
            fj = jnp.asarray(f)
            frames = jnp.asarray(splat(fj, w)) * r.scale
            peak = jnp.max(jnp.abs(frames), axis=(1, 2, 3), keepdims=True)
            frames = frames + noise * peak * jax.random.normal(jax.random.fold_in(key, len(lines)), frames.shape)
            light = (frames, w)
            truth = np.asarray(splat(fj, wp))
            image = rl.refined_coefficients(session, view, coeffs, pb, scale=r.scale, light=light, **opts)
            rows = rl.local_rows(session, view, coeffs, pb, scale=r.scale, gains=opts, damping=damping, light=light)
            got = {
                "unet": rl.lowrank_relighter(coeffs, pb, view, scale=r.scale)(stack),
                "image": rl.lowrank_relighter(image, pb, view, scale=r.scale)(stack),
                "local": rl.gather_relighter(rows, pb, view, scale=r.scale)(stack),
            }
            db = {
                k: [float(10 * np.log10(truth[p].max() ** 2 / np.mean((g[p][m] - truth[p][m]) ** 2)))
                    for p in range(len(stack))]
                for k, g in got.items()
            }  # fmt: skip
            gap = [a - b for a, b in zip(db["local"], db["image"])]
            cells = " | ".join(f"{np.mean(db[k]):.2f}" for k in ("unet", "image", "local"))
            lines.append(f"| {v['name']} | {name} | {asym if name == 'rig' else 0.0:.3f} | {cells} | "
                         f"{np.mean(gap):+.2f} ({min(gap):+.2f}) |")  # fmt: skip
            print(lines[-1], flush=True)
    lines += ["", "asymmetry: ||T - T^T|| / ||T|| of the transport on the mask."]
    return common.write_table(r.run.parent / "reciprocal_transport.md", lines)


if __name__ == "__main__":
    main(sys.argv[1:])
