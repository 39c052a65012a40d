"""The shape refinement's solvers side by side (sssjax.inference.refine_coefficients_lowrank): plain
conjugate gradients (the reference, 60 iterations) against CG preconditioned by the fringes'
stationary part (``solver="pcg"``), at equal iteration counts, on a virtual-rig view.

    python experiments/benchmarks/bench_refine_solver.py            # the demo's size (128^2, K = 16)
    python experiments/benchmarks/bench_refine_solver.py --size large
    python experiments/benchmarks/bench_refine_solver.py --platform gpu

The view: a simulated object's true footprints and correspondence (sssjax.sim), a rank-8 + mean
+ 9-impulse basis fitted to them, the white frame and every PSP frame (55 at the demo's size)
rendered by the full-footprint splat with Gaussian noise at the sensor's level (``--noise``), a
prior whose principal-component coefficients are off by 30 % (as a network's). Every solve is
scored by the relit PSNR of the six test patterns against the true footprints' relighting inside
the object, and its objective value; printed beside the reference's and with the seconds of one
compiled run (compile not timed).
"""

from __future__ import annotations

import argparse
import os
import time

from sssjax.hostdevices import configure_host_devices


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="default", help="virtual-rig size: smoke, default or large")
    ap.add_argument("--object", default="soap")
    ap.add_argument("--iterations", default="5,10,15,20,30,60", help="iteration counts, comma-separated")
    ap.add_argument("--noise", type=float, default=0.01, help="noise sigma relative to the frames' maximum")
    ap.add_argument("--prior-error", type=float, default=0.3, help="relative error of every prior coefficient")
    ap.add_argument("--platform", default=None, help="cpu or gpu (default: JAX's default backend)")
    args = ap.parse_args()
    if args.platform:
        os.environ["JAX_PLATFORMS"] = args.platform
    configure_host_devices(count=1)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from hw.simulate import sim_config
    from sssjax import basis as basis_lib, patterns, sim, splat
    from sssjax.lowrank import splat_lowrank
    from sssjax.inference import energy_gains_lowrank, refine_coefficients_lowrank

    cfg, _ = sim_config(args.size)
    scene = sim.build_scene(jax.random.key(3), args.object, "front", cfg)
    fp = np.asarray(sim.footprints.to_tiles(scene.footprints))
    obj = np.asarray(scene.object_mask) & np.asarray(scene.lit)
    corr = np.where(obj[..., None], np.asarray(scene.correspondence), np.nan)
    hp, wp = cfg.projector_shape
    h, w = cfg.camera_shape
    b = jnp.asarray(basis_lib.fit_basis(fp[obj], 8, deltas=9))
    truth = np.zeros((h, w, b.shape[0], 3), np.float32)
    truth[obj] = np.asarray(basis_lib.project(jnp.asarray(fp[obj]), b))
    light = [np.ones((hp, wp, 3), np.float32)] + [
        np.repeat(
            patterns.psp_fringe(hp, wp, period=f.period, step=f.step, steps=f.steps, direction=f.direction)[..., None],
            3,
            -1,
        )
        for f in patterns.psp_schedule((hp, wp))
    ]
    wts = splat.sample_projector(jnp.asarray(np.stack(light)), jnp.asarray(corr))
    full = jnp.asarray(fp * obj[..., None, None, None])
    clean = np.stack([np.asarray(splat.splat(full, wts[i : i + 1]))[0] for i in range(len(light))])
    rng = np.random.default_rng(0)
    frames = jnp.asarray(clean + args.noise * clean.max() * rng.standard_normal(clean.shape).astype(np.float32))
    prior = truth.copy()
    prior *= 1 + args.prior_error * rng.standard_normal(prior.shape).astype(np.float32)
    prior = jnp.asarray(prior)
    m = jnp.asarray(obj)
    tests = patterns.relight_test_patterns(hp, wp)
    names = list(patterns.TEST_PATTERNS)
    tw = splat.sample_projector(jnp.asarray(np.stack([tests[n] for n in names]), jnp.float32), jnp.asarray(corr))
    ref_img = np.stack([np.asarray(splat.splat(full, tw[i : i + 1]))[0] for i in range(len(names))])
    relit = jax.jit(lambda a: splat_lowrank(jnp.where(m[..., None, None], a, 0.0), b, tw))

    def score(a) -> list[float]:
        img = np.asarray(relit(a))
        return [
            float(10 * np.log10(ref_img[i].max() ** 2 / np.mean((img[i][obj] - ref_img[i][obj]) ** 2)))
            for i in range(len(names))
        ]

    def objective(a) -> float:
        r = (splat_lowrank(jnp.where(m[..., None, None], a, 0.0), b, wts) - frames) * m[None, ..., None]
        return float(jnp.sum(r**2))

    where = f"{args.object} at {args.size} ({h}x{w}, K = {cfg.k}), {len(light)} light frames"
    print(f"device: {jax.devices()[0].device_kind}; {where}")
    # The gains step: a prior of the right shapes but each pixel's energy off by --prior-error.
    dim = truth * (1 + args.prior_error * rng.standard_normal(truth.shape[:2] + (1, 3))).astype(np.float32)
    steps = {
        "gains": (
            jnp.asarray(dim),
            lambda a, s, n: a * energy_gains_lowrank(a, b, wts, frames, m, where=m, iterations=n, solver=s)[:, :, None],
        ),
        "shapes": (prior, lambda a, s, n: refine_coefficients_lowrank(a, b, wts, frames, m, iterations=n, solver=s)),
    }
    print(
        "| step | solver | iterations | seconds | relit PSNR (dB, mean of 6) | worst pattern minus reference (dB) "
        "| data residual / reference's |"
    )
    print("|---|---|---|---|---|---|---|")
    for step, (start, solve) in steps.items():
        ref = solve(start, "cg", 60)
        ref_scores, ref_obj = score(ref), objective(ref)
        print(f"| {step} | prior | 0 | - | {np.mean(score(start)):.2f} | | {objective(start) / ref_obj:.3f} |")
        for solver in ("cg", "pcg"):
            for it in [int(v) for v in args.iterations.split(",")]:
                compiled = jax.jit(lambda a, s=solver, n=it: solve(a, s, n)).lower(start).compile()
                t = time.perf_counter()
                got = jax.block_until_ready(compiled(start))
                dt = time.perf_counter() - t
                sc = score(got)
                worst = min(g - r for g, r in zip(sc, ref_scores))
                ratio = objective(got) / ref_obj
                print(
                    f"| {step} | {solver} | {it} | {dt:.2f} | {np.mean(sc):.2f} | {worst:+.2f} | {ratio:.3f} |",
                    flush=True,
                )
        print(f"(reference: {step} by CG, 60 iterations: {np.mean(ref_scores):.2f} dB)")


if __name__ == "__main__":
    main()
