"""The paper's setup on the virtual rig: train on soap, orange and leaf views; test on a held-out
view and the unseen soap2.

    sssjax demo --config experiments/paper.py            # the full job, < 15 min on 2 CPU cores
    sssjax demo --config experiments/paper.py:smoke      # seconds

At full scale the paper trains 150 epochs on ~29k tiles (Adam, lr 1e-4); on 2 CPU cores the
default here is a fixed step budget at lr 1e-3 (see the closing notes for reached numbers).
Pass ``epochs=150`` for the paper's schedule (hours on a CPU).

Training targets are the dot-consistent footprints (``data.targets = "consistent"``, docs/fidelity.md).
Expected (default size, 2 CPU cores, about 8 minutes): relit PSNR against the noiseless capture
on the unseen soap2 of about 30-33 dB for the U-Net and 32-38 dB with energies refined from the
view's white/HF captures (``unet_refined``), beside a pipeline ceiling of 34-42 dB; the targets
themselves 35-38 dB (README, "Quick start").
"""

import common
from sssjax.config import parse_arg


def get_config(arg=None):
    a = parse_arg(arg)
    c = common.get_base_config(smoke=bool(a.get("smoke", False)))
    c.loss.name = a.get("loss", "mse")
    if "steps" in a:
        c.train.steps = int(a["steps"])
    if "epochs" in a:
        c.train.epochs = int(a["epochs"])
    return c
