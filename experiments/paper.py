"""The paper's setup on the virtual rig: train on soap, orange and leaf views; test on a held-out
view and the unseen soap2.

    sssjax demo --config experiments/paper.py            # the full job, 10-27 min on 2 CPU cores (README)
    sssjax demo --config experiments/paper.py:smoke      # seconds

At full scale the paper trains 150 epochs on ~29k tiles (Adam, lr 1e-4); on 2 CPU cores the
default here is a fixed step budget at lr 1e-3 (see the closing notes for reached numbers).
Pass ``epochs=150`` for the paper's schedule (hours on a CPU), ``transport=reciprocal`` for a
virtual rig whose light transport is reciprocal (``SimConfig.reciprocal``; docs/fidelity.md, "A
local refinement"), ``rim=cut`` for its subsurface light cut at the silhouette.

Training targets are the dot-consistent footprints (``data.targets = "consistent"``, docs/fidelity.md).
The model is the dense predictor (the Attention U-Net over whole views to per-pixel basis
coefficients, ``sssjax.models.dense``); ``model=tile`` trains the paper's tile U-Net instead
(docs/fidelity.md, "Dense predictor vs the paper's tile U-Net"); ``fit=full`` fits the targets to
every capture (``common.FULL_FIT``: all PSP frames, the measured Bayer samples, a channel
coupling prior; 1.75x the fit time), and the energy gains at inference fit every PSP capture too
(``relight.light_frames``; docs/fidelity.md). README, "Quick start", has the
numbers this config reaches.
"""

import common
from sssjax.config import parse_arg


def get_config(arg=None):
    a = parse_arg(arg)
    c = common.get_base_config(smoke=bool(a.get("smoke", False)))
    if a.get("model", "dense") == "tile":  # the paper's tile Attention U-Net instead of the dense predictor
        common.use_tile_model(c)
    elif a.get("model", "dense") != "dense":
        raise ValueError(f"paper.py: model={a.get('model')!r}, expected 'dense' (default) or 'tile'")
    if a.get("fit", "default") == "full":  # every capture in the target fit (docs/fidelity.md)
        c.data.target_fit.update(common.FULL_FIT)
        c.relight.light_frames = "psp"
    elif a.get("fit", "default") != "default":
        raise ValueError(f"paper.py: fit={a.get('fit')!r}, expected 'default' or 'full'")
    if "transport" in a:  # the virtual rig's light transport (hw.simulate.TRANSPORTS; docs/fidelity.md)
        c.sim.transport = str(a["transport"])
    if a.get("rim", "soft") not in ("soft", "cut"):
        raise ValueError(f"paper.py: rim={a.get('rim')!r}, expected 'soft' (default) or 'cut' (SimConfig.silhouette)")
    c.sim.silhouette = a.get("rim", "soft") == "cut"
    c.loss.name = a.get("loss", "mse")
    if "steps" in a:
        c.train.steps = int(a["steps"])
    if "epochs" in a:
        c.train.epochs = int(a["epochs"])
    return c
