"""Low-rank relighting (sssjax.lowrank, FFT) beside the K^2 splat (sssjax.splat), up to the paper's scale.

    python experiments/benchmarks/bench_lowrank.py            # full: paper scale + scaling tables
    python experiments/benchmarks/bench_lowrank.py --quick    # small sizes only (about a minute)
    python experiments/benchmarks/bench_lowrank.py --platform gpu   # the same on a GPU

Prints, in one run: (1) both operators on a size both can do (equal images, speed ratio);
(2) the paper's scale, 3000 x 3200 camera, 1080 x 1920 projector, K = 64, rank 16 (+ mean), 8
patterns: seconds per pattern of the convolution stage and the process's peak RSS; (3) scaling
over image size (4 sizes, K = 32) and over K (16, 32, 64): the FFT cost follows the pixels and
not K^2, the splat's follows K^2. Coefficients are random (an untrained model is fine for timing).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

from sssjax.hostdevices import configure_host_devices


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes only")
    ap.add_argument("--platform", default=None, help="cpu or gpu (default: JAX's default backend)")
    args = ap.parse_args()
    if args.platform:
        os.environ["JAX_PLATFORMS"] = args.platform
    configure_host_devices(count=1)  # one device: the FFT path is not sharded
    import jax
    import jax.numpy as jnp

    from sssjax import basis as basis_lib, lowrank, splat

    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}); jax {jax.__version__}")

    def case(h, w, k, r1, p, seed=0):
        key = jax.random.key(seed)
        ka, kb, kw = jax.random.split(key, 3)
        a = jax.random.normal(ka, (h, w, r1, 3), jnp.float32)
        b = jax.random.normal(kb, (r1, k, k, 3), jnp.float32) / k
        wts = jax.random.uniform(kw, (p, h, w, 3), jnp.float32)
        return a, b, wts

    def timed(fn, *xs, repeat=2):
        out = fn(*xs)
        jax.block_until_ready(out)  # compile + first run
        best = float("inf")
        for _ in range(repeat):
            t = time.perf_counter()
            jax.block_until_ready(fn(*xs))
            best = min(best, time.perf_counter() - t)
        return out, best

    # (1) Both operators where both fit.
    h, w, k, r1, p = (128, 128, 16, 9, 2) if args.quick else (256, 256, 32, 17, 8)
    a, b, wts = case(h, w, k, r1, p)
    fp = basis_lib.reconstruct(a.reshape(-1, r1, 3), b).reshape(h, w, k, k, 3)
    out_s, t_s = timed(splat.splat, fp, wts)
    out_f, t_f = timed(lowrank.splat_lowrank, a, b, wts)
    rel = float(jnp.max(jnp.abs(out_f - out_s)) / jnp.max(jnp.abs(out_s)))
    print(
        f"\n(1) {h}x{w}, K={k}, rank {r1 - 1}+mean, {p} patterns: splat {t_s:.3f} s, lowrank FFT {t_f:.3f} s, "
        f"ratio {t_s / t_f:.1f}x; max |diff| / max = {rel:.1e}"
    )
    del fp, out_s, out_f

    # (3) Scaling tables.
    sizes = [(128, 128), (256, 256), (512, 512)] + ([] if args.quick else [(1024, 1024)])
    print("\n(3a) image size (K = 32, rank 16 + mean, 1 pattern): seconds")
    print("| size | Mpx | lowrank FFT | splat |")
    print("|---|---|---|---|")
    for hh, ww in sizes:
        a, b, wts = case(hh, ww, 32, 17, 1)
        _, tf = timed(lowrank.splat_lowrank, a, b, wts)
        ts = float("nan")
        if hh * ww <= 512 * 512:
            fp = basis_lib.reconstruct(a.reshape(-1, 17, 3), b).reshape(hh, ww, 32, 32, 3)
            _, ts = timed(splat.splat, fp, wts)
            del fp
        print(f"| {hh}x{ww} | {hh * ww / 1e6:.2f} | {tf:.3f} | {ts:.3f} |")
    print("\n(3b) K (256 x 256, rank 16 + mean, 1 pattern): seconds")
    print("| K | lowrank FFT | splat |")
    print("|---|---|---|")
    for kk in (16, 32, 64):
        a, b, wts = case(256, 256, kk, 17, 1)
        _, tf = timed(lowrank.splat_lowrank, a, b, wts)
        fp = basis_lib.reconstruct(a.reshape(-1, 17, 3), b).reshape(256, 256, kk, kk, 3)
        _, ts = timed(splat.splat, fp, wts)
        del fp
        print(f"| {kk} | {tf:.3f} | {ts:.3f} |")

    if args.quick:
        return
    # (2) The paper's scale: relight_lowrank end to end from coefficients and patterns.
    h, w, hp, wp, k, r1, p = 3000, 3200, 1080, 1920, 64, 17, 8
    key = jax.random.key(1)
    a = jax.random.normal(key, (h, w, r1, 3), jnp.float32)
    b = jax.random.normal(key, (r1, k, k, 3), jnp.float32) / k
    ys, xs = jnp.meshgrid(jnp.linspace(0, hp - 1, h), jnp.linspace(0, wp - 1, w), indexing="ij")
    corr = jnp.stack([xs, ys], -1).astype(jnp.float32)
    mask = jnp.ones((h, w), bool)
    pats = jax.random.uniform(key, (p, hp, wp, 3), jnp.float32)
    t0 = time.perf_counter()
    out = lowrank.relight_lowrank(a, b, corr, mask, pats[:1])
    jax.block_until_ready(out)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = lowrank.relight_lowrank(a, b, corr, mask, pats)
    jax.block_until_ready(out)
    t8 = time.perf_counter() - t0
    print(
        f"\n(2) paper scale {h}x{w} camera, {hp}x{wp} projector, K={k}, rank {r1 - 1}+mean: "
        f"1 pattern (with compile) {first:.1f} s; {p} patterns {t8:.1f} s = {t8 / p:.2f} s per pattern; "
        f"peak RSS {_peak_rss_gb():.1f} GB"
    )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
