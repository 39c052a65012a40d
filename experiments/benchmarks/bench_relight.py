"""Benchmark: streamed relighting throughput (prediction + splatting) and peak memory.

    .venv/bin/python experiments/benchmarks/bench_relight.py [--quick]

1. Throughput: a camera of ``--size`` px (default 256x256, K=32) fully masked, an Attention U-Net
   (features 8/16/32, untrained: the cost does not depend on the weights) predicting every
   pixel's footprint, for 1 and 8 patterns: camera megapixels per second and the time split
   between prediction and splatting (measured by running each alone).
2. Memory: the paper's camera (3000 x 3200) with K = 64, streamed in bands; the first
   ``--bands`` bands are run in a subprocess (all bands cost the same) and its peak RSS is
   reported beside the budget formula of :mod:`sssjax.inference`; the full time is extrapolated.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def make_raw_predict(k: int, features, cin: int = 18):
    """``(predict(params, tiles, energy), params)`` of an untrained tile Attention U-Net."""
    from sssjax.train import build_model, make_predict as mp

    model, parameterisation = build_model({"name": "attention_unet", "features": features, "parameterisation": "raw"})
    params = model.init(jax.random.key(0), jnp.zeros((1, k, k, cin)))["params"]
    return mp(model, parameterisation), params


def make_predict(k: int, features, cin: int = 18):
    from sssjax.inference import make_model_predict

    return make_model_predict(*make_raw_predict(k, features, cin))


def _relight(predict, inputs, corr, mask, pats, *, k: int, band: int, batch: int) -> np.ndarray:
    from sssjax.inference import relight_streamed

    return relight_streamed(
        predict,
        inputs=inputs,
        energy=None,
        correspondence=corr,
        mask=mask,
        patterns=pats,
        k=k,
        band_rows=band,
        batch=batch,
    )


def throughput(h: int, w: int, k: int, batch: int, band: int) -> None:
    from sssjax.splat import splat_rows

    rng = np.random.default_rng(0)
    inputs = rng.random((h, w, 18), dtype=np.float32) * 0.5
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    corr = np.stack([xx * 0.5, yy * 0.5], -1)
    mask = np.ones((h, w), bool)
    predict = make_predict(k, (8, 16, 32))
    print(f"throughput: camera {h}x{w}, K={k}, band {band} rows, batch {batch}")
    print(f"{'patterns':>9}{'total s':>10}{'MP/s':>8}{'predict s':>11}{'splat s':>9}")
    for p in (1, 8):
        pats = rng.random((p, h // 2, w // 2, 3), dtype=np.float32)
        run = lambda: _relight(predict, inputs, corr, mask, pats, k=k, band=band, batch=batch)
        run()  # compile
        t = time.perf_counter()
        run()
        total = time.perf_counter() - t
        # Prediction alone (same batches), then splatting alone (same bands).
        x = np.zeros((batch, k, k, 18), np.float32)
        e = np.zeros((batch, 3), np.float32)
        c = np.zeros((batch, 2), np.int64)
        n_batches = -(-h * w // batch)
        jax.block_until_ready(predict(x, e, c))
        t = time.perf_counter()
        for _ in range(n_batches):
            np.asarray(predict(x, e, c))
        t_pred = time.perf_counter() - t
        tiles = jnp.zeros((band, w, k, k, 3))
        wts = jnp.ones((p, band, w, 3))
        jax.block_until_ready(splat_rows(tiles, wts))
        t = time.perf_counter()
        for _ in range(-(-h // band)):
            jax.block_until_ready(splat_rows(tiles, wts))
        t_splat = time.perf_counter() - t
        print(f"{p:>9}{total:>10.2f}{h * w / 1e6 / total:>8.3f}{t_pred:>11.2f}{t_splat:>9.2f}")
    tile_basis_path(inputs, corr, mask, pats, k=k, batch=batch, streamed=total)


def tile_basis_path(inputs, corr, mask, pats, *, k: int, batch: int, streamed: float, rank: int = 16) -> None:
    """The same model and patterns through a run's basis (rank + mean): the coefficient map on the
    device (sssjax.inference.tile_coefficient_map) and FFT convolutions (sssjax.lowrank), beside
    the streamed host loop's time measured above."""
    from sssjax.lowrank import relight_lowrank
    from sssjax.inference import tile_coefficient_map

    rng = np.random.default_rng(1)
    q = [np.linalg.qr(rng.normal(size=(k * k, rank + 1)))[0].T.reshape(rank + 1, k, k) for _ in range(3)]
    basis = jnp.asarray(np.stack(q, -1), jnp.float32)
    predict, params = make_raw_predict(k, (8, 16, 32))
    energy = np.ones(inputs.shape[:2] + (3,), np.float32)
    args = (jnp.asarray(corr), jnp.asarray(mask), jnp.asarray(pats))

    def run():
        coeffs = tile_coefficient_map(predict, params, basis, inputs=inputs, energy=energy, mask=mask, k=k, batch=batch)
        return jax.block_until_ready(relight_lowrank(coeffs, basis, *args)), coeffs

    run()  # compile
    t = time.perf_counter()
    _, coeffs = run()
    total = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(relight_lowrank(coeffs, basis, *args))
    t_fft = time.perf_counter() - t
    print(
        f"tile model through a rank-{rank} basis, {len(pats)} patterns: {total:.2f} s (coefficient map "
        f"{total - t_fft:.2f} s on the device, FFT relight {t_fft:.2f} s) vs streamed {streamed:.2f} s: "
        f"{streamed / total:.1f}x"
    )


def memory_worker(h: int, w: int, k: int, band: int, bands: int, batch: int, p: int) -> None:
    predict = make_predict(k, (4, 8))
    rng = np.random.default_rng(0)
    rows = band * bands
    inputs = rng.random((rows, w, 18), dtype=np.float32)
    yy, xx = np.mgrid[0:rows, 0:w].astype(np.float32)
    corr = np.stack([xx * 0.55, yy * 0.55], -1)
    mask = rng.random((rows, w)) < 0.02  # sparse: the memory bound does not depend on the mask
    pats = rng.random((p, 1080, 1920, 3), dtype=np.float32)
    t = time.perf_counter()
    _relight(predict, inputs, corr, mask, pats, k=k, band=band, batch=batch)
    dt = time.perf_counter() - t
    print(json.dumps({"seconds": dt, "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--bands", type=int, default=3)
    ap.add_argument("--memory-only", action="store_true", help="skip the throughput part")
    ap.add_argument("--memory-worker", nargs=7, type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.memory_worker:
        memory_worker(*a.memory_worker)
        return
    if a.memory_only:
        pass
    elif a.quick:
        throughput(64, 64, 16, 256, 16)
    else:
        throughput(256, 256, 32, 512, 16)
    h, w, k, band, p, batch = 3000, 3200, 64, 4, 8, 256
    if a.quick:
        h, w, k, band = 3000, 3200, 16, 4
    budget = (
        band * w * k * k * 3 * 4
        + p * (band + k - 1) * (w + k - 1) * 3 * 4
        + batch * k * k * 18 * 4
        + p * (band * a.bands + k - 1) * w * 3 * 4
    )
    r = subprocess.run(
        [
            sys.executable,
            __file__,
            "--memory-worker",
            str(h),
            str(w),
            str(k),
            str(band),
            str(a.bands),
            str(batch),
            str(p),
        ],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        print(r.stderr[-2000:])
        raise SystemExit("memory worker failed")
    res = json.loads(r.stdout.strip().splitlines()[-1])
    full_fb = p * h * w * 3 * 4
    print(
        f"\nmemory: {h}x{w} camera, K={k}, {band}-row bands, {p} patterns: ran {a.bands} bands "
        f"({band * a.bands} rows) in {res['seconds']:.1f} s -> {res['seconds'] * h / (band * a.bands) / 60:.0f} min "
        f"extrapolated for the image (2% of pixels masked)"
    )
    print(
        f"peak RSS {res['max_rss_mb']:.0f} MB (process incl. JAX runtime and the 8 projector patterns); streamed "
        f"working set per the budget formula {budget / 2**20:.0f} MB + the full framebuffer {full_fb / 2**20:.0f} MB; "
        f"all footprints at once would be {h * w * k * k * 3 * 4 / 2**30:.0f} GiB"
    )


if __name__ == "__main__":
    main()
