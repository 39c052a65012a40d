"""The base experiment config every experiment starts from (STYLE.md: big_vision-style).

Sections: ``sim`` (which virtual-rig sessions to acquire), ``data`` (dataset, split, batch),
``model``, ``loss``, ``optim``, ``train``, ``eval``, ``relight``. ``smoke=True`` shrinks everything
so the whole experiment runs in seconds (tests use it).
"""

import ml_collections


def get_base_config(smoke: bool = False) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.smoke = smoke

    c.sim = ml_collections.ConfigDict()
    c.sim.size = "smoke" if smoke else "default"
    c.sim.seed = 0
    c.sim.cfa = "RGGB"  # raw captures, like the paper's camera
    # Training views (with dots), test views (held out, with dots for ground truth), unseen object.
    c.sim.train_views = ["soap/front", "orange/front", "leaf/front"]
    c.sim.test_views = ["soap/back"]
    c.sim.unseen_views = ["soap2/front"]
    c.sim.relight = ["red_white", "green_white", "gradient", "stripes_4", "checker_8", "natural"]

    c.data = ml_collections.ConfigDict()
    c.data.dataset = ""        # filled by the pipeline (runs/NAME/dataset) or given by --dataset
    c.data.k = 16
    c.data.dtype = "float16"
    c.data.batch_size = 32 if smoke else 64
    c.data.split = ml_collections.ConfigDict(dict(kind="blocked", test_fraction=0.15, block=8 if smoke else 0, seed=0,
                                                  heldout_views=[], heldout_objects=[]))
    c.data.median_size = 0     # raw pipeline: median per Bayer plane (paper step i: 3); 0 = off
    c.data.demosaic = "malvar2004"

    c.model = ml_collections.ConfigDict()
    c.model.name = "attention_unet"
    c.model.features = (16, 32) if smoke else (16, 32, 64)
    c.model.norm = "group"
    c.model.output_activation = "softplus"
    c.model.conv_impl = "auto"
    c.model.parameterisation = "raw"
    c.model.max_log2 = 1.0

    c.loss = ml_collections.ConfigDict()
    c.loss.name = "mse"        # mse | msle | weighted_mse (the paper's inverse-Gaussian weighted MSE)
    c.loss.kwargs = ml_collections.ConfigDict()
    c.loss.weights = ml_collections.ConfigDict(dict(footprint=1.0, relit=0.0))

    c.optim = ml_collections.ConfigDict(dict(name="adam", lr=2e-3 if smoke else 1e-3, clip_norm=0.0))

    c.train = ml_collections.ConfigDict()
    c.train.seed = 0
    c.train.steps = 60 if smoke else 3000
    c.train.log_every = 10 if smoke else 50
    c.train.eval_every = 30 if smoke else 500
    c.train.ckpt_every = 30 if smoke else 500

    c.eval = ml_collections.ConfigDict(dict(max_samples=256 if smoke else 4096))

    c.relight = ml_collections.ConfigDict(dict(band_rows=16 if smoke else 32, batch=256 if smoke else 1024))
    return c
