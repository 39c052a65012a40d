"""Does the oracle ceiling need 40 CGLS iterations from zero? (docs/results.md, "Speed")

The ``oracle`` (sssjax.jobs.evaluate.oracle_coefficients) fits footprints in the run's basis to a
view's noiseless dot and light frames; it costs most of the evaluation's time (about 3 minutes
per scored view of the demo on 2 CPU cores). This starts it from the view's own dataset targets
(the same fit to the noisy dot frames and the HF light frames, already in the dataset) and runs
fewer iterations, and compares its relit PSNR against the noiseless image with the reference
(40 iterations from zero) on every scored view and test pattern, with the seconds of each.

    python experiments/oracle_warm_start.py                     # runs/demo/run, 10 and 20 iterations
    python experiments/oracle_warm_start.py run=runs/x/run,iterations=15

Writes ``RUN/../oracle_warm_start.md``.
"""

from __future__ import annotations

import sys
import time

import common


def main(argv: list[str]) -> str:
    from sssjax.hostdevices import configure_host_devices

    configure_host_devices()
    import jax.numpy as jnp
    import numpy as np

    from sssjax.config import parse_arg
    from sssjax.io.dataset import FootprintDataset
    from sssjax.io.run import load_run_meta
    from sssjax.io.session import RawPipeline, Session
    from sssjax.jobs.evaluate import oracle_coefficients
    from sssjax.jobs.relight import gain_options, lowrank_relighter, view_inputs

    args = parse_arg(argv[0] if argv else "")
    run = common.run_folder(args)
    iters = [int(v) for v in str(args.get("iterations", "10:20")).split(":")]
    config, meta = load_run_meta(run)
    ds = FootprintDataset(config.data.dataset)
    scored = {v["name"] for v in common.scored_views(config, ds.meta["views"])}
    scale, basis = float(meta["target_scale"]), np.asarray(ds.basis(), np.float32)
    frames = gain_options(config)["frames"]
    pipeline = RawPipeline.from_meta(ds.meta, f"{ds.root}/dataset.json")
    dense = ds.dense()
    rows, seconds = [], {"reference": []} | {f"warm_{n}": [] for n in iters}
    for vi, v in enumerate(ds.meta["views"]):
        if v["name"] not in scored:
            continue
        session = Session(v["session"], pipeline=pipeline)
        view = view_inputs(session)
        fits = {}
        t0 = time.perf_counter()
        fits["reference"] = oracle_coefficients(session, basis, ds.meta["target_fit"], k=ds.k, light_frames=frames)
        seconds["reference"].append(time.perf_counter() - t0)
        start = np.asarray(dense["dense_coeffs"][vi], np.float32) / scale
        for n in iters:
            t0 = time.perf_counter()
            fits[f"warm_{n}"] = oracle_coefficients(
                session, basis, ds.meta["target_fit"], k=ds.k, light_frames=frames, init=start, iterations=n
            )
            seconds[f"warm_{n}"].append(time.perf_counter() - t0)
        methods = {
            m: lowrank_relighter(jnp.asarray(a * scale), jnp.asarray(basis), view, scale=scale) for m, a in fits.items()
        }
        psnr = common.relit_psnr(v["name"], session, view, ds, scale, methods)
        for pn in psnr["reference"]:
            rows.append((v["name"], pn, {m: psnr[m][pn] for m in fits}))
        print(v["name"], {m: round(float(np.mean(s[-1:])), 1) for m, s in seconds.items()}, flush=True)
    names = list(seconds)
    lines = [
        f"# The oracle ceiling warm-started from the dataset's targets ({run.parent.name})",
        "",
        "Relit PSNR (dB) against the noiseless image, colour-corrected, inside the decoded object mask;",
        "reference: 40 CGLS iterations from zero; warm_N: N iterations from the view's dataset targets.",
        "",
        "| view | pattern | " + " | ".join(names) + " | " + " | ".join(f"{n} - reference" for n in names[1:]) + " |",
        "|---|---|" + "---|" * (2 * len(names) - 1),
    ]
    gaps = {n: [] for n in names[1:]}
    for view, pn, p in rows:
        for n in names[1:]:
            gaps[n].append(p[n] - p["reference"])
        lines.append(
            f"| {view} | {pn} | " + " | ".join(f"{p[n]:.2f}" for n in names) + " | "
            + " | ".join(f"{p[n] - p['reference']:+.2f}" for n in names[1:]) + " |"
        )  # fmt: skip
    lines += [
        "",
        "| fit | seconds per view (mean) | largest drop below the reference (dB) | mean change (dB) |",
        "|---|---|---|---|",
    ]
    for n in names:
        g = gaps.get(n, [0.0])
        lines.append(f"| {n} | {np.mean(seconds[n]):.1f} | {max(0.0, -min(g)):.2f} | {np.mean(g):+.2f} |")
    text = "\n".join(lines) + "\n"
    (run.parent / "oracle_warm_start.md").write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main(sys.argv[1:])
