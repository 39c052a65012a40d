"""One band of the local refinement at the paper's width, each of its two stages beside its peer in
the same run: the normal equations with the features' FFTs on the host by scipy.fft
(``gather.normal_equations_host``, what ``refine_banded`` runs on a CPU) against XLA's FFT
(``gather.normal_equations``), and the per-pixel solve in the native kernel
(``kernels.ops.packed_solve``, what ``solve_rows`` runs where the kernels are built) against XLA's
batched LAPACK Cholesky a row of pixels at a time (``gather._solve_rows``).

    python experiments/benchmarks/bench_gather_band.py                # 128 rows x 3200, 37 frames
    python experiments/benchmarks/bench_gather_band.py --width 512 --repeats 5

The band: 128 rows and ``K // 2`` rows of halo on each side, K = 64, a basis of rank 16 + mean,
37 light frames (the paper's 55 on their span), every pixel masked. Each stage is compiled (and
its spectra made) before it is timed; the best of ``--repeats``. Prints wall seconds and the CPU
seconds of all threads (``refine_banded`` runs two bands at once, each with one scipy.fft thread
as here, so the CPU time is what bounds it), the ratios and the largest difference relative to
the peak. Inputs are random (the cost does not depend on them).
"""

from __future__ import annotations

import argparse
import time


def _best(fn, repeats: int) -> tuple[tuple[float, float], object]:
    """``((wall s, CPU s of all threads), output)`` of the run with the least wall time."""
    out, best = None, (float("inf"), 0.0)
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, (time.perf_counter() - t0, time.process_time() - c0))
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=3200, help="the band's columns (default 3200, the paper's)")
    ap.add_argument("--frames", type=int, default=37, help="light frames (default 37: 55 on their span)")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs of each, the best reported")
    args = ap.parse_args()
    for flag, value, low in (("--width", args.width, 64), ("--frames", args.frames, 1), ("--repeats", args.repeats, 1)):
        if value < low:
            ap.error(f"{flag} {value}: expected at least {low}")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sssjax import gather
    from sssjax.kernels import ops

    k, r1, c, band = 64, 17, 3, 128
    h, w, crop = band + k, args.width, k // 2
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(k * k, r1)))
    basis = jnp.asarray(np.stack([q.T.reshape(r1, k, k)] * c, -1), jnp.float32)
    weights = rng.uniform(size=(args.frames, h, w, c)).astype(np.float32)
    frames = (weights * 0.8 + 0.01).astype(np.float32)
    mask = np.ones((h, w), bool)
    print(f"band {band} (+{crop} halo each side) x {w}, K={k}, rank {r1 - 1}+mean, {args.frames} frames", flush=True)

    def rel(a, b) -> float:
        return float(jnp.max(jnp.abs(jnp.asarray(a) - jnp.asarray(b))) / jnp.max(jnp.abs(jnp.asarray(b))))

    rows = []
    dev = [jnp.asarray(x) for x in (weights, frames, mask)]
    xla = lambda: jax.block_until_ready(gather.normal_equations(basis, *dev, crop=crop))  # noqa: E731
    spectra = gather.host_spectra(basis, h, w)
    host = lambda: jax.block_until_ready(  # noqa: E731
        gather.normal_equations_host(spectra, weights, frames, mask, crop=crop, fft_workers=1)
    )
    xla(), host()  # compile
    (t_peer, ref), (t_new, out) = _best(xla, args.repeats), _best(host, args.repeats)
    rows.append(("normal equations: host scipy.fft / XLA FFT", t_new, t_peer, rel(out[0], ref[0])))
    normal, rhs = ref
    coeffs = jnp.asarray(rng.normal(size=(band, w, r1, c)).astype(np.float32))
    band_mask = jnp.asarray(mask[crop:-crop])
    kw = dict(gain_damping=0.01, shape_damping=0.1, shapes=True)
    lapack = lambda: jax.block_until_ready(gather._solve_rows(coeffs, normal, rhs, band_mask, **kw))  # noqa: E731
    if ops.available():
        native = lambda: jax.block_until_ready(gather._solve_native(coeffs, normal, rhs, band_mask, **kw))  # noqa: E731
        lapack(), native()
        (t_peer, ref), (t_new, out) = _best(lapack, args.repeats), _best(native, args.repeats)
        rows.append(("per-pixel solve: native kernel / LAPACK", t_new, t_peer, rel(out, ref)))
    else:
        print("native kernels not built (python -m sssjax.kernels): the solve's comparison is skipped")
    print(
        "\n| stage: sssjax / peer | sssjax (CPU) | peer (CPU) | speed-up (CPU) | max diff / peak |\n"
        "|---|---|---|---|---|"
    )
    for name, (t_new, c_new), (t_peer, c_peer), err in rows:
        print(
            f"| {name} | {t_new:.3f} s ({c_new:.2f}) | {t_peer:.3f} s ({c_peer:.2f}) | "
            f"{t_peer / t_new:.2f}x ({c_peer / c_new:.2f}x) | {err:.1e} |"
        )


if __name__ == "__main__":
    main()
