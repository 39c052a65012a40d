"""Benchmark sssjax.raw.demosaic beside colour-demosaicing and OpenCV.

Times each sssjax method (jitted, after warm-up, best of a few, block_until_ready) on a
3000x3200 RGGB mosaic (the paper's camera; ``--quick``: 512x640) built by tiling
scikit-image's bundled natural images, next to colour-demosaicing's same method and
OpenCV's ``cv2.demosaicing`` (bilinear and edge-aware on uint16, VNG on uint8, which is
all OpenCV's VNG accepts). Prints time and PSNR against the original for each, the
ratios sssjax Malvar vs colour-demosaicing Malvar (target >= 20x) and sssjax bilinear
vs OpenCV bilinear (target: within 5x), and a PSNR table per method and CFA layout on a
smaller image, also written to ``bench_out/demosaic_psnr.md``.

OpenCV names Bayer codes by a different corner convention in some versions, so the code
for each layout is chosen empirically (best PSNR against ground truth among all
candidate codes) and printed.

    .venv/bin/python experiments/benchmarks/bench_demosaic.py [--quick] [--repeats N]
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from pathlib import Path

import colour_demosaicing as cd
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import skimage.data
import skimage.transform

from sssjax import raw

PEER_METHODS = {
    "bilinear": cd.demosaicing_CFA_Bayer_bilinear,
    "malvar2004": cd.demosaicing_CFA_Bayer_Malvar2004,
    "menon2007": cd.demosaicing_CFA_Bayer_Menon2007,
}
# OpenCV variant -> (code suffix, input bit depth).
OPENCV_VARIANTS = {"bilinear": ("", 16), "VNG": ("_VNG", 8), "EA": ("_EA", 16)}
BORDER = 8  # PSNR ignores this many pixels at each edge: border rules differ by library


def natural_canvas(height: int, width: int) -> np.ndarray:
    """`(height, width, 3)` float64 in [0, 1]: scikit-image's bundled colour photographs
    tiled in cells near their native size (so the canvas keeps natural detail), with
    alternating flips so that neighbouring cells differ."""
    sources = [
        skimage.data.astronaut(),
        skimage.data.coffee(),
        skimage.data.chelsea(),
        skimage.data.rocket(),
        skimage.data.stereo_motorcycle()[0],
    ]
    cell_h, cell_w = 500, 640
    canvas = np.empty((height, width, 3), np.float64)
    k = 0
    for y in range(0, height, cell_h):
        for x in range(0, width, cell_w):
            h, w = min(cell_h, height - y), min(cell_w, width - x)
            image = sources[k % len(sources)].astype(np.float64) / 255.0
            if k % 2:
                image = image[:, ::-1]
            if (k // len(sources)) % 2:
                image = image[::-1]
            canvas[y : y + h, x : x + w] = skimage.transform.resize(image, (cell_h, cell_w), anti_aliasing=True)[:h, :w]
            k += 1
    return canvas


def psnr(estimate: np.ndarray, truth: np.ndarray) -> float:
    """PSNR in dB (peak 1) over the image minus `BORDER` pixels at each edge."""
    inner = np.s_[BORDER:-BORDER, BORDER:-BORDER]
    err = np.asarray(estimate, np.float64)[inner] - truth[inner]
    return float(10 * np.log10(1.0 / np.mean(err**2)))


def best_time(fn: Callable[[], object], repeats: int, *, budget_s: float = 20.0) -> float:
    """Best wall time of `repeats` calls after one warm-up call; stops early once the
    calls have used `budget_s` (slow peers at full size)."""
    jax.block_until_ready(fn())
    best, spent = float("inf"), 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        dt = time.perf_counter() - t0
        best, spent = min(best, dt), spent + dt
        if spent > budget_s:
            break
    return best


def to_bits(mosaic: np.ndarray, bits: int) -> np.ndarray:
    peak = (1 << bits) - 1
    return np.clip(np.round(mosaic * peak), 0, peak).astype(np.uint16 if bits == 16 else np.uint8)


def opencv_demosaic(mosaic: np.ndarray, code: int, bits: int) -> np.ndarray:
    """`cv2.demosaicing` on the quantised mosaic, back to float in [0, 1]."""
    return cv2.demosaicing(to_bits(mosaic, bits), code).astype(np.float64) / ((1 << bits) - 1)


def pick_opencv_code(image: np.ndarray, cfa: str, variant: str) -> tuple[str, int]:
    """The `cv2.COLOR_Bayer*` code whose output best matches `image` mosaiced as `cfa`."""
    suffix, bits = OPENCV_VARIANTS[variant]
    mosaic = cd.mosaicing_CFA_Bayer(image, cfa)
    layouts = [cfa] + [layout for layout in raw.CFA_LAYOUTS if layout != cfa]  # ties go to the plain name
    names = [
        f"COLOR_Bayer{layout}2{order}{suffix}"
        for order in ("RGB", "BGR")
        for layout in layouts
        if hasattr(cv2, f"COLOR_Bayer{layout}2{order}{suffix}")
    ]
    scores = {name: psnr(opencv_demosaic(mosaic, getattr(cv2, name), bits), image) for name in names}
    name = max(scores, key=scores.get)  # first of the best on ties
    return name, getattr(cv2, name)


def psnr_table(image: np.ndarray) -> str:
    """Markdown table: PSNR (dB) of each implementation on `image` for every layout."""
    rows: dict[str, dict[str, float]] = {}
    codes: dict[str, str] = {}
    for cfa in raw.CFA_LAYOUTS:
        mosaic = cd.mosaicing_CFA_Bayer(image, cfa)
        for method, peer in PEER_METHODS.items():
            ours = np.asarray(raw.demosaic(mosaic, cfa=cfa, method=method))
            rows.setdefault(f"sssjax {method}", {})[cfa] = psnr(ours, image)
            rows.setdefault(f"colour-demosaicing {method}", {})[cfa] = psnr(peer(mosaic, cfa), image)
        for variant, (_, bits) in OPENCV_VARIANTS.items():
            name, code = pick_opencv_code(image, cfa, variant)
            codes[f"{variant} {cfa}"] = name
            theirs = opencv_demosaic(mosaic, code, bits)
            rows.setdefault(f"OpenCV {variant} (uint{bits})", {})[cfa] = psnr(theirs, image)
    lines = [
        f"PSNR (dB, peak 1, {BORDER}-px border excluded) on a {image.shape[0]}x{image.shape[1]} natural image",
        "",
        "| method | " + " | ".join(raw.CFA_LAYOUTS) + " |",
        "|---|" + "---:|" * len(raw.CFA_LAYOUTS),
    ]
    for name, per_cfa in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{per_cfa[c]:.2f}" for c in raw.CFA_LAYOUTS) + " |")
    lines += ["", "OpenCV codes used: " + ", ".join(f"{k}: {v}" for k, v in codes.items())]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="512x640 instead of 3000x3200")
    parser.add_argument("--repeats", type=int, default=7, help="timed calls per implementation")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[2] / "bench_out")
    args = parser.parse_args()

    height, width = (512, 640) if args.quick else (3000, 3200)
    cfa = "RGGB"
    truth = natural_canvas(height, width)
    mosaic = cd.mosaicing_CFA_Bayer(truth, cfa)
    mosaic_dev = jax.device_put(mosaic.astype(np.float32))
    print(
        f"demosaic {height}x{width} {cfa} mosaic, jax {jax.__version__} on {jax.devices()[0].platform}, "
        f"OpenCV {cv2.__version__} ({cv2.getNumThreads()} threads), best of {args.repeats}, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )

    results: list[tuple[str, str, float, float]] = []
    for method, peer in PEER_METHODS.items():
        fn = lambda m=method: raw.demosaic(mosaic_dev, cfa=cfa, method=m)  # noqa: E731
        results.append(("sssjax", method, best_time(fn, args.repeats), psnr(np.asarray(fn()), truth)))
        fn = lambda p=peer: p(mosaic, cfa)  # noqa: E731
        results.append(("colour-demosaicing", method, best_time(fn, args.repeats), psnr(fn(), truth)))
    # The floor for any jitted demosaic: writing a fresh (H, W, 3) float32 array.
    floor = jax.jit(lambda m: jnp.stack([m, m, m], axis=-1))
    results.append(("jax (H,W,3) write", "floor", best_time(lambda: floor(mosaic_dev), args.repeats), float("nan")))
    small = truth[:256, :320]
    for variant, (_, bits) in OPENCV_VARIANTS.items():
        name, code = pick_opencv_code(small, cfa, variant)
        print(f"OpenCV {variant}: {cfa} mosaic -> cv2.{name} (best PSNR of the candidate codes)")
        quantised = to_bits(mosaic, bits)
        elapsed = best_time(lambda q=quantised, c=code: cv2.demosaicing(q, c), args.repeats)
        results.append((f"OpenCV (uint{bits})", variant, elapsed, psnr(opencv_demosaic(mosaic, code, bits), truth)))

    print(f"\n{'implementation':<20} {'method':<11} {'time ms':>9} {'PSNR dB':>8}")
    for impl, method, elapsed, quality in results:
        print(f"{impl:<20} {method:<11} {1e3 * elapsed:>9.1f} {quality:>8.2f}")
    t = {(impl, method): elapsed for impl, method, elapsed, _ in results}
    malvar = t["colour-demosaicing", "malvar2004"] / t["sssjax", "malvar2004"]
    menon = t["colour-demosaicing", "menon2007"] / t["sssjax", "menon2007"]
    bilinear = t["sssjax", "bilinear"] / t["OpenCV (uint16)", "bilinear"]
    print(f"\nsssjax Malvar is {malvar:.1f}x faster than colour-demosaicing Malvar (target >= 20x)")
    print(f"sssjax Menon is {menon:.1f}x faster than colour-demosaicing Menon")
    print(f"sssjax bilinear takes {bilinear:.2f}x OpenCV bilinear's time (target <= 5x)")

    table = psnr_table(skimage.data.astronaut().astype(np.float64) / 255.0)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "demosaic_psnr.md").write_text(table)
    print(f"\n{table}\nwritten to {args.out / 'demosaic_psnr.md'}")


if __name__ == "__main__":
    main()
