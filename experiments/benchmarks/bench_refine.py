"""The inference refinement's cost (sssjax.inference): energy gains alone (the step before session 9)
beside gains + shape refinement, on the white frame and every PSP capture (55 frames), rank 8 +
mean + 9 impulses, K = 16 (the demo's basis size), at growing image sizes.

    python experiments/benchmarks/bench_refine.py            # 128^2, 256^2, 512^2 (--sizes)
    python experiments/benchmarks/bench_refine.py --quick    # 128^2 only
    python experiments/benchmarks/bench_refine.py --platform gpu

Prints seconds per view for each step (compiled ahead, not timed) and the ratio, and
the per-pixel cost, from which a full-resolution view's time follows (both steps are FFT
convolutions: linear in pixels). Inputs are random (the solvers' cost does not depend on them).
"""

from __future__ import annotations

import argparse
import os
import time

from sssjax.hostdevices import configure_host_devices


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="128 x 128 only")
    ap.add_argument("--sizes", default="128,256,512", help="image sides, comma-separated")
    ap.add_argument("--platform", default=None, help="cpu or gpu (default: JAX's default backend)")
    ap.add_argument("--frames", type=int, default=55, help="captures fitted (55: the white + 54 PSP frames)")
    args = ap.parse_args()
    if args.platform:
        os.environ["JAX_PLATFORMS"] = args.platform
    configure_host_devices(count=1)
    import jax
    import jax.numpy as jnp

    from sssjax.inference import energy_gains_lowrank, refine_coefficients_lowrank

    print(f"device: {jax.devices()[0].device_kind}; {args.frames} captures, R' = 18, K = 16, C = 3")
    print("| size | gains (s) | gains + shapes (s) | ratio | shapes per Mpixel (s) |")
    print("|---|---|---|---|---|")
    key = jax.random.key(0)
    for n in (128,) if args.quick else [int(v) for v in args.sizes.split(",")]:
        k1, k2, k3, k4 = jax.random.split(jax.random.fold_in(key, n), 4)
        basis = jax.random.normal(k1, (18, 16, 16, 3)) / 16.0
        coeffs = jax.random.uniform(k2, (n, n, 18, 3))
        weights = jax.random.uniform(k3, (args.frames, n, n, 3))
        frames = jax.random.uniform(k4, (args.frames, n, n, 3))
        mask = jnp.ones((n, n), bool)

        def gains_only(coeffs, basis, weights, frames, mask):
            g = energy_gains_lowrank(coeffs, basis, weights, frames, mask, where=mask)
            return coeffs * g[:, :, None, :]

        def both(coeffs, basis, weights, frames, mask):
            a = gains_only(coeffs, basis, weights, frames, mask)
            return refine_coefficients_lowrank(a, basis, weights, frames, mask)

        args_ = (coeffs, basis, weights, frames, mask)
        times = []
        for fn in (gains_only, both):
            compiled = jax.jit(fn).lower(*args_).compile()  # compiled outside the timing, run once
            t = time.perf_counter()
            jax.block_until_ready(compiled(*args_))
            times.append(time.perf_counter() - t)
        mpix = n * n / 1e6
        print(
            f"| {n} x {n} | {times[0]:.2f} | {times[1]:.2f} | {times[1] / times[0]:.1f}x | "
            f"{(times[1] - times[0]) / mpix:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
