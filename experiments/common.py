"""What the experiment files share: the base config (:func:`sssjax.base_config.get_base_config`,
re-exported here), the tile-model switch, the sweep runner, and a trained run's folder and scored
views for the scripts that compare methods on them.
"""

from pathlib import Path
from types import SimpleNamespace

import ml_collections

# The base config lives in the package, so a run folder's stored config is completed from the
# same defaults (sssjax.base_config.complete_config); experiments import it from here.
from sssjax.base_config import FULL_FIT, VIRTUAL_RIG_FIT, get_base_config  # noqa: F401


def run_folder(args) -> Path:
    """The ``run=`` argument of a comparison script (``sssjax.config.parse_arg``'s dict), default
    this checkout's ``runs/demo/run`` (what ``make demo`` trains), resolved."""
    return Path(str(args.get("run", Path(__file__).resolve().parents[1] / "runs" / "demo" / "run"))).resolve()


def scored_views(config, views: list[dict]) -> list[dict]:
    """The dataset ``views`` a report scores (``config.data.split``): its validation and held-out
    views and every view of a held-out object, in the dataset's order."""
    split = config.data.split
    names = set(split.validation_views) | set(split.heldout_views)
    objects = set(split.heldout_objects)
    return [v for v in views if v["name"] in names or v["object"] in objects]


def scored_run(argv: list[str]) -> SimpleNamespace:
    """A comparison script's trained run (its ``run=`` argument, :func:`run_folder`) and what it
    scores: ``run`` (the folder), ``config``, ``params``, ``predictor``, ``step``, ``ds`` (its
    dataset), ``views`` (:func:`scored_views`), ``scale`` (the target scale) and ``pipeline`` (the
    raw pipeline the targets were fitted through)."""
    from sssjax.config import parse_arg
    from sssjax.io.dataset import FootprintDataset
    from sssjax.io.run import load_run
    from sssjax.io.session import RawPipeline

    run = run_folder(parse_arg(argv[0] if argv else ""))
    config, meta, params, predictor, step = load_run(run)
    ds = FootprintDataset(config.data.dataset)
    return SimpleNamespace(
        run=run,
        config=config,
        params=params,
        predictor=predictor,
        step=step,
        ds=ds,
        views=scored_views(config, ds.meta["views"]),
        scale=float(meta["target_scale"]),
        pipeline=RawPipeline.from_meta(ds.meta, f"{ds.root}/dataset.json"),
    )


def relit_psnr(name: str, session, view: dict, ds, scale: float, methods: dict) -> dict[str, dict[str, float]]:
    """``{method: {test pattern: dB}}``: each whole-image relighter of ``methods`` on view ``name``,
    relit PSNR against the noiseless image, colour-corrected, inside the object mask, as ``sssjax
    evaluate`` scores it (:func:`sssjax.jobs.evaluate.evaluate_view`)."""
    from sssjax.jobs.evaluate import evaluate_view

    res = evaluate_view(name, session, predictors={}, view=view, k=ds.k, scale=scale, band_rows=16, batch=256,
                        fig_dir=None, image_methods=methods)  # fmt: skip
    return {m: {p: r["noiseless"]["psnr"] for p, r in res[m].items()} for m in methods}


def write_table(path: Path, lines: list[str]) -> str:
    """A comparison script's markdown table: ``lines`` joined, written to ``path``, printed and
    returned."""
    table = "\n".join(lines) + "\n"
    Path(path).write_text(table)
    print(table)
    return table


def int_list(args: dict, key: str, default: str, *, least: int, what: str, example: str) -> list[int]:
    """``args[key]`` (default ``default``) as comma-separated integers, each at least ``least``; a
    ``SystemExit`` naming the argument and ``what`` it expects otherwise, before any work."""
    try:
        out = [int(x) for x in args.get(key, default).split(",")]
    except ValueError:
        out = []
    if not out or min(out) < least:
        raise SystemExit(f"{key}={args[key]!r}: expected comma-separated {what} >= {least}, e.g. {example}")
    return out


def use_tile_model(c: ml_collections.ConfigDict, name: str = "attention_unet") -> ml_collections.ConfigDict:
    """The paper's tile model (``attention_unet`` or ``unet``, GroupNorm over each tile) in place
    of the default dense predictor: the ablations of the paper's losses, parameterisations, target
    kinds and the relit-image loss are about it."""
    c.model.name = name
    c.model.norm = "group"
    return c


def run_sweep(
    config_file: str,
    args: list,
    *,
    name: str,
    size: str = "default",
    steps: int | None = None,
    methods: tuple = ("unet",),
    extra_terms_fn=None,
    data_from: str | None = None,
) -> str:
    """Run one experiment file over a list of arg strings on the same virtual-rig data.

    Data: the base config's training, held-out and unseen views simulated at ``size`` into
    ``runs/NAME/sessions`` (reused when present) and extracted once. Each variant trains into
    ``runs/NAME/<arg>`` with the same data and steps and is evaluated (footprint metrics per split
    and relit PSNR per pattern, ``methods``). Writes and returns ``runs/NAME/table.md``.
    ``extra_terms_fn(config, dataset_meta) -> dict`` supplies extra loss terms (the relit loss).
    """
    import json
    import sys
    from pathlib import Path

    if "jax" not in sys.modules:  # a script run: split batches over the CPU cores (sssjax/hostdevices.py)
        from sssjax.hostdevices import configure_host_devices

        configure_host_devices()

    import numpy as np

    from hw.simulate import simulate_views
    from sssjax.config import load_config
    from sssjax.io.dataset import FootprintDataset
    from sssjax.io.session import RawPipeline
    from sssjax.jobs.evaluate import run_evaluate
    from sssjax.jobs.extract import run_extract
    from sssjax.jobs.train import train_and_evaluate

    root = Path("runs") / name
    smoke = size == "smoke"
    base = get_base_config(smoke=smoke)
    base.sim.size = size
    views = list(base.sim.train_views) + list(base.sim.test_views) + list(base.sim.unseen_views)
    if data_from:  # reuse another job's sessions (e.g. the demo's runs/demo/sessions) and dataset
        root.mkdir(parents=True, exist_ok=True)
        for sub in ("sessions", "dataset"):
            if not (root / sub).exists() and (Path(data_from) / sub).exists():
                (root / sub).symlink_to((Path(data_from) / sub).resolve())
    sessions = simulate_views(base, root / "sessions", views=views, noiseless=False, dot_stride=1)
    ds_dir = root / "dataset"
    if not (ds_dir / "dataset.json").exists():
        from sssjax.dotfit import TargetFitConfig

        run_extract(
            sessions,
            str(ds_dir),
            k=base.data.k,
            dtype=base.data.dtype,
            targets=base.data.targets,
            fit=TargetFitConfig(**base.data.target_fit),
            pipeline=RawPipeline(median_size=base.data.median_size, demosaic=base.data.demosaic),
            progress=False,
        )
    meta = FootprintDataset(ds_dir).meta
    rows = []
    for arg in args:
        spec = f"{config_file}:{arg}" + (",smoke" if smoke else "")
        c = load_config(spec)
        c.data.dataset = str(ds_dir)
        c.data.split.heldout_views = list(base.sim.test_views)
        c.data.split.heldout_objects = sorted({v.split("/")[0] for v in base.sim.unseen_views})
        if steps:
            c.train.steps = steps
        extra = extra_terms_fn(c, meta) if extra_terms_fn else None
        work = root / arg.replace("=", "-").replace(",", "_")
        res = train_and_evaluate(c, work, extra_terms=extra, progress=False)
        ev = run_evaluate(work, work / "eval", methods=methods, progress=False)
        relit = {}
        for view, info in ev["relit"].items():
            for pn, m in info["unet"].items():
                relit.setdefault((ev["roles"][view], m["kind"]), []).append(m["psnr"])
        fp = {split: res.get(split, {}) for split in ("test", "heldout_view", "heldout_object")}
        rows.append((arg, fp, {k: float(np.mean(v)) for k, v in relit.items()}))
        print(f"{arg}: " + json.dumps({s: round(m.get("psnr", float("nan")), 2) for s, m in fp.items()}))
        table = _sweep_table(name, size, c.train.steps, rows)
        (root / "table.md").write_text(table)  # after every variant: a crash keeps what finished
    print(table)
    return table


def _sweep_table(name, size, steps, rows):
    lines = [
        f"# {name} ({size}, {steps} steps, same data for every variant)",
        "",
        "| variant | fp PSNR test | fp PSNR held-out view | fp PSNR unseen | tail err unseen | energy err unseen | "
        "relit PSNR held-out view smooth | fine | relit PSNR unseen smooth | fine |",
        "|---|" + "---|" * 9,
    ]
    for arg, fp, relit in rows:

        def g(split, key):
            v = fp.get(split, {}).get(key)
            return f"{v:.3g}" if v is not None else "-"

        def r(role, kind):
            v = relit.get((role, kind))
            return f"{v:.2f}" if v is not None else "-"

        lines.append(
            f"| {arg} | {g('test', 'psnr')} | {g('heldout_view', 'psnr')} | {g('heldout_object', 'psnr')} | "
            f"{g('heldout_object', 'tail_error')} | {g('heldout_object', 'energy_error')} | "
            f"{r('heldout_view', 'smooth')} | {r('heldout_view', 'fine')} | "
            f"{r('heldout_object', 'smooth')} | {r('heldout_object', 'fine')} |"
        )
    return "\n".join(lines) + "\n"
