"""Full-resolution relighting with the dense predictor, stage by stage, beside the tile U-Net.

    python experiments/benchmarks/bench_dense.py              # the paper's scale
    python experiments/benchmarks/bench_dense.py --quick      # 512 x 512, K = 32 (about a minute)
    python experiments/benchmarks/bench_dense.py --platform gpu

The paper's scale: a 3000 x 3200 camera, a 1080 x 1920 projector, K = 64, a basis of rank 16 +
mean, 8 patterns, every pixel masked. (1) The dense Attention U-Net (features 16/32/64,
untrained: the cost does not depend on the weights) predicts every pixel's coefficients in
bands of rows (``sssjax.models.dense.apply_dense_banded``, written in the planar layout the FFTs
read); (2) ``sssjax.lowrank.relight_planar`` relights the 8 patterns by FFT convolutions;
each stage is timed after a compile run, and the
process's peak RSS is printed. (3) The tile U-Net (same features) is timed on batches of K x K
tiles, and its time for the whole view is stated from the measured tiles per second.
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
    ap.add_argument("--quick", action="store_true", help="512 x 512, K = 32")
    ap.add_argument("--platform", default=None, help="cpu or gpu (default: JAX's default backend)")
    ap.add_argument("--band-rows", type=int, default=256)
    args = ap.parse_args()
    if args.platform:
        os.environ["JAX_PLATFORMS"] = args.platform
    configure_host_devices(count=1)
    import jax
    import jax.numpy as jnp

    from sssjax import lowrank
    from sssjax.models import dense as dense_lib
    from sssjax.train import build_model, make_predict

    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}); jax {jax.__version__}")
    h, w, hp, wp, k, r1, p = (512, 512, 256, 256, 32, 17, 8) if args.quick else (3000, 3200, 1080, 1920, 64, 17, 8)
    features = (16, 32, 64)
    key = jax.random.key(0)
    spec = {"name": "dense_attention_unet", "features": features, "norm": "layer", "parameterisation": "raw"}
    model, _ = build_model(spec, basis_size=r1)
    params = jax.jit(model.init)(key, jnp.zeros((1, 16, 16, 18)))["params"]
    image = jax.random.uniform(key, (h, w, 18), jnp.float32)
    predict = jax.jit(
        lambda p_, x: dense_lib.apply_dense_banded(
            model, p_, x, basis_size=r1, band_rows=args.band_rows, halo=32, planar=True
        )
    )
    basis = jax.random.normal(key, (r1, k, k, 3), jnp.float32) / k
    ys, xs = jnp.meshgrid(jnp.linspace(0, hp - 1, h), jnp.linspace(0, wp - 1, w), indexing="ij")
    corr = jnp.stack([xs, ys], -1).astype(jnp.float32)
    mask = jnp.ones((h, w), bool)
    pats = jax.random.uniform(key, (p, hp, wp, 3), jnp.float32)

    t0 = time.perf_counter()
    coeffs = jax.block_until_ready(predict(params, image))
    t_first = time.perf_counter() - t0
    del coeffs  # one map alive at a time, as in a real run
    t0 = time.perf_counter()
    coeffs = jax.block_until_ready(predict(params, image))
    t_pred = time.perf_counter() - t0
    rss_pred = _peak_rss_gb()
    t0 = time.perf_counter()
    jax.block_until_ready(lowrank.relight_planar(coeffs, basis, corr, mask, pats[:1]))
    r_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(lowrank.relight_planar(coeffs, basis, corr, mask, pats))
    t_relight = time.perf_counter() - t0
    print(
        f"\n{h}x{w} camera, {hp}x{wp} projector, K={k}, rank {r1 - 1}+mean, {p} patterns, dense U-Net {features}:\n"
        f"| stage | seconds (after compile) | first call (with compile) |\n|---|---|---|\n"
        f"| predict coefficients ({args.band_rows}-row bands) | {t_pred:.1f} | {t_first:.1f} |\n"
        f"| relight {p} patterns (FFT, {t_relight / p:.2f} s per pattern) | {t_relight:.1f} "
        f"| {r_first:.1f} (1 pattern) |\n"
        f"| end to end | {t_pred + t_relight:.1f} | |\n"
        f"peak RSS {_peak_rss_gb():.1f} GB ({rss_pred:.1f} GB after the predict stage)"
    )
    del coeffs
    sys.stdout.flush()

    # The tile U-Net on K x K tiles: its whole-view time from the measured tiles per second.
    tile_model, parameterisation = build_model(
        {"name": "attention_unet", "features": features, "parameterisation": "energy_correction"}
    )
    tparams = jax.jit(tile_model.init)(key, jnp.zeros((1, k, k, 18)))["params"]
    tile_predict = jax.jit(make_predict(tile_model, parameterisation))
    batch = 64
    x = jax.random.uniform(key, (batch, k, k, 18), jnp.float32)
    e = jnp.ones((batch, 3), jnp.float32)
    jax.block_until_ready(tile_predict(tparams, x, e))
    n = 3
    t0 = time.perf_counter()
    for _ in range(n):
        jax.block_until_ready(tile_predict(tparams, x, e))
    rate = n * batch / (time.perf_counter() - t0)
    print(
        f"\ntile U-Net {features} on {k}x{k} tiles: {rate:.0f} tiles/s -> {h * w / rate / 3600:.2f} h to predict "
        f"the {h * w / 1e6:.1f} Mpx view tile by tile (the dense pass: {t_pred:.1f} s, "
        f"{h * w / rate / max(t_pred, 1e-9):.0f}x faster)"
    )


if __name__ == "__main__":
    main()
