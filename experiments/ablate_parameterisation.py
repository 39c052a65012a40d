"""Footprint parameterisation ablation: raw (the paper's) vs energy_shape (measured energy x a
predicted unit-sum shape) vs energy_correction (measured energy x a bounded predicted
correction x shape), each with the footprint loss only and with footprint + relit-image loss;
same data and budget, evaluated on the held-out view and the unseen object by pattern kind.

    python experiments/ablate_parameterisation.py [size=smoke|default] [steps=N] [only=norelit|relit]
        [data_from=runs/demo]   # reuse the demo's sessions and dataset

Writes runs/ablate_parameterisation/table.md.
"""

import sys

import common
from sssjax.config import parse_arg

PARAMS = ("raw", "energy_shape", "energy_correction")
SWEEP = [f"param={p}" for p in PARAMS] + [f"param={p},relit=0.5" for p in PARAMS]


def get_config(arg=None):
    a = parse_arg(arg)
    c = common.use_tile_model(common.get_base_config(smoke=bool(a.get("smoke", False))))
    c.model.parameterisation = a.get("param", "raw")
    c.loss.weights.relit = float(a.get("relit", 0.0))
    if "steps" in a:
        c.train.steps = int(a["steps"])
    return c


def relit_terms(config, meta):
    """The relit-image loss on the training views (sssjax.relit_loss), when its weight is > 0."""
    if config.loss.weights.relit <= 0:
        return None
    from sssjax import relit_loss
    from sssjax.io.session import RawPipeline, Session
    from sssjax.jobs import relit_views

    pipeline = RawPipeline.from_meta(meta, f"{config.data.dataset}/dataset.json")
    views = [
        relit_views.load_relit_view(Session(v["session"], pipeline=pipeline), target_scale=meta["target_scale"])
        for v in meta["views"]
        if v["name"] in config.sim.train_views
    ]
    return {"relit": relit_loss.make_relit_term(views, k=meta["k"])}


if __name__ == "__main__":
    opts = parse_arg(",".join(sys.argv[1:]))
    only = opts.get("only")
    sweep = [a for a in SWEEP if only is None or (("relit=" in a) == (only == "relit"))]
    common.run_sweep(
        __file__,
        sweep,
        name="ablate_parameterisation" + (f"_{only}" if only else ""),
        size=opts.get("size", "default"),
        steps=opts.get("steps"),
        data_from=opts.get("data_from"),
        extra_terms_fn=relit_terms,
    )
