"""Benchmark sssjax.splat against a NumPy ``np.add.at`` scatter, and against the memory bandwidth.

Full size (default): 512x512 camera, K = 32, C = 3: footprints are 512*512*32*32*3*4 B = 3.2 GB
float32. ``--quick``: 128x128, K = 16 (50 MB). For 1 and 8 patterns it times

  * ``splat``            public API, footprints (H, W, K, K, C) (transposes to offset-major inside),
  * ``splat_offset_major`` on one XLA host device,
  * ``splat_offset_major(mesh=)`` with rows split over 2 XLA host devices (``shard_map``),
  * ``gather_offset_major`` (the adjoint) on 1 and 2 devices, 1 pattern,
  * NumPy: ``F * w`` then ``np.add.at`` into a padded image, on a subset of rows and
    extrapolated linearly to all rows (it says so in the table),

and a STREAM-style bandwidth test (NumPy copy / triad / read on 1 GB arrays, one thread per
core), so footprint bytes read per second can be put as a fraction of what the machine moves.

    .venv/bin/python experiments/benchmarks/bench_splat.py [--quick] [--repeat N]

XLA:CPU runs a fused loop on one thread per device; the script asks for 2 host devices
(``--xla_force_host_platform_device_count=2``) before importing jax, so one process times both.
"""

from __future__ import annotations

import argparse
import os
import threading
import time

from sssjax.hostdevices import configure_host_devices

_DEVICES = 2
configure_host_devices(count=_DEVICES)  # unless XLA_FLAGS already sets a count

import jax  # noqa: E402  (XLA_FLAGS must be set first)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh  # noqa: E402

from sssjax import splat as sp  # noqa: E402

QUOTED_BANDWIDTH = 29.0  # GB/s, both cores, docs/measurements.md


def _threaded(fn, arrays, threads: int) -> None:
    """Run ``fn(*chunks)`` on ``threads`` equal slices of ``arrays`` at once (NumPy drops the GIL)."""
    n = arrays[0].shape[0]
    cuts = np.linspace(0, n, threads + 1).astype(int)
    ts = [threading.Thread(target=fn, args=tuple(a[cuts[i] : cuts[i + 1]] for a in arrays)) for i in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()


def stream(nbytes: int, threads: int, repeat: int) -> dict[str, float]:
    """STREAM-style GB/s: copy (2 x bytes), triad a = b + s c (3 x bytes), read (sum, 1 x bytes).
    Triad runs in 1 MiB chunks so ``a`` stays in cache between its two NumPy passes."""
    n = nbytes // 4
    a, b, c = (np.full(n, v, np.float32) for v in (0.0, 1.0, 2.0))  # np.full touches every page
    chunk = 1 << 18

    def copy(dst, src):
        np.copyto(dst, src)

    def triad(dst, x, y):
        for i in range(0, dst.shape[0], chunk):
            d = dst[i : i + chunk]
            np.multiply(y[i : i + chunk], 3.0, out=d)
            d += x[i : i + chunk]

    def read(x):
        for i in range(0, x.shape[0], chunk * 16):
            np.add.reduce(x[i : i + chunk * 16])

    out = {}
    for name, fn, arrs, moved in (("copy", copy, (a, b), 2), ("triad", triad, (a, b, c), 3), ("read", read, (b,), 1)):
        best = min(_time(lambda: _threaded(fn, arrs, threads)) for _ in range(repeat))
        out[name] = moved * nbytes / best / 1e9
    return out


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def make_footprints(h: int, w: int, k: int, c: int, sharding, *, offset_major: bool) -> jax.Array:
    """Deterministic pseudo-random footprints, a hash of the logical index (y, x, dy, dx, c), so
    both layouts hold the same values; one fused pass (threefry would dominate the run), created
    directly with ``sharding`` (no copy between devices)."""
    logical = (h, w, k, k, c)
    order = (2, 3, 0, 1, 4) if offset_major else (0, 1, 2, 3, 4)
    shape = tuple(logical[a] for a in order)

    def build():
        idx = jnp.zeros(shape, jnp.uint32)
        for a in range(5):  # row-major over the logical axes, whatever the physical order
            idx = idx * jnp.uint32(logical[a]) + jax.lax.broadcasted_iota(jnp.uint32, shape, order.index(a))
        x = idx * jnp.uint32(2654435761)
        x = x ^ (x >> 15)
        return (x >> 8).astype(jnp.float32) * (1.0 / (1 << 24)) * 1e-3

    return jax.block_until_ready(jax.jit(build, out_shardings=sharding)())


def numpy_add_at(f_rows: np.ndarray, w_rows: np.ndarray, k: int, width: int, out_rows: int) -> np.ndarray:
    """NumPy peer: ``F * w`` then ``np.add.at`` into a padded image; f_rows (r, W, K, K, C),
    w_rows (P, r, W, C) -> (P, r + K - 1, W + K - 1, C) (not cropped)."""
    r = f_rows.shape[0]
    p, c = w_rows.shape[0], f_rows.shape[-1]
    ys, xs, dy, dx = np.meshgrid(np.arange(r), np.arange(width), np.arange(k), np.arange(k), indexing="ij", sparse=True)
    ty = np.broadcast_to(ys + dy, (r, width, k, k))
    tx = np.broadcast_to(xs + dx, (r, width, k, k))
    out = np.zeros((out_rows, width + k - 1, p, c), np.float32)
    vals = f_rows[:, :, :, :, None, :] * np.moveaxis(w_rows, 0, 2)[:, :, None, None]  # (r, W, K, K, P, C)
    np.add.at(out, (ty, tx), vals)
    return np.moveaxis(out, 2, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="128x128, K=16 (seconds)")
    ap.add_argument("--repeat", type=int, default=3, help="timed repeats (best is reported)")
    ap.add_argument("--addat-rows", type=int, default=None, help="rows np.add.at runs on (extrapolated)")
    args = ap.parse_args()
    h = w = 128 if args.quick else 512
    k = 16 if args.quick else 32
    c = 3
    stream_bytes = (256 << 20) if args.quick else (1 << 30)
    add_rows = args.addat_rows or (h if args.quick else 8)

    devices = jax.devices()
    n_dev = min(_DEVICES, len(devices))
    print(
        f"jax {jax.__version__}, {len(devices)} XLA host devices, {os.cpu_count()} CPUs (load average "
        f"{os.getloadavg()[0]:.1f}); camera {h}x{w}, K={k}, C={c}; footprints "
        f"{h * w * k * k * c * 4 / 1e9:.2f} GB float32; best of {args.repeat}"
    )

    bw = stream(stream_bytes, threads=2, repeat=args.repeat)
    bw1 = stream(stream_bytes, threads=1, repeat=args.repeat)
    print(
        f"STREAM ({stream_bytes >> 20} MiB arrays)  2 threads: copy {bw['copy']:.1f}  triad {bw['triad']:.1f}  "
        f"read {bw['read']:.1f} GB/s;  1 thread: copy {bw1['copy']:.1f}  triad {bw1['triad']:.1f}  "
        f"read {bw1['read']:.1f} GB/s  (measured {QUOTED_BANDWIDTH:.0f} GB/s read, both cores)"
    )
    ref_bw = max(bw["read"], bw["triad"])
    ref_bw1 = max(bw1["read"], bw1["triad"])

    rng = np.random.default_rng(0)
    w1 = jnp.asarray(rng.random((h, w, c), dtype=np.float32))  # uncommitted: usable on any mesh
    w8 = jnp.asarray(rng.random((8, h, w, c), dtype=np.float32))
    fbytes = h * w * k * k * c * 4
    rows: list[tuple[str, int, float, float, float]] = []  # name, P, first, best, reference bandwidth

    one = jax.sharding.SingleDeviceSharding(devices[0])
    mesh = Mesh(np.array(devices[:n_dev]), ("rows",)) if n_dev > 1 else None

    # --- NumPy peer on a row subset, extrapolated.
    f_sub = np.asarray(make_footprints(add_rows, w, k, c, one, offset_major=False))
    np_times = {}
    subset_out = {}
    for p, ww in ((1, w1[None]), (8, w8)):
        wr = np.asarray(ww)[:, :add_rows]
        best = min(
            _time(lambda: subset_out.__setitem__(p, numpy_add_at(f_sub, wr, k, w, add_rows + k - 1)))  # noqa: F821
            for _ in range(1 if not args.quick else args.repeat)
        )
        np_times[p] = best * h / add_rows
    note = "" if add_rows == h else f" (timed on {add_rows} of {h} rows, x{h / add_rows:.0f})"
    # Cross-check: on a camera of just the subset rows, sssjax must equal NumPy's image rows.
    lo = k // 2
    check = np.asarray(sp.splat(f_sub, w8[:, :add_rows]))
    ref = subset_out[8][:, lo : lo + add_rows, lo : lo + w]
    err = float(np.max(np.abs(check - ref)) / np.max(np.abs(ref)))
    del f_sub, subset_out

    # Per layout, the 1- and n-device variants are timed round-robin, so a burst of load from
    # other processes hits them alike (this machine's cores are shared).
    results = {}  # (name, devices) -> the P = 8 image, to check that every variant agrees
    for layout, om, fn_s, fn_g, shard in (
        ("splat (H,W,K,K,C)", False, sp.splat, sp.gather, sp.pixel_major_sharding),
        ("splat_offset_major", True, sp.splat_offset_major, sp.gather_offset_major, sp.offset_major_sharding),
    ):
        gname = "gather" + layout[len("splat") :]
        tasks = []  # (name, P, fn, args, reference bandwidth)
        arrays = []
        for m in (None, mesh) if mesh is not None else (None,):
            nd = 1 if m is None else n_dev
            where = f"{nd} device" + ("s" if nd > 1 else "")
            f = make_footprints(h, w, k, c, one if m is None else shard(m), offset_major=om)
            arrays.append(f)
            ref_b = ref_bw if nd > 1 else ref_bw1
            if m is None and not om:
                tasks.append(("to_offset_major (transpose)", 0, jax.jit(sp.to_offset_major), (f,), ref_b))
            s_fn = jax.jit(lambda f_, w_, fn=fn_s, m=m: fn(f_, w_, mesh=m))
            g_fn = jax.jit(lambda f_, w_, fn=fn_g, m=m: fn(f_, w_, mesh=m))
            tasks += [
                (f"{layout}, {where}", 1, s_fn, (f, w1), ref_b),
                (f"{layout}, {where}", 8, s_fn, (f, w8), ref_b),
                (f"{gname}, {where}", 1, g_fn, (f, w1), ref_b),
            ]
        firsts = [_time(lambda t=t: jax.block_until_ready(t[2](*t[3]))) for t in tasks]
        bests = [float("inf")] * len(tasks)
        for _ in range(args.repeat):
            for i, t in enumerate(tasks):
                bests[i] = min(bests[i], _time(lambda t=t: jax.block_until_ready(t[2](*t[3]))))
        rows += [(t[0], t[1], firsts[i], bests[i], t[4]) for i, t in enumerate(tasks)]
        for t in tasks:
            if t[1] == 8:
                results[(t[0], t[3][0].sharding.num_devices)] = np.asarray(t[2](*t[3]))
        del tasks, arrays, f
    base = results[("splat_offset_major, 1 device", 1)]
    agree = max(float(np.max(np.abs(v - base)) / np.max(np.abs(base))) for v in results.values())
    del results

    print()
    print(
        f"{'operation':34s} {'P':>2s} {'first s':>8s} {'best ms':>9s} {'vs add.at':>10s} {'GB/s F':>7s} "
        f"{'% bw':>5s} {'% 29':>5s}"
    )
    for p in (1, 8):
        print(
            f"{'numpy F*w + np.add.at' + ('*' if note else ''):34s} {p:2d} {'':8s} {np_times[p] * 1e3:9.0f} "
            f"{1.0:10.2f} {fbytes / np_times[p] / 1e9:7.2f}"
        )
    for name, p, first, best, ref_b in rows:
        ratio = f"{np_times[p] / best:10.1f}" if p else f"{'':10s}"
        gbs = fbytes / best / 1e9
        print(
            f"{name:34s} {p if p else '':>2} {first:8.2f} {best * 1e3:9.1f} {ratio} {gbs:7.2f} "
            f"{100 * gbs / ref_b:5.0f} {100 * gbs / QUOTED_BANDWIDTH:5.0f}"
        )
    if note:
        print(f"* np.add.at{note}, extrapolated linearly to the full image.")
    print(
        "GB/s F = footprint bytes / time; % bw = of the STREAM max(read, triad) measured above for as many "
        "threads as devices used; % 29 = of the both-core figure in docs/measurements.md."
    )
    by = {(n, p): b for n, p, _, b, _ in rows}
    for layout in ("splat (H,W,K,K,C)", "splat_offset_major"):
        s1, s8 = by[(f"{layout}, 1 device", 1)], by[(f"{layout}, 1 device", 8)]
        line = f"{layout}: time(8 patterns) / time(1 pattern) = {s8 / s1:.2f} on 1 device"
        if mesh is not None:
            m1, m8 = by[(f"{layout}, {n_dev} devices", 1)], by[(f"{layout}, {n_dev} devices", 8)]
            line += (
                f", {m8 / m1:.2f} on {n_dev} devices; {n_dev}-device speed-up {s1 / m1:.2f}x (P=1), "
                f"{s8 / m8:.2f}x (P=8)"
            )
        print(line)
    print(
        f"max relative difference: sssjax vs np.add.at on the subset {err:.1e}; between the sssjax "
        f"variants (layouts, device counts) {agree:.1e}"
    )
    print(f"load average at the end {os.getloadavg()[0]:.1f} (other processes on these cores slow every row)")


if __name__ == "__main__":
    main()
