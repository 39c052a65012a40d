"""The base experiment config every experiment starts from (docs/design.md: big_vision-style).

Sections: ``sim`` (which virtual-rig sessions to acquire), ``data`` (dataset, split, batch),
``model``, ``loss``, ``optim``, ``train``, ``eval``, ``relight``. ``smoke=True`` shrinks everything
so the whole experiment runs in seconds (tests use it).
"""

import ml_collections

from sssjax.patterns import TEST_PATTERNS


# The target fit's options beyond the defaults (sssjax.dotfit.TargetFitConfig): FULL_FIT fits
# every PSP frame beside the white, the dot frames' measured Bayer samples only, and a prior of one
# footprint-centre shape across channels (docs/fidelity.md, "soap/back: where the targets' last dB
# go": +0.4 dB on average over the demo's test patterns, 1.75x the fit time).
DEFAULT_FIT = dict(
    light_frames="hf",
    mosaic=False,
    coupling=0.0,
    coupling_window=0,
    background="delta",
    gain_residual="object",
    redemosaic="",
    # The light frames demosaiced again by constant hue: measured on the virtual rig, whose rim is
    # soft (its subsurface light spills past the silhouette onto the table), +1.5 dB on soap/back's
    # gradient; where the rim is hard (SimConfig.silhouette) -2.5 dB, so sssjax's own default, for
    # a lab's sessions, is off (docs/fidelity.md, "The light frames' demosaic").
    light_demosaic="constant_hue",
)
FULL_FIT = dict(light_frames="psp", mosaic=True, coupling=1.0, coupling_window=3)
# (The energy gains and shape refinement at inference fit every PSP capture by default: relight.light_frames.)


def get_base_config(smoke: bool = False) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.smoke = smoke

    c.sim = ml_collections.ConfigDict()
    c.sim.size = "smoke" if smoke else "default"
    c.sim.seed = 0
    c.sim.cfa = "RGGB"  # raw captures, like the paper's camera
    # Training views (with dots); the validation view (held out like a test view: every default is
    # chosen on it, never on the test views); test views (held out, with dots for ground truth);
    # unseen objects: soap2 (the soap family's second member) and printed (another family).
    # smoke: one training object is enough to exercise the training, held-out view and unseen roles
    c.sim.train_views = ["soap/front"] if smoke else ["soap/front", "orange/front", "leaf/front"]
    c.sim.val_views = [] if smoke else ["orange/back"]
    c.sim.test_views = ["soap/back"]
    c.sim.unseen_views = ["soap2/front"] if smoke else ["soap2/front", "printed/front"]
    c.sim.dot_stride = 2 if smoke else 1  # capture every n-th dot shift per axis (1 = the full m x m grid)
    c.sim.relight = ["red_white", "gradient", "oblique_5"] if smoke else list(TEST_PATTERNS)

    c.data = ml_collections.ConfigDict()
    c.data.dataset = ""  # filled by the pipeline (runs/NAME/dataset) or given by --dataset
    c.data.k = 16
    c.data.dtype = "float16"
    # Training targets: "consistent" (footprints whose splat reproduces every dot frame,
    # docs/fidelity.md) or "crop" (the paper's dot-frame crops x |det J|, the ablation).
    c.data.targets = "consistent"
    c.data.target_fit = ml_collections.ConfigDict(dict(rank=8, iterations=10 if smoke else 40))
    c.data.target_fit.update(DEFAULT_FIT)
    c.data.batch_size = 32 if smoke else 64
    # The dense predictor (model.name = "dense_attention_unet") trains on `batch` crops of
    # `crop` x `crop` pixels of the views' coefficient maps (sssjax.models.dense), the pixels within
    # `margin` of a crop edge inside the image unsupervised (they lack the context of a whole view).
    c.data.dense = ml_collections.ConfigDict(
        dict(crop=16 if smoke else 48, batch=8 if smoke else 8, margin=0 if smoke else 8)
    )
    c.data.split = ml_collections.ConfigDict(
        dict(
            kind="blocked",
            test_fraction=0.15,
            block=8 if smoke else 0,
            seed=0,
            heldout_views=[],
            heldout_objects=[],
            validation_views=[],
        )
    )
    c.data.median_size = 0  # raw pipeline: median per Bayer plane (paper step i: 3); 0 = off
    c.data.demosaic = "malvar2004"

    c.model = ml_collections.ConfigDict()
    # The dense predictor (the Attention U-Net over whole views to basis coefficients) won the
    # ablation against the paper's tile model (experiments/ablate_dense.py, README): the tile
    # model is model.name = "attention_unet" with model.norm = "group".
    c.model.name = "dense_attention_unet"
    c.model.features = (16, 32) if smoke else (16, 32, 64)
    c.model.norm = "layer"  # per pixel (a dense model's norm must not span the image)
    c.model.output_activation = "softplus"
    c.model.conv_impl = "auto"
    c.model.parameterisation = "energy_correction"  # won the ablation (experiments/ablate_parameterisation.py)
    c.model.max_log2 = 1.0

    c.loss = ml_collections.ConfigDict()
    c.loss.name = "mse"  # mse | msle | weighted_mse (the paper's inverse-Gaussian weighted MSE)
    c.loss.kwargs = ml_collections.ConfigDict()
    c.loss.weights = ml_collections.ConfigDict(dict(footprint=1.0, relit=0.0))
    # Captures the relit-image term splats and compares with (sssjax.relit_loss.SEQUENCES):
    # "dots" trains on the dot frames themselves, "psp_hf"/"relight" on fringes and test captures.
    c.loss.relit_sequences = ("psp_hf", "relight")

    c.optim = ml_collections.ConfigDict(dict(name="adam", lr=2e-3 if smoke else 1e-3, clip_norm=0.0))

    c.train = ml_collections.ConfigDict()
    c.train.seed = 0
    c.train.steps = 60 if smoke else 2000
    c.train.epochs = 0  # > 0: train this many epochs of the tile dataset instead of `steps`
    c.train.log_every = 10 if smoke else 50
    c.train.eval_every = 30 if smoke else 500
    c.train.ckpt_every = 30 if smoke else 500

    # relight_train: relight the training views too (the report's tables show the validation and
    # test views; the training views' footprint metrics are computed either way)
    c.eval = ml_collections.ConfigDict(dict(max_samples=256 if smoke else 4096, relight_train=False))

    c.relight = ml_collections.ConfigDict(
        dict(
            band_rows=16 if smoke else 32,
            batch=256 if smoke else 1024,
            # The captures the energy gains and the shape refinement fit: the white and every PSP
            # frame (smoke: the six HF ones, the same code at an eighth of the cost).
            light_frames="hf" if smoke else "psp",
            gain_residual="object",
            refine_shapes=True,
            # Those captures demosaiced again by constant hue, as the targets' (DEFAULT_FIT above).
            light_demosaic="constant_hue",
            # The Tikhonov weights of the energy gains and of the shape refinement, relative to
            # their normal equations' diagonals (sssjax.relight).
            gain_damping=0.01,
            refine_damping=0.03,
        )
    )
    return c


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
