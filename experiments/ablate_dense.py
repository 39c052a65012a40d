"""Tile U-Net vs dense predictor (issue: relighting at the paper's scale): the paper's Attention
U-Net predicting each pixel's footprint from its own K x K tile, against the same net run fully
convolutionally over the whole HF image to per-pixel basis coefficients
(``model.name = "dense_attention_unet"``, sssjax/models/dense.py), same data, same steps.

    python experiments/ablate_dense.py [size=smoke|default] [steps=N] [data_from=runs/demo]

Writes runs/ablate_dense/table.md: footprint PSNR per split, relit PSNR against the noiseless
capture per test pattern (U-Net and U-Net + energy gains) on the held-out view and the unseen
object, beside the pipeline ceiling, and the time to predict one view's footprints.
"""

import json
import sys
import time
from pathlib import Path

import common
from sssjax.config import parse_arg

SWEEP = ["model=attention_unet", "model=dense_attention_unet"]


def get_config(arg=None):
    a = parse_arg(arg)
    c = common.get_base_config(smoke=bool(a.get("smoke", False)))
    model = a.get("model", "dense_attention_unet")
    if model == "attention_unet":
        common.use_tile_model(c)
    elif model != "dense_attention_unet":
        raise ValueError(f"ablate_dense.py: model={model!r}, expected attention_unet or dense_attention_unet")
    if "steps" in a:
        c.train.steps = int(a["steps"])
    return c


def predict_time(run_dir: Path, session_dir: str) -> float:
    """Seconds to predict every masked pixel's footprint of one view (after a warm-up call)."""
    import numpy as np

    from sssjax.io.session import RawPipeline, Session
    from sssjax.jobs.relight import view_inputs
    from sssjax.io.run import load_run
    from sssjax.inference import predict_footprints

    config, meta, params, predictor, _ = load_run(run_dir)
    view = view_inputs(
        Session(session_dir, pipeline=RawPipeline.from_meta(meta, f"{config.data.dataset}/dataset.json"))
    )
    k, scale, batch = int(meta["k"]), float(meta["target_scale"]), int(config.relight.batch)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        fn = predictor.pixel_fn(params, view, scale=scale)
        energy = view["light"] * scale
        fp = predict_footprints(fn, inputs=view["inputs"], energy=energy, mask=view["mask"], k=k, batch=batch)
        np.asarray(fp)
        times.append(time.perf_counter() - t0)
    return times[-1]


def noiseless_table(root: Path, variants: list[str]) -> str:
    lines = []
    for view in ("soap2/front", "soap/back"):
        rows, pats = [], None
        for arg in variants:
            ev = json.loads((root / arg.replace("=", "-") / "eval" / "report.json").read_text())
            info = ev["relit"].get(view)
            if info is None:
                continue
            pats = list(info["unet"])
            if not rows:
                for m in ("noise_floor", "truth_decoded_geometry"):
                    if m in info:
                        rows.append((m, [info[m][p].get("noiseless", {}).get("psnr") for p in pats]))
            for m in ("unet", "unet_refined"):
                rows.append((f"{arg.split('=')[1]} {m}", [info[m][p].get("noiseless", {}).get("psnr") for p in pats]))
        if not rows:
            continue
        lines += [f"### {view}: relit PSNR vs noiseless (dB)", "", "| | " + " | ".join(pats) + " |"]
        lines.append("|---|" + "---|" * len(pats))
        for name, vals in rows:
            lines.append(f"| {name} | " + " | ".join("-" if v is None else f"{v:.2f}" for v in vals) + " |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    opts = parse_arg(",".join(sys.argv[1:]))
    common.run_sweep(
        __file__,
        SWEEP,
        name="ablate_dense",
        size=opts.get("size", "default"),
        steps=opts.get("steps"),
        methods=("unet", "unet_refined"),
        data_from=opts.get("data_from"),
    )
    root = Path("runs") / "ablate_dense"
    session = str(root / "sessions" / "soap2-front")
    speed = ["", "| variant | predict one view's footprints (s) |", "|---|---|"]
    for arg in SWEEP:
        speed.append(f"| {arg} | {predict_time(root / arg.replace('=', '-'), session):.2f} |")
    text = (root / "table.md").read_text() + "\n" + noiseless_table(root, SWEEP) + "\n".join(speed) + "\n"
    (root / "table.md").write_text(text)
    print(text)
