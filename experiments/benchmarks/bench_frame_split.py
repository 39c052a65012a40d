"""The image-wide refinement with the view's captures split over the local devices
(sssjax.inference.frame_mesh, what `sssjax relight` passes) beside the same two solves on one
device (the peer): energy gains then shape refinement, 8 preconditioned steps each (the config's
relight.iterations), at the size of the CLI relight case of docs/measurements.md (the object's box
128 x 160, rank 17 + mean, K = 32, 25 light frames on their span).

    python experiments/benchmarks/bench_frame_split.py              # every local device (a CPU: one per core)
    python experiments/benchmarks/bench_frame_split.py --devices 2 --repeats 5

Prints the seconds of each (compiled ahead, not timed; the best of --repeats), their ratio and
the largest difference of the refined coefficients relative to their peak. Inputs are random
(the solvers' cost does not depend on them).
"""

from __future__ import annotations

import argparse
import time

from sssjax.hostdevices import configure_host_devices


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, default=None, help="devices to split over (default: every local one)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size", default="128x160", help="the box, HxW")
    ap.add_argument("--frames", type=int, default=25)
    args = ap.parse_args()
    configure_host_devices()  # one XLA device per core, as the CLI's verbs
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sssjax.inference import energy_gains_lowrank, frame_mesh, on_mesh, refine_coefficients_lowrank

    h, w = (int(v) for v in args.size.split("x"))
    k1, k2, k3, k4 = jax.random.split(jax.random.key(0), 4)
    basis = jax.random.normal(k1, (18, 32, 32, 3)) / 32.0
    coeffs = jax.random.uniform(k2, (h, w, 18, 3)) * 0.1
    weights = jax.random.uniform(k3, (args.frames, h, w, 3))
    frames = jax.random.uniform(k4, (args.frames, h, w, 3))
    mask = jnp.asarray(np.pad(np.ones((h - 16, w - 16), bool), 8))

    def solves(mesh):
        c, b, wt, f, m = on_mesh(mesh, coeffs, basis, weights, frames, mask)
        g = energy_gains_lowrank(c, b, wt, f, m, where=m, iterations=8, mesh=mesh)
        return refine_coefficients_lowrank(c * g[:, :, None, :], b, wt, f, m, iterations=8, mesh=mesh)

    mesh = frame_mesh(args.devices)
    n = 1 if mesh is None else mesh.size
    print(f"device: {jax.devices()[0].device_kind} x {len(jax.devices())}; box {h} x {w}, {args.frames} frames, K = 32")
    out, best = {}, {}
    for name, m in (("one device", None), (f"split over {n}", mesh)):
        out[name] = np.asarray(jax.device_get(solves(m)))  # compiled, and the result kept
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(solves(m))
            times.append(time.perf_counter() - t)
        best[name] = min(times)
    ref, got = out.values()
    print("| solves | seconds (best) |")
    print("|---|---|")
    for name, t in best.items():
        print(f"| {name} | {t:.2f} |")
    one, split = best.values()
    diff = np.abs(got - ref).max() / np.abs(ref).max()
    print(f"ratio one / split: {one / split:.2f}x; largest difference {diff:.1e} of the peak")


if __name__ == "__main__":
    main()
