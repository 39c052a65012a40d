"""Footprint predictors: the paper's tile model and the dense model behind one interface
(docs/design.md, "Predictors").

A predictor is a run's network together with what turns its outputs into a view's footprints,
its training data and its footprint loss. Two kinds exist, each a module with a ``Predictor``
class, loaded by name as big_vision loads its models (``sssjax.predictors.<kind>``):

- ``tile`` (:mod:`sssjax.predictors.tile`): the paper's Attention U-Net on K x K tiles of the HF
  input image, one footprint per tile (paper, Method, "Learning Footprint Prediction");
- ``dense`` (:mod:`sssjax.predictors.dense`): the same net over whole views, per-pixel
  coefficients in the dataset's footprint basis (:mod:`sssjax.models.dense`).

The kind follows from the model's name (``config.model.name``; the models of
:data:`sssjax.models.DENSE_MODELS` predict coefficients). Everything downstream (relighting,
refinement, evaluation, the relit-image loss, adaptation) sees the interface of
:class:`sssjax.predictors.base.Predictor`:

- ``predictor(params, inputs (B, K, K, Cin), energy (B, C)) -> (B, K, K, C)`` footprints in target
  units (what the train and eval steps call);
- ``coefficients(params, view, scale=, batch=) -> (H, W, R', C)`` the view's coefficient map in the
  predictor's basis, relit by FFT convolutions (:mod:`sssjax.lowrank`), or None for a tile model
  without a basis (its footprints are streamed, :func:`sssjax.inference.relight_streamed`);
- ``pixel_fn(params, view, scale=)`` the footprints at given pixels;
- ``relit_renderer(halo)`` and ``training(...)``, what the trainer needs.

Numerics: no file is read here (a dataset is passed in; a run folder's predictor is restored by
:func:`sssjax.io.run.restore_run`).
"""

from __future__ import annotations

import importlib
from typing import Any, Mapping

import ml_collections
import numpy as np

from sssjax.models import DENSE_MODELS
from sssjax.predictors.base import Predictor, Training

KINDS = ("tile", "dense")


def kind_of(model_cfg: Mapping[str, Any]) -> str:
    """``"dense"`` where ``model_cfg["name"]`` predicts basis coefficients, else ``"tile"``."""
    return "dense" if model_cfg["name"] in DENSE_MODELS else "tile"


def predictor_class(model_cfg: Mapping[str, Any]) -> type[Predictor]:
    """The ``Predictor`` class of ``model_cfg``'s kind (module ``sssjax.predictors.<kind>``)."""
    return importlib.import_module(f"sssjax.predictors.{kind_of(model_cfg)}").Predictor


def get_predictor(config: ml_collections.ConfigDict, basis: np.ndarray | None) -> Predictor:
    """The predictor of ``config.model`` with ``basis (R', K, K, C)`` (a dense model's coefficient
    basis; a tile model's footprints are relit through it, None: streamed). A run folder's
    predictor is :func:`sssjax.io.run.restore_run`'s."""
    return predictor_class(config.model)(config, basis)


def for_dataset(config: ml_collections.ConfigDict, ds) -> Predictor:
    """The predictor a run trains on the footprint dataset ``ds``
    (:class:`sssjax.io.dataset.FootprintDataset`), in its basis where it has one."""
    cls = predictor_class(config.model)
    return cls(config, cls.dataset_basis(ds))


__all__ = ["KINDS", "Predictor", "Training", "for_dataset", "get_predictor", "kind_of", "predictor_class"]
