"""The cost of the raw pipeline, in numbers: one virtual-rig scene captured as RGB and as raw
RGGB mosaics, decoded and extracted with each raw-pipeline setting.

    python experiments/raw_pipeline_cost.py [size=smoke|default] [object=soap]

Prints (and writes runs/raw_pipeline_cost/table.md) per capture: correspondence RMS error and
the fraction under 0.5 projector px against the simulator's truth (on the object), the valid
fraction, and the footprint error of the extracted targets against the RGB capture's targets
on the same pixels (relative L2) and against the ground-truth energy (median ratio).
"""

import sys
from pathlib import Path

import numpy as np

from hw.simulate import read_ground_truth, simulate
from sssjax.config import parse_arg
from sssjax.io.session import RawPipeline, Session
from sssjax.jobs.decode import decode_session
from sssjax.jobs.extract import extract_session


def main(argv):
    a = parse_arg(",".join(argv))
    size, obj = a.get("size", "smoke"), a.get("object", "soap")
    root = Path("runs") / "raw_pipeline_cost"
    rgb = simulate(root / f"{obj}-rgb", preset=obj, size=size, cfa=None, progress=False)
    raw = simulate(root / f"{obj}-raw", preset=obj, size=size, cfa="RGGB", progress=False)
    gt = read_ground_truth(rgb)
    cases = [("RGB capture", rgb, RawPipeline())]
    for method in ("bilinear", "malvar2004", "menon2007"):
        cases.append((f"raw, {method}", raw, RawPipeline(median_size=0, demosaic=method)))
    cases.append(("raw, median 3 + malvar2004 (paper)", raw, RawPipeline(median_size=3, demosaic="malvar2004")))
    ref = None
    rows = []
    for name, path, pipe in cases:
        s = Session(path, pipeline=pipe)
        dec = decode_session(s)
        both = dec.mask & gt["mask"]
        err = np.hypot(*(dec.correspondence - gt["correspondence"])[both].T)
        part = extract_session(s, k=int(gt["info"]["k"]))
        tiles = {tuple(c): t for c, t in zip(part["coords"], part["targets"])}
        if ref is None:
            ref = tiles
        common = [c for c in tiles if c in ref]
        rel = np.sqrt(
            sum(float(np.sum((tiles[c] - ref[c]) ** 2)) for c in common)
            / max(sum(float(np.sum(ref[c] ** 2)) for c in common), 1e-12)
        )
        g = np.asarray(gt["footprints"])
        m = np.asarray(gt["info"]["config"]["crosstalk"])
        ratio = [tiles[c].sum() / max((g[c] @ m.T).sum(), 1e-9) for c in tiles if gt["mask"][c]]
        rows.append(
            (
                name,
                float(np.sqrt(np.mean(err**2))),
                float(np.mean(err < 0.5)),
                float(dec.mask.mean()),
                len(tiles),
                rel,
                float(np.median(ratio)),
            )
        )
    lines = [
        f"# Raw pipeline cost ({obj}, {size})",
        "",
        "| capture / pipeline | corr RMS (proj px) | < 0.5 px | valid | tiles | target rel. L2 vs RGB "
        "| energy ratio vs GT |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {n} | {r:.3f} | {100 * f:.1f}% | {100 * v:.1f}% | {t} | {e:.3f} | {q:.3f} |" for n, r, f, v, t, e, q in rows
    ]
    table = "\n".join(lines) + "\n"
    (root / "table.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main(sys.argv[1:])
