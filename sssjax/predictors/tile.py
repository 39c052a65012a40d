"""The paper's tile predictor: a K x K tile of the HF input image to that pixel's footprint (paper,
Method, "Learning Footprint Prediction"; ``config.model.name`` ``"attention_unet"`` or ``"unet"``).

Trained on the dataset's tiles (:meth:`sssjax.io.dataset.FootprintDataset.batches`) with the
configured footprint loss. Where the dataset has a footprint basis (consistent targets), the
run stores it and each pixel's predicted footprint is projected onto it, so the view is relit by
the same FFT operator as a dense model's (:func:`sssjax.inference.tile_coefficient_map`); without
one its footprints are streamed (:func:`sssjax.inference.relight_streamed`).
"""

from __future__ import annotations

from typing import Any, Iterator, Mapping

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sssjax import train as tr
from sssjax.predictors import base
from sssjax.inference import make_model_predict, tile_coefficient_map


def train_batches(ds, idx: np.ndarray, bs: int, seed: int, start_step: int) -> Iterator:
    """Tile batches of the training indices ``idx``, in the order of ``(seed, epoch)`` from
    ``start_step`` on."""
    spe = len(idx) // bs
    if spe == 0:
        raise ValueError(f"the training split has {len(idx)} samples, fewer than one batch of {bs}")
    step = start_step
    while True:
        epoch, skip = divmod(step, spe)
        it = ds.batches(idx, bs, seed=seed, epoch=epoch, names=tr.BATCH_KEYS)
        for i, b in enumerate(it):
            if i < skip:
                continue
            yield b
            step += 1


def evaluate_split(
    eval_step, params, ds, indices: np.ndarray, *, batch_size: int, sharding, max_samples: int = 0
) -> dict[str, float]:
    """Mean footprint metrics of the tiles at (a deterministic subset of) ``indices``."""
    idx = tr._eval_indices(indices, max_samples)
    n_dev = sharding.mesh.size if sharding is not None else 1
    bs = max(n_dev, (batch_size // n_dev) * n_dev)
    sums: dict[str, list[float]] = {}
    for s in range(0, len(idx) - len(idx) % bs, bs):
        batch = tr.prepare_batch(ds.take(idx[s : s + bs], tr.BATCH_KEYS), ds.meta["target_scale"], sharding)
        tr._add_finite(sums, jax.device_get(eval_step(params, batch)))
    return tr._means(sums)


class Predictor(base.Predictor):
    kind = "tile"

    @staticmethod
    def dataset_basis(ds) -> np.ndarray | None:
        """The dataset's basis where it has one (consistent targets), else None (streamed)."""
        return ds.basis() if ds.has_basis() else None

    def coefficients(self, params, view: Mapping[str, Any], *, scale: float, batch: int) -> jax.Array | None:
        """Every masked pixel's predicted footprint projected onto the basis, on the device."""
        if self.basis is None:
            return None
        b = jnp.asarray(self.basis)
        k = int(b.shape[1])
        return tile_coefficient_map(self.predict, params, b, **base.model_inputs(view, scale), k=k, batch=batch)

    def pixel_fn(self, params, view, *, scale: float, coefficients=None) -> base.PixelFn:
        """The model on each pixel's own tile (its footprint metrics score the K x K outputs, not
        their projection onto the basis)."""
        return make_model_predict(self.predict, params)

    def training(self, config: ml_collections.ConfigDict, ds, labels, split_cfg, train_idx) -> base.Training:
        bs = int(config.data.batch_size)
        scale = float(ds.meta["target_scale"])
        seed = int(config.train.seed)

        def batch_source(start_step: int, sharding):
            batches = train_batches(ds, train_idx, bs, seed, start_step)
            return lambda step: tr.prepare_batch(next(batches), scale, sharding)

        def evaluator(eval_splits, eval_step, sharding, max_samples: int):
            def evaluate(params) -> dict[str, Any]:
                return {
                    name: evaluate_split(
                        eval_step, params, ds, idx, batch_size=bs, sharding=sharding, max_samples=max_samples
                    )
                    for name, idx in eval_splits.items()
                }

            return evaluate

        return base.Training(
            batch_size=bs,
            samples=int(len(train_idx)),
            start=lambda state: state,
            footprint_term=None,
            batch_source=batch_source,
            evaluator=evaluator,
        )
