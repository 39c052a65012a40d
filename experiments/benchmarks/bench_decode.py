"""Benchmark: PSP decoding, sssjax (jitted) beside OpenCV's SinusoidalPattern PSP and NumPy.

    .venv/bin/python experiments/benchmarks/bench_decode.py [--quick]

Full size: a 1080x1920 camera and the paper's 54-frame heterodyne schedule for a 1080x1920
projector, frames already in memory. Reports

- the wrapped phase of one 3-frame set: sssjax, OpenCV ``computePhaseMap`` (methodId PSP, uint8
  input as OpenCV requires), NumPy (``np.arctan2``), in frames/s and as ratios;
- the full decode (18 wrapped phases, heterodyne unwrapping of both directions, correspondence,
  validity mask): sssjax beside a NumPy transcription of the same algorithm, in s per 54-frame set.

Targets (2 cores): wrapped phase >= 10x OpenCV (aim 30x); full decode < 0.5 s.
"""

from __future__ import annotations

import argparse
import os
import time

# XLA:CPU runs one fused elementwise loop on one thread per device (docs/measurements.md): expose both
# cores as host devices so the decode can be split by rows. Must be set before jax is imported.
from sssjax.hostdevices import configure_host_devices  # no JAX import

configure_host_devices(count=os.cpu_count() or 1)

import cv2
import jax
import numpy as np

from sssjax import patterns, psp


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def render_frames(h: int, w: int, hp: int, wp: int, rng: np.random.Generator):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    xp = xx * (wp - 1) / (w - 1) + 2 * np.sin(yy / 50)
    yp = yy * (hp - 1) / (h - 1)
    out = {}
    for d, coord, extent in (("x", xp, wp), ("y", yp, hp)):
        periods = patterns.heterodyne_periods(4, extent)
        fr = np.stack(
            [
                np.stack([0.5 + 0.4 * np.cos(2 * np.pi * coord / p - 2 * np.pi * n / 3) for n in range(3)])
                for p in periods
            ]
        ).astype(np.float32)
        fr += rng.normal(0, 0.005, fr.shape).astype(np.float32)
        out[d] = (periods, fr)
    return out


def numpy_wrapped(frames: np.ndarray):
    n = frames.shape[0]
    d = 2 * np.pi * np.arange(n) / n
    s = np.tensordot(np.sin(d), frames, axes=1)
    c = np.tensordot(np.cos(d), frames, axes=1)
    return np.mod(np.arctan2(s, c), 2 * np.pi), frames.mean(0), 2 / n * np.hypot(s, c)


def numpy_decode(fx, fy, lx, ly, hp, wp):
    def direction(frames, levels):
        res = [numpy_wrapped(f) for f in frames]
        phi = np.stack([r[0] for r in res])
        bmin = np.min(np.stack([r[2] for r in res]), axis=0)
        ph = [
            phi[lv.index] if lv.beat_with is None else np.mod(phi[lv.index] - phi[lv.beat_with], 2 * np.pi)
            for lv in levels
        ]
        pos = ph[0] * levels[0].period / (2 * np.pi)
        ok = np.ones(pos.shape, bool)
        for p, lv in zip(ph[1:], levels[1:]):
            frac = p * lv.period / (2 * np.pi)
            new = frac + np.round((pos - frac) / lv.period) * lv.period
            ok &= np.abs(new - pos) <= 0.3 * lv.period
            pos = new
        return pos, ok, bmin

    x, okx, bx = direction(fx, lx)
    y, oky, by = direction(fy, ly)
    mask = okx & oky & (bx > 0.01) & (by > 0.01) & (x >= -0.5) & (x < wp - 0.5) & (y >= -0.5) & (y < hp - 0.5)
    corr = np.where(mask[..., None], np.stack([x, y], -1), np.nan)
    return corr, mask


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="270x480 camera, seconds")
    args = ap.parse_args()
    h, w = (270, 480) if args.quick else (1080, 1920)
    hp, wp = 1080, 1920
    repeats = 3 if args.quick else 5
    rng = np.random.default_rng(0)
    data = render_frames(h, w, hp, wp, rng)
    (px, fx), (py, fy) = data["x"], data["y"]
    lx = psp.plan_unwrapping(px, extent=wp)
    ly = psp.plan_unwrapping(py, extent=hp)
    print(f"camera {h}x{w}, projector {hp}x{wp}, {3 * (len(px) + len(py))} frames, devices {jax.devices()}")

    # --- wrapped phase of one 3-frame high-frequency set -----------------------------------
    hf = fx[0]
    hf_j = jax.device_put(hf)
    wrapped = jax.jit(psp.wrapped_phase)
    jax.block_until_ready(wrapped(hf_j))
    t_jax = best_of(lambda: jax.block_until_ready(wrapped(hf_j)), repeats)
    t_np = best_of(lambda: numpy_wrapped(hf), repeats)
    params = cv2.structured_light_SinusoidalPattern_Params()
    params.width, params.height = w, h
    params.nbrOfPeriods = max(8, int(w / 4))
    params.methodId = cv2.structured_light.PSP
    params.shiftValue = float(2 * np.pi / 3)
    params.horizontal = False
    sp = cv2.structured_light.SinusoidalPattern_create(params)
    hf_u8 = [np.ascontiguousarray(np.clip(f * 255, 0, 255).astype(np.uint8)) for f in hf]
    sp.computePhaseMap(hf_u8)
    t_cv = best_of(lambda: sp.computePhaseMap(hf_u8), repeats)
    ours = np.asarray(wrapped(hf_j)[0])
    ref = np.asarray(numpy_wrapped(hf)[0])
    err = np.abs(np.angle(np.exp(1j * (ours - ref)))).max()
    print("\nwrapped phase, one 3-frame set")
    print(f"{'impl':<22}{'ms':>10}{'frames/s':>12}")
    for name, t in (("sssjax (jit)", t_jax), ("OpenCV PSP", t_cv), ("NumPy arctan2", t_np)):
        print(f"{name:<22}{1e3 * t:>10.1f}{3 / t:>12.1f}")
    print(
        f"ratio sssjax/OpenCV {t_cv / t_jax:.1f}x (target >= 10x, aim 30x); sssjax/NumPy {t_np / t_jax:.1f}x; "
        f"max |phase - NumPy| {err:.2e} rad"
    )

    # --- full decode --------------------------------------------------------------------------
    fx_j, fy_j = jax.device_put(fx), jax.device_put(fy)

    def full():
        return psp.decode_psp(fx_j, fy_j, levels_x=lx, levels_y=ly, projector_shape=(hp, wp))

    jax.block_until_ready(full())
    t_full1 = best_of(lambda: jax.block_until_ready(full()), repeats)
    # Rows split over the host devices: decoding is elementwise, so GSPMD parallelises it.
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    n_dev = len(jax.devices())
    t_full = t_full1
    if n_dev > 1 and h % n_dev == 0:
        mesh = Mesh(np.array(jax.devices()), ("rows",))
        shard = NamedSharding(mesh, P(None, None, "rows"))
        fx_s, fy_s = jax.device_put(fx, shard), jax.device_put(fy, shard)
        hf_s = jax.device_put(hf, NamedSharding(mesh, P(None, "rows")))
        jax.block_until_ready(wrapped(hf_s))
        t_jax_s = best_of(lambda: jax.block_until_ready(wrapped(hf_s)), repeats)
        print(f"wrapped phase over {n_dev} host devices: {1e3 * t_jax_s:.1f} ms, {t_cv / t_jax_s:.1f}x OpenCV")

        def full_s():
            return psp.decode_psp(fx_s, fy_s, levels_x=lx, levels_y=ly, projector_shape=(hp, wp))

        jax.block_until_ready(full_s())
        t_full = best_of(lambda: jax.block_until_ready(full_s()), repeats)
    t_full_np = best_of(lambda: numpy_decode(fx, fy, lx, ly, hp, wp), max(1, repeats // 2))
    dec = full()
    corr_np, mask_np = numpy_decode(fx, fy, lx, ly, hp, wp)
    agree = np.mean(np.asarray(dec.mask) == mask_np)
    print("\nfull decode (54 frames: 18 wrapped phases, unwrapping, correspondence, mask)")
    print(f"{'impl':<22}{'s/set':>10}")
    print(f"{'sssjax (jit, 1 device)':<22}{t_full1:>10.3f}")
    print(f"{'sssjax (jit, rows/dev)':<22}{t_full:>10.3f}")
    print(f"{'NumPy':<22}{t_full_np:>10.3f}")
    print(
        f"ratio sssjax/NumPy {t_full_np / t_full:.1f}x; target < 0.5 s per set: "
        f"{'met' if t_full < 0.5 else 'NOT met'}; masks agree on {100 * agree:.2f}% of pixels; "
        f"valid {100 * float(dec.mask.mean()):.1f}%"
    )


if __name__ == "__main__":
    main()
