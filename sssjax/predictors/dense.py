"""The dense predictor: the U-Net over whole views to per-pixel coefficients in the dataset's
footprint basis (:mod:`sssjax.models.dense`; ``config.model.name = "dense_attention_unet"``).

Trained on crops of the training views' coefficient maps (:class:`sssjax.io.dataset.DenseData`,
:func:`sssjax.models.dense.dense_loss`), its head started at the training pixels' mean
coefficients; a view is predicted in one banded pass (``config.relight.dense_band_rows`` rows a
band, :func:`sssjax.models.dense.apply_dense_banded`) and relit by FFT convolutions.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sssjax import metrics, relit_loss, tiles, train as tr
from sssjax.models import dense as dense_lib
from sssjax.predictors import base

DENSE_ENERGY = tr.DENSE_ENERGY


def evaluate_dense(
    view_map: Callable[[int], jax.Array],
    ds,
    indices: np.ndarray,
    *,
    basis: np.ndarray,
    max_samples: int = 0,
) -> dict[str, float]:
    """Mean footprint metrics of a dense model over (a deterministic subset of) ``indices``, read
    at the samples' pixels of their views' coefficient maps ``view_map(view_id) -> (H, W, R', C)``
    (each predicted in one pass)."""
    idx = tr._eval_indices(indices, max_samples)
    if not len(idx):
        return {}
    d = ds.take(idx, ("targets", "coords", "view_id"))
    sums: dict[str, list[float]] = {}
    # Chunks of one size (the sample cap's bucket, at most 4096), the last one padded: one compile.
    size = min(tiles.bucket_count(int(max_samples) or len(idx)), 4096)
    for vi in np.unique(d["view_id"]):
        sel = d["view_id"] == vi
        view_coords, view_targets = d["coords"][sel], d["targets"][sel]
        for s in range(0, len(view_coords), size):
            coords, targets = view_coords[s : s + size], view_targets[s : s + size]
            n = len(coords)
            rows = ((0, size - n),)
            coords = np.pad(coords.astype(np.int32), rows + ((0, 0),))
            targets = np.pad(targets.astype(np.float32), rows + ((0, 0),) * 3)
            per_tile = jax.device_get(_sampled_metrics(view_map(int(vi)), coords, targets, jnp.asarray(basis)))
            tr._add_finite(sums, {key: v[:n] for key, v in per_tile.items()})
    return tr._means(sums)


@jax.jit
def _sampled_metrics(coeff_map: jax.Array, coords: jax.Array, targets: jax.Array, basis: jax.Array) -> dict:
    """:func:`sssjax.metrics.footprint_metrics` of the footprints of ``coeff_map (H, W, R', C)``
    at ``coords (N, 2)`` against ``targets (N, K, K, C)``."""
    return metrics.footprint_metrics(dense_lib.footprints_at(coeff_map, coords, basis), targets)


@functools.partial(jax.jit, static_argnums=0, static_argnames=("basis_size", "band_rows"))
def _banded(model, params, image, *, basis_size: int, band_rows: int, light):
    # One compile per model and shape, shared by every view and call (the module is static).
    return dense_lib.apply_dense_banded(model, params, image, basis_size=basis_size, band_rows=band_rows, light=light)


class Predictor(base.Predictor):
    kind = "dense"
    needs_basis = True

    @staticmethod
    def dataset_basis(ds) -> np.ndarray:
        """The dataset's basis. Its coefficient maps are checked first
        (:meth:`sssjax.io.dataset.FootprintDataset.dense`: a crop-target dataset has neither, and
        that error names the tile model that trains on one)."""
        ds.dense()
        return ds.basis()

    def __init__(self, config: ml_collections.ConfigDict, basis: np.ndarray):
        if basis is None:
            raise ValueError(f"model.name={config.model.name!r} predicts basis coefficients: it needs a basis")
        super().__init__(config, basis)
        self.relative = self.parameterisation == DENSE_ENERGY
        self.band_rows = int(config.relight.dense_band_rows)

    def coefficients(self, params, view: Mapping[str, Any], *, scale: float, batch: int = 0) -> jax.Array:
        """One banded pass of the model over ``view["inputs"]`` (``batch`` is not used)."""
        image = jnp.asarray(view["inputs"], jnp.float32)
        light = jnp.asarray(view["light"] * scale, jnp.float32) if self.relative else None
        return _banded(self.model, params, image, basis_size=len(self.basis), band_rows=self.band_rows, light=light)

    def pixel_fn(self, params, view, *, scale: float, coefficients=None) -> base.PixelFn:
        """The view's coefficient map (predicted once) read at each pixel."""
        coeffs = self.coefficients(params, view, scale=scale) if coefficients is None else coefficients
        return base.coefficient_predictor(coeffs, jnp.asarray(self.basis))

    def relit_renderer(self, halo: int) -> relit_loss.DenseRelit:
        """The crop's region predicted in one pass with ``halo`` pixels of context and relit by
        FFT convolutions in the basis, as ``sssjax relight`` renders a view."""
        if halo < 0:
            raise ValueError(f"loss.relit.halo={halo}: expected pixels of context >= 0")
        return relit_loss.DenseRelit(self.model, jnp.asarray(self.basis), relative=self.relative, halo=int(halo))

    def training(self, config: ml_collections.ConfigDict, ds, labels, split_cfg, train_idx) -> base.Training:
        """Crops of ``config.data.dense.crop`` pixels, ``config.data.dense.batch`` a step; the
        evaluation reads each view's one-pass map at the samples' pixels."""
        dc = config.data.dense
        seed = int(config.train.seed)
        data = ds.dense_data(labels, split_cfg, crop=int(dc.crop), margin=int(dc.margin), seed=seed)
        bs = int(dc.batch)
        r, tile_values = len(self.basis), ds.k * ds.k * int(ds.meta["channels"])
        model, relative = self.model, self.relative

        def footprint_term(params, batch):
            light = batch["light"] if relative else None
            pred = dense_lib.apply_dense(model, params, batch["inputs"], basis_size=r, light=light)
            return dense_lib.dense_loss(pred, batch["coeffs"], batch["weight"], tile_values=tile_values)

        apply_view = jax.jit(
            lambda p, x, light: dense_lib.apply_dense(model, p, x, basis_size=r, light=light if relative else None)
        )

        def start(state):
            # The head's bias at the training pixels' mean coefficients, its kernel zero (a random
            # head adds O(1) noise to coefficients of order 0.01-0.1).
            params = dict(state.params)
            mean = data.mean_coeffs(relative=relative)
            params["head"] = dict(
                params["head"],
                bias=jnp.asarray(mean.reshape(-1), jnp.float32),
                kernel=jnp.zeros_like(params["head"]["kernel"]),
            )
            return state.replace(params=params)

        def evaluator(eval_splits, eval_step, sharding, max_samples: int):
            def evaluate(params) -> dict[str, Any]:
                maps: dict[int, jax.Array] = {}  # each view predicted once per evaluation, for every split

                def view_map(vi: int) -> jax.Array:
                    if vi not in maps:
                        x, e = data.inputs[vi : vi + 1], data.light[vi : vi + 1]
                        maps[vi] = apply_view(params, jnp.asarray(x), jnp.asarray(e))[0]
                    return maps[vi]

                return {
                    name: evaluate_dense(view_map, ds, idx, basis=self.basis, max_samples=max_samples)
                    for name, idx in eval_splits.items()
                }

            return evaluate

        return base.Training(
            batch_size=bs,
            samples=int(len(data.pixels)),
            start=start,
            footprint_term=footprint_term,
            batch_source=lambda start_step, sharding: lambda step: jax.device_put(data.batch(step, bs), sharding),
            evaluator=evaluator,
        )
