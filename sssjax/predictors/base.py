"""The interface both predictor kinds implement (:mod:`sssjax.predictors`), and what they share."""

from __future__ import annotations

from typing import Any, Callable, ClassVar, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sssjax import relit_loss, train as tr
from sssjax.models import dense as dense_lib

# ``fn(x_in (B, K, K, Cin), e_in (B, C), centres (B, 2)) -> (B, K, K, C)``: footprints at pixels
# (the interface of :func:`sssjax.inference.relight_streamed`).
PixelFn = Callable[[np.ndarray, np.ndarray, np.ndarray], Any]


class Training(NamedTuple):
    """What the trainer (:func:`sssjax.jobs.train.train_and_evaluate`) needs of a predictor.

    Fields:
      batch_size: examples per step (tiles, or a dense model's crops).
      samples: the supervised training samples (tiles, or pixels).
      start: ``state -> state``, the initial params adjusted to the data (or unchanged).
      footprint_term: ``(params, batch) -> scalar`` replacing the configured footprint loss on
        tiles (:func:`sssjax.train.make_train_step`), or None.
      batch_source: ``(start_step, sharding) -> batch_at(step)``, batches as a pure function of
        the seed and step (a resumed run sees the same data).
      evaluator: ``(eval_splits {name: indices}, eval_step, sharding, max_samples) ->
        evaluate(params) -> {split: footprint metrics}``.
    """

    batch_size: int
    samples: int
    start: Callable[[Any], Any]
    footprint_term: Callable | None
    batch_source: Callable[[int, Any], Callable[[int], dict]]
    evaluator: Callable[..., Callable[[Any], dict]]


def model_inputs(view: Mapping[str, Any], scale: float) -> dict[str, np.ndarray]:
    """What a model predicts a view's footprints from, in target units (``scale``: the dataset's
    ``target_scale``): the HF input image, the measured light and the mask of pixels to predict."""
    return {"inputs": view["inputs"], "energy": view["light"] * scale, "mask": view["mask"]}


def coefficient_predictor(coeffs: jax.Array, basis: jax.Array) -> PixelFn:
    """The footprints of a coefficient map ``(H, W, R', C)`` in ``basis (R', K, K, C)`` at
    ``centres`` (:data:`PixelFn`; rows with ``centres = -1``, the padding, get zero footprints;
    the inputs are not used)."""

    @jax.jit
    def at(centres):
        ok = centres[:, 0] >= 0
        fp = dense_lib.footprints_at(coeffs, jnp.where(ok[:, None], centres, 0), basis)
        return fp * ok[:, None, None, None]

    return lambda x_in, e_in, centres: at(jnp.asarray(centres, jnp.int32))


class Predictor:
    """A run's network and what turns its outputs into footprints (:mod:`sssjax.predictors`).

    Attributes: ``model`` (the Flax module), ``parameterisation`` (:mod:`sssjax.models.parameterisation`,
    or the dense ``"dense"`` / ``"dense_energy"``), ``basis`` ``(R', K, K, C)`` float32 or None,
    ``predict`` (:func:`sssjax.train.make_predict`'s tile interface, also ``self.__call__``).
    """

    kind: ClassVar[str] = ""
    needs_basis: ClassVar[bool] = False  # a run of this kind cannot be restored without RUN/basis.npy

    @staticmethod
    def dataset_basis(ds) -> np.ndarray | None:
        """The basis a run of this kind trains in, from the footprint dataset ``ds``
        (:class:`sssjax.io.dataset.FootprintDataset`)."""
        raise NotImplementedError

    def __init__(self, config: ml_collections.ConfigDict, basis: np.ndarray | None):
        self.basis = None if basis is None else np.asarray(basis, np.float32)
        size = None if self.basis is None else len(self.basis)
        self.model, self.parameterisation = tr.build_model(config.model, basis_size=size)
        self.predict = tr.make_predict(
            self.model, self.parameterisation, max_log2=float(config.model.max_log2), basis=self.basis
        )

    def __call__(self, params, inputs: jax.Array, energy: jax.Array) -> jax.Array:
        """Footprints ``(B, K, K, C)`` in target units of tiles ``inputs (B, K, K, Cin)`` with
        measured light ``energy (B, C)``."""
        return self.predict(params, inputs, energy)

    def coefficients(self, params, view: Mapping[str, Any], *, scale: float, batch: int) -> jax.Array | None:
        """The view's coefficient map ``(H, W, R', C)`` in :attr:`basis` (target units), or None
        where the predictor has no basis."""
        raise NotImplementedError

    def pixel_fn(
        self, params, view: Mapping[str, Any], *, scale: float, coefficients: jax.Array | None = None
    ) -> PixelFn:
        """The predictor's own footprints of one view at given pixels (``coefficients``: the
        view's map if already computed)."""
        raise NotImplementedError

    def relit_renderer(self, halo: int) -> relit_loss.DenseRelit | None:
        """How the relit-image loss renders a crop (:func:`sssjax.relit_loss.make_relit_term`'s
        ``dense``): None renders the predictor's per-pixel tiles."""
        return None

    def training(self, config: ml_collections.ConfigDict, ds, labels: np.ndarray, split_cfg, train_idx) -> Training:
        """The training data, start and footprint loss on the dataset ``ds`` whose samples carry
        split ``labels`` (:meth:`sssjax.io.dataset.FootprintDataset.split`)."""
        raise NotImplementedError
