"""The training-recipe ablation: steps, learning-rate schedule, crop size and model width against
training time and relit PSNR on the validation views (the views every default is chosen on).

    python experiments/ablate_recipe.py [run=runs/demo/run] [only=NAME+NAME] [eval=unet_refined]

Every variant starts from the trained run's own config (its dataset, split, model, loss and
seed), changes only the recipe keys it names (:data:`VARIANTS`), trains into
``RUN/../recipe/<variant>`` and is scored on the validation views alone: the raw U-Net and the
refined one (``unet_refined``), each test pattern's PSNR against the noiseless expected capture
(colour-corrected inside the object mask, as ``sssjax evaluate`` does). The oracle and the other
references are skipped: they do not depend on the recipe. ``eval=unet_local`` scores the
gather-form refinement instead (seconds a view, not a minute). Writes ``RUN/../recipe.md`` after
every variant (a crash keeps what finished); rerunning reuses the variants already trained.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import common

# name -> recipe overrides of the run's config (``--config.KEY=VALUE``); the first is the run's own
# recipe retrained, so every time is measured in the same run on the same machine.
VARIANTS: dict[str, dict[str, object]] = {
    "base": {},
    "base_seed1": {"train.seed": 1},  # the run's recipe from another seed: how far training noise alone moves it
    "steps1000": {"train.steps": 1000},
    "steps500": {"train.steps": 500},
    "steps1000_cosine": {"train.steps": 1000, "optim.schedule": "cosine", "optim.warmup_steps": 50},
    "steps500_cosine_lr2e-3": {
        "train.steps": 500,
        "optim.schedule": "cosine",
        "optim.warmup_steps": 25,
        "optim.lr": 2e-3,
    },
    "steps250": {"train.steps": 250},
    "steps250_cosine_lr2e-3": {
        "train.steps": 250,
        "optim.schedule": "cosine",
        "optim.warmup_steps": 25,
        "optim.lr": 2e-3,
    },
    "steps1000_cosine_crop32_batch16": {
        "train.steps": 1000,
        "optim.schedule": "cosine",
        "optim.warmup_steps": 50,
        "data.dense.crop": 32,
        "data.dense.batch": 16,
    },
    "steps1000_cosine_narrow": {
        "train.steps": 1000,
        "optim.schedule": "cosine",
        "optim.warmup_steps": 50,
        "model.features": (8, 16, 32),
    },
}


def variant_config(base: dict, overrides: dict[str, object]):
    """The run's stored config ``base`` with ``overrides`` applied (errors name the key)."""
    from sssjax.base_config import complete_config
    from sssjax.config import apply_overrides

    config = complete_config(base)
    return apply_overrides(config, [f"--config.{k}={v!r}" for k, v in overrides.items()])


def main(argv: list[str]) -> str:
    import numpy as np

    from sssjax.config import parse_arg
    from sssjax.jobs.evaluate import run_evaluate
    from sssjax.jobs.train import train_and_evaluate

    args = parse_arg(",".join(argv))
    run = common.run_folder(args)
    base = json.loads((run / "config.json").read_text())
    validation = list(base["data"]["split"]["validation_views"])
    if not validation:
        raise SystemExit(f"{run}: the run has no validation views (data.split.validation_views); nothing to choose on")
    only = str(args.get("only", "")).split("+") if args.get("only") else list(VARIANTS)
    unknown = [n for n in only if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"only={'+'.join(unknown)}: expected variants among {', '.join(VARIANTS)}")
    refined = str(args.get("eval", "unet_refined"))
    if refined not in ("unet_refined", "unet_local"):
        raise SystemExit(f"eval={refined!r}: expected 'unet_refined' or 'unet_local'")
    root = run.parent / "recipe"
    record = root / "record.json"
    rows = json.loads(record.read_text()) if record.is_file() else {}
    for name in only:
        config = variant_config(base, VARIANTS[name])
        work = root / name
        if name not in rows or rows[name].get("eval") != refined:
            t0 = time.time()
            train_and_evaluate(config, work, progress=False)
            seconds = time.time() - t0
            t0 = time.time()
            ev = run_evaluate(
                work, work / "eval", methods=("unet", refined), views=validation, oracle=False, progress=False
            )
            psnr = {
                m: {
                    f"{v}:{pn}": float(info[m][pn]["noiseless"]["psnr"])
                    for v, info in ev["relit"].items()
                    for pn in info[m]
                }
                for m in ("unet", refined)
            }
            rows[name] = dict(
                eval=refined,
                steps=int(config.train.steps),
                train_s=rows.get(name, {}).get("train_s", seconds),
                eval_s=time.time() - t0,
                psnr=psnr,
            )
            root.mkdir(parents=True, exist_ok=True)
            record.write_text(json.dumps(rows, indent=2) + "\n")
        r = rows[name]
        print(
            f"{name}: {r['train_s']:.0f} s train; {refined} "
            f"{np.mean(list(r['psnr'][refined].values())):.2f} dB (raw {np.mean(list(r['psnr']['unet'].values())):.2f})"
        )
        table = recipe_table(run, rows, refined)
        (run.parent / "recipe.md").write_text(table)
    print(table)
    return table


def recipe_table(run: Path, rows: dict, refined: str) -> str:
    """The markdown table of the variants in ``rows`` (``record.json``)."""
    import numpy as np

    names = [n for n in VARIANTS if n in rows and rows[n]["eval"] == refined]
    patterns = list(rows[names[0]]["psnr"][refined]) if names else []
    base = rows.get("base")
    lines = [
        f"# Training recipe on {run.parent.name}'s dataset, scored on the validation views",
        "",
        f"Relit PSNR (dB) against the noiseless expected capture, `{refined}` per pattern and the mean of the "
        "raw `unet` and of it; train s: wall time of `train_and_evaluate` on this machine, in one run.",
        "",
        "| variant | overrides | steps | train s | unet mean | "
        + " | ".join(p.split(":")[-1] for p in patterns)
        + f" | {refined} mean | vs base |",
        "|---|---|---|---|---|" + "---|" * len(patterns) + "---|---|",
    ]
    for n in names:
        r = rows[n]
        mean = float(np.mean([r["psnr"][refined][p] for p in patterns]))
        delta = "" if base is None else f"{mean - float(np.mean(list(base['psnr'][refined].values()))):+.2f}"
        over = ", ".join(f"{k}={v}" for k, v in VARIANTS[n].items()) or "(the run's own)"
        lines.append(
            f"| {n} | {over} | {r['steps']} | {r['train_s']:.0f} | {np.mean(list(r['psnr']['unet'].values())):.2f} | "
            + " | ".join(f"{r['psnr'][refined][p]:.2f}" for p in patterns)
            + f" | {mean:.2f} | {delta} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    from sssjax.hostdevices import configure_host_devices

    configure_host_devices()  # as `sssjax train` does: batches split over the CPU cores
    main(sys.argv[1:])
