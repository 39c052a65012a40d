"""Loss and architecture ablation (paper, "Learning Footprint Prediction"): MSE vs MSLE vs the
inverse-Gaussian weighted MSE, and the vanilla vs the attention U-Net, same data and steps.

    sssjax train --config experiments/ablate_losses.py:loss=msle --workdir runs/ablate/msle --dataset D
    python experiments/ablate_losses.py [size=smoke|default] [steps=N]   # the whole sweep + table

The sweep writes runs/ablate_losses/table.md (footprint PSNR on held-out pixels, the held-out
view and the unseen object; relit PSNR per pattern kind).
"""

import sys

import common
from sssjax.config import parse_arg

SWEEP = ["loss=mse", "loss=msle", "loss=weighted_mse", "loss=mse,model=unet"]


def get_config(arg=None):
    a = parse_arg(arg)
    c = common.get_base_config(smoke=bool(a.get("smoke", False)))
    c.loss.name = a.get("loss", "mse")
    common.use_tile_model(c, {"unet": "unet", "attention_unet": "attention_unet"}[a.get("model", "attention_unet")])
    if "steps" in a:
        c.train.steps = int(a["steps"])
    return c


if __name__ == "__main__":
    opts = parse_arg(",".join(sys.argv[1:]))
    common.run_sweep(
        __file__,
        SWEEP,
        name="ablate_losses",
        size=opts.get("size", "default"),
        steps=opts.get("steps"),
        data_from=opts.get("data_from"),
    )
