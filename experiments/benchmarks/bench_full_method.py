"""The full method at the paper's scale, stage by stage: dense prediction, the refinement from the
view's light captures in the gather form (sssjax.gather: energy gains and shapes per pixel), and
relighting 8 patterns, with the process's peak memory.

    python experiments/benchmarks/bench_full_method.py               # 3000 x 3200, K = 64, 55 frames
    python experiments/benchmarks/bench_full_method.py --quick       # 512 x 512, K = 32
    python experiments/benchmarks/bench_full_method.py --frames hf   # the white + 6 HF frames
    python experiments/benchmarks/bench_full_method.py --periods 5   # the white + the 5 shortest periods
    python experiments/benchmarks/bench_full_method.py --platform gpu
    python experiments/benchmarks/bench_full_method.py --peer-only   # the image-wide solver alone
    python experiments/benchmarks/bench_full_method.py --object 0.5  # an object on half the pixels
    python experiments/benchmarks/bench_full_method.py --features xla  # the refinement's FFTs in XLA

The view: a 3000 x 3200 camera, a 1080 x 1920 projector, K = 64, a basis of rank 16 + mean, every
pixel masked (or an elliptical object on a share of them, ``--object``: the refinement and the
relighting compute only the bands and columns the mask and its light reach), the light frames
the white and 54 PSP frames (9 periods x 3 steps x 2 directions, periods 16-24 projector px) or
the white and the six of the shortest period (``--frames hf``).
(1) The dense Attention U-Net (features 16/32/64, untrained: the cost does not depend on the
weights) predicts every pixel's coefficients in bands of rows. (2) The frames' patterns are
rotated onto their span (``gather.pattern_span``: 55 -> 37), then ``gather.refine_banded``
solves every pixel's gains and shapes, each band's frames sampled at its correspondence
(``splat.projector_light``) and its captures made there (the captures' values do not change
the cost; a real run reads them from the session). (3) ``gather.relight_banded`` relights 8
patterns. Each stage after a compile run on one band. The peer in the same run (``--peer``): the
image-wide solver's cost, ``sssjax.inference.refine_coefficients_lowrank`` at 1 and 3 iterations
on one band, scaled to the view and to its 15 iterations and the gains' solve (what the refined
U-Net's default pays).
"""

from __future__ import annotations

import argparse
import functools
import os
import resource
import sys
import time

from sssjax.hostdevices import configure_host_devices


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _psp_patterns(hp: int, wp: int, periods: int):
    """The white frame and the 3-step PSP frames of the ``periods`` shortest of the 9 periods
    (16-24 projector px) in both directions, ``(1 + 6 periods, hp, wp, 3)``."""
    import numpy as np

    py, px = np.mgrid[0:hp, 0:wp].astype(np.float32)
    periods = [16.0 + i for i in range(periods)]
    pats = [np.ones((hp, wp), np.float32)]
    for p in periods:
        for coord in (px, py):
            pats += [0.5 + 0.5 * np.cos(2 * np.pi * coord / p + 2 * np.pi * s / 3) for s in range(3)]
    return np.stack(pats)[..., None].repeat(3, -1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="512 x 512, K = 32")
    ap.add_argument("--platform", default=None, help="cpu or gpu (default: JAX's default backend)")
    ap.add_argument("--frames", default="psp", choices=("psp", "hf"), help="psp: 55 light frames; hf: 7")
    ap.add_argument(
        "--periods", type=int, default=None, help="the PSP frames of the N shortest of the 9 periods (psp: 9, hf: 1)"
    )
    ap.add_argument(
        "--band-rows", type=int, default=128, help="the refinement's and relighting's band (128: sssjax relight's)"
    )
    ap.add_argument(
        "--object",
        type=float,
        default=1.0,
        help="the object's share of the view, an ellipse in its centre (default 1: every pixel masked)",
    )
    ap.add_argument(
        "--workers", type=int, default=2, help="bands at a time, on as many threads (gather.refine_banded's default 2)"
    )
    ap.add_argument(
        "--features",
        default="auto",
        choices=("auto", "host", "xla"),
        help="where the refinement's feature FFTs run (gather.refine_banded's; auto: the host on a CPU)",
    )
    ap.add_argument("--rows", type=int, default=None, help="the camera's rows (default 3000; a part of the view)")
    ap.add_argument("--peer", action="store_true", help="also time the image-wide solver")
    ap.add_argument("--peer-only", action="store_true", help="time the image-wide solver alone")
    args = ap.parse_args()
    if not 0.0 < args.object <= 1.0:  # before any work
        ap.error(f"--object {args.object}: expected the object's share of the view, in (0, 1]")
    if args.periods is not None and not 1 <= args.periods <= 9:
        ap.error(f"--periods {args.periods}: expected how many of the 9 PSP periods to fit, 1 to 9")
    periods = args.periods or (1 if args.frames == "hf" else 9)
    if args.rows is not None and args.rows < 1:
        ap.error(f"--rows {args.rows}: expected the camera's rows, at least 1")
    if args.workers < 1:
        ap.error(f"--workers {args.workers}: expected the bands computed at a time, at least 1")
    if args.platform:
        os.environ["JAX_PLATFORMS"] = args.platform
    # One device; the bands run `--workers` at a time in threads on it (docs/measurements.md).
    configure_host_devices(count=1)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from sssjax import gather
    from sssjax.models import dense as dense_lib
    from sssjax.splat import projector_light
    from sssjax.train import build_model

    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}) x {len(jax.devices())}; jax {jax.__version__}", flush=True)
    h, w, hp, wp, k, r1, p = (512, 512, 256, 256, 32, 17, 8) if args.quick else (3000, 3200, 1080, 1920, 64, 17, 8)
    h = args.rows or h
    key = jax.random.key(0)
    spec = {"name": "dense_attention_unet", "features": (16, 32, 64), "norm": "layer", "parameterisation": "raw"}
    model, _ = build_model(spec, basis_size=r1)
    params = jax.jit(model.init)(key, jnp.zeros((1, 16, 16, 18)))["params"]
    image = jax.random.uniform(key, (h, w, 18), jnp.float32)
    predict = jax.jit(
        lambda p_, x: dense_lib.apply_dense_banded(model, p_, x, basis_size=r1, band_rows=256, halo=32, planar=True)
    )
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(k * k, r1)))
    basis = jnp.asarray(np.stack([q.T.reshape(r1, k, k)] * 3, -1), jnp.float32)
    ys, xs = np.meshgrid(np.linspace(0, hp - 1, h), np.linspace(0, wp - 1, w), indexing="ij")
    corr = np.stack([xs, ys], -1).astype(np.float32)
    mask = np.ones((h, w), bool)
    if args.object < 1.0:  # an ellipse of that area, the view's aspect: pi s^2 / 4 = share
        s = np.sqrt(4.0 * args.object / np.pi)
        yy, xx = np.mgrid[0:h, 0:w]
        mask = ((yy - h / 2) / (s * h / 2)) ** 2 + ((xx - w / 2) / (s * w / 2)) ** 2 < 1.0
        print(f"object: an ellipse of {mask.mean():.1%} of the pixels", flush=True)
    light_pats = jnp.asarray(_psp_patterns(hp, wp, periods))
    rot = gather.pattern_span(light_pats)
    light_pats = jnp.einsum("ej,ehwc->jhwc", rot, light_pats)  # the rotated frames' patterns
    test_pats = jax.random.uniform(key, (p, hp, wp, 3), jnp.float32)
    sample = jax.jit(lambda pats, c: projector_light(pats, c))

    def light(lo, hi):
        wt = sample(light_pats, jnp.asarray(corr[lo:hi]))
        return wt, wt * 0.8 + 0.01  # the band's captures (their values do not change the cost)

    stages: list[tuple[str, float, float]] = []
    if args.peer_only:
        _peer(1 + 6 * periods, basis, light_pats, corr, mask, args.band_rows, 0.0)
        return
    t_start = [time.perf_counter()]

    def progress(done, total):
        if done == total or (done // band) % max(1, total // band // 8) == 0:
            print(f"    {done}/{total} rows, {time.perf_counter() - t_start[0]:.0f} s", flush=True)

    def timed(name, fn):
        t0 = t_start[0] = time.perf_counter()
        out = jax.block_until_ready(fn())
        stages.append((name, time.perf_counter() - t0, _peak_rss_gb()))
        print(f"  {name}: {stages[-1][1]:.1f} s (peak RSS {stages[-1][2]:.1f} GB)", flush=True)
        return out

    jax.block_until_ready(predict(params, image[:256]))  # compile on one band's shape
    planar = timed("predict coefficients (dense U-Net, 256-row bands)", lambda: predict(params, image))
    state = {"planar": planar}
    del planar
    coeffs = timed(
        "coefficient map to (H, W, R', C)",
        lambda: np.array(jnp.transpose(state.pop("planar"), (2, 3, 0, 1))),  # writable: refined in place
    )
    band = args.band_rows
    gather.refine_banded(coeffs[:band], basis, mask[:band], light, band_rows=band, features=args.features)  # compile
    state["coeffs"] = coeffs
    del coeffs
    rows = timed(
        f"refine: gains + shapes per pixel ({light_pats.shape[0]} rotated frames of {1 + 6 * periods})",
        lambda: gather.refine_banded(
            state.pop("coeffs"),
            basis,
            mask,
            light,
            band_rows=band,
            workers=args.workers,
            inplace=True,
            features=args.features,
            progress=progress,
        ),
    )
    relight = functools.partial(gather.relight_banded, band_rows=band)
    relight(rows[:band], basis, corr[:band], mask[:band], test_pats)  # compile
    timed(
        f"relight {p} patterns",
        lambda: relight(rows, basis, corr, mask, test_pats, workers=args.workers, progress=progress),
    )
    total = sum(s for n, s, _ in stages)
    print(
        f"\n{h}x{w} camera ({mask.mean():.0%} of it masked), {hp}x{wp} projector, K={k}, rank {r1 - 1}+mean, "
        f"{p} patterns, light frames: the white + {periods} PSP periods, {1 + 6 * periods} "
        f"({light_pats.shape[0]} after the span), bands of {band} rows, {args.workers} at a time:\n"
        "| stage | seconds | peak RSS (GB) |\n|---|---|---|"
    )
    for n, s, m in stages:
        print(f"| {n} | {s:.1f} | {m:.1f} |")
    print(f"| **full method** | **{total:.1f}** | {_peak_rss_gb():.1f} |")
    if args.peer:
        _peer(1 + 6 * periods, basis, light_pats, corr, mask, band, total)
    sys.stdout.flush()


def _peer(frames: int, basis, light_pats, corr, mask, band: int, total: float) -> None:
    """The image-wide solver's cost at the same scale: its shape refinement at 1 and 3 PCG
    iterations (compiled ahead, timed once each) on a band of ``band`` rows, scaled to the view
    (linear in pixels), so one iteration and the setup follow, then 15 iterations and the gains'
    solve of about the same cost."""
    import jax
    import jax.numpy as jnp

    from sssjax.inference import refine_coefficients_lowrank
    from sssjax.splat import projector_light

    rows = band
    (h, w), r1 = mask.shape, basis.shape[0]
    e = int(light_pats.shape[0])
    wt = projector_light(light_pats[:1], jnp.asarray(corr[:rows]))[0]
    weights = jnp.broadcast_to(wt, (frames,) + wt.shape)
    coeffs = jnp.ones((rows, w, r1, 3), jnp.float32)
    m = jnp.asarray(mask[:rows])
    secs = {}
    for n in (1, 3):
        fn = jax.jit(lambda c, wt_, m_, n=n: refine_coefficients_lowrank(c, basis, wt_, wt_, m_, iterations=n))
        run = fn.lower(coeffs, weights, m).compile()
        t0 = time.perf_counter()
        jax.block_until_ready(run(coeffs, weights, m))
        secs[n] = (time.perf_counter() - t0) * h / rows
    one = (secs[3] - secs[1]) / 2
    est = 2 * (secs[1] - one + 15 * one)  # the shapes' setup + 15 iterations, and the gains' about as much
    print(
        f"\npeer: image-wide PCG (sssjax.inference, the refined U-Net's default), {frames} frames ({e} rotated "
        f"are the gather form's): about {one:.0f} s per iteration at this scale; gains + shapes at 15 iterations "
        f"about {est / 60:.0f} min"
        + (f", against the gather form's full method {total:.0f} s: {est / total:.0f}x" if total else "")
    )


if __name__ == "__main__":
    main()
