"""The base experiment config every experiment starts from (docs/design.md: big_vision-style),
and the one place every knob of a run has its default.

Sections: ``sim`` (which virtual-rig sessions to acquire), ``data`` (dataset, split, batch),
``model``, ``loss``, ``optim``, ``train``, ``eval``, ``relight``. ``smoke=True`` shrinks everything
so the whole experiment runs in seconds (tests use it). Experiment files (``experiments/*.py``)
start from :func:`get_base_config` (``experiments/common.py`` re-exports it); a run folder's
stored config is completed from it (:func:`complete_config`), so a key added after a run was
trained reads its default here, not a second default in the code that reads it.
"""

from __future__ import annotations

from typing import Any, Mapping

import ml_collections

from sssjax.dotfit import TargetFitConfig
from sssjax.patterns import TEST_PATTERNS


# The target fit (sssjax.dotfit.TargetFitConfig): every field is in the config (reachable as
# --config.data.target_fit.NAME), its default the dataclass's; the base config changes only
# VIRTUAL_RIG_FIT. FULL_FIT fits every PSP frame beside the white, the dot frames' measured Bayer
# samples only, and a prior of one footprint-centre shape across channels (docs/fidelity.md,
# "soap/back: where the targets' last dB go": +0.4 dB on average over the demo's test patterns,
# 1.75x the fit time).
VIRTUAL_RIG_FIT = dict(
    # The light frames demosaiced again by constant hue: measured on the virtual rig, whose rim is
    # soft (its subsurface light spills past the silhouette onto the table), +1.5 dB on soap/back's
    # gradient; where the rim is hard (SimConfig.silhouette) -2.5 dB, so sssjax's own default, for
    # a lab's sessions, is off (docs/fidelity.md, "The light frames' demosaic").
    light_demosaic="constant_hue",
)
FULL_FIT = dict(light_frames="psp", mosaic=True, coupling=1.0, coupling_window=3)
# (The energy gains and shape refinement at inference fit every PSP capture by default: relight.light_frames.)


def get_base_config(smoke: bool = False) -> ml_collections.ConfigDict:
    """The base config; ``smoke``: everything shrunk so the whole experiment runs in seconds."""
    c = ml_collections.ConfigDict()
    c.smoke = smoke
    c.sim = _sim(smoke)
    c.data = _data(smoke)
    c.model = _model(smoke)
    c.loss = _loss(smoke)
    c.optim = _optim(smoke)
    c.train = _train(smoke)
    c.eval = _eval(smoke)
    c.relight = _relight(smoke)
    return c


def _sim(smoke: bool) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.sim = ml_collections.ConfigDict()
    c.sim.size = "smoke" if smoke else "default"
    c.sim.seed = 0
    c.sim.cfa = "RGGB"  # raw captures, like the paper's camera
    # "columns": each pixel's footprint from its own material (what the splat models); "reciprocal":
    # their symmetric part, as physical transport is (hw.simulate.TRANSPORTS, docs/fidelity.md).
    c.sim.transport = "columns"
    # The subsurface light cut at the object's silhouette (SimConfig.silhouette; off: it spills onto
    # the table, a soft rim).
    c.sim.silhouette = False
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
    return c.sim


def _data(smoke: bool) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.data = ml_collections.ConfigDict()
    c.data.dataset = ""  # filled by the pipeline (runs/NAME/dataset) or given by --dataset
    c.data.k = 16
    c.data.dtype = "float16"
    # Training targets: "consistent" (footprints whose splat reproduces every dot frame,
    # docs/fidelity.md) or "crop" (the paper's dot-frame crops x |det J|, the ablation).
    c.data.targets = "consistent"
    c.data.target_fit = ml_collections.ConfigDict(
        TargetFitConfig(**VIRTUAL_RIG_FIT, iterations=10 if smoke else 40)._asdict()
    )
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
    return c.data


def _model(smoke: bool) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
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
    return c.model


def _loss(smoke: bool) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.loss = ml_collections.ConfigDict()
    c.loss.name = "mse"  # mse | msle | weighted_mse (the paper's inverse-Gaussian weighted MSE)
    c.loss.kwargs = ml_collections.ConfigDict()
    c.loss.weights = ml_collections.ConfigDict(dict(footprint=1.0, relit=0.0))
    # Captures the relit-image term splats and compares with (sssjax.relit_loss.SEQUENCES):
    # "dots" trains on the dot frames themselves, "psp_hf"/"relight" on fringes and test captures.
    c.loss.relit_sequences = ("psp_hf", "relight")
    # The relit-image term's crops (pixels a side), random patterns per step (0: all) and, for a
    # dense model, pixels of context around a crop's region (sssjax.jobs.train.config_terms).
    c.loss.relit = ml_collections.ConfigDict(dict(crop=16, patterns_per_step=0, halo=8))
    return c.loss


def _optim(smoke: bool) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    # schedule: "constant" (lr throughout) or "cosine" (linear warm-up over warmup_steps, then a
    # cosine decay to lr * end_fraction at the run's last step; sssjax.train.learning_rate).
    c.optim = ml_collections.ConfigDict(
        dict(
            name="adam",
            lr=2e-3 if smoke else 1e-3,
            clip_norm=0.0,
            schedule="constant",
            warmup_steps=0,
            end_fraction=0.05,
        )
    )
    return c.optim


def _train(smoke: bool) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.train = ml_collections.ConfigDict()
    c.train.seed = 0
    # 500: chosen on the demo's validation view among 250-2000 steps, constant or cosine learning
    # rates, crops and widths (docs/measurements.md, "The training recipe")
    c.train.steps = 60 if smoke else 500
    c.train.epochs = 0  # > 0: train this many epochs of the tile dataset instead of `steps`
    c.train.log_every = 10 if smoke else 50
    c.train.eval_every = 30 if smoke else 500
    c.train.ckpt_every = 30 if smoke else 500
    return c.train


def _eval(smoke: bool) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    # relight_train: relight the training views too (the report's tables show the validation and
    # test views; the training views' footprint metrics are computed either way); workers: views
    # the evaluation runs at once, in threads, and the demo's simulation and target fit too (the
    # same files for any count; docs/measurements.md, "Views at once": 2 overlap one view's
    # single-threaded work with another's XLA work)
    c.eval = ml_collections.ConfigDict(dict(max_samples=256 if smoke else 4096, relight_train=False, workers=2))
    return c.eval


def _relight(smoke: bool) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.relight = ml_collections.ConfigDict(
        dict(
            band_rows=16 if smoke else 32,  # a streamed relight's rows a band (a predictor without a basis)
            batch=256 if smoke else 1024,  # tiles a call (a tile model's predictions, streamed relights)
            dense_band_rows=256,  # a dense model's rows a band of its one pass over a view
            # The captures the energy gains and the shape refinement fit: the white and every PSP
            # frame (smoke: the six HF ones, the same code at an eighth of the cost).
            light_frames="hf" if smoke else "psp",
            gain_residual="object",
            refine_shapes=True,
            # Those captures demosaiced again by constant hue, as the targets' (VIRTUAL_RIG_FIT above).
            light_demosaic="constant_hue",
            # The Tikhonov weights of the energy gains and of the shape refinement, relative to
            # their normal equations' diagonals (sssjax.inference).
            gain_damping=0.01,
            refine_damping=0.03,
            # The preconditioned CG steps of each (the energy gains, then the shapes): the fewest
            # within 0.05 dB of 15 on every validation pattern (docs/measurements.md).
            iterations=8,
            # How sssjax relight refines: "image" (the coefficients, image-wide preconditioned CG
            # over the object's box: the reference), "local" (each pixel's transport row, per pixel
            # in closed form: sssjax.gather; docs/fidelity.md "A local refinement"), or "auto":
            # "image" where the object's box has at most image_max_pixels pixels, else "local"
            # (the image-wide solver takes minutes at 512 x 512 and hours at the paper's scale on
            # 2 CPU cores). The report scores both (unet_refined, unet_local).
            refinement="auto",
            image_max_pixels=512 * 512,
            # The local form's shape damping, relative to each pixel's normal equations (chosen on
            # the demo's validation view).
            local_damping=0.1,
        )
    )
    return c.relight


def _merged(base: dict[str, Any], stored: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in stored.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out


def complete_config(stored: Mapping[str, Any]) -> ml_collections.ConfigDict:
    """A stored config (a run's ``config.json``) with every key it lacks filled from
    :func:`get_base_config` of its own ``smoke``: a run trained before a key existed reads the
    key's one default. Keys the stored config has win; sections only it has (``adapt``) stay."""
    base = get_base_config(smoke=bool(stored.get("smoke", False))).to_dict()
    return ml_collections.ConfigDict(_merged(base, stored))
