"""Footprint losses and the weighted sum of loss terms.

Paper, Method "Learning Footprint Prediction": the Attention U-Net was trained with MSE,
then MSLE, and finally with an inverse-Gaussian weighted MSE that gives the many dark
pixels of a footprint a larger weight than its few bright ones. All three are here, pure
``jnp`` and selectable by name (``footprint_loss(..., name=config.loss.name)``).

Training sums named terms (``footprint``, ``relit``, ...) with weights from the config
(``config.loss.weights``); :func:`combine` does that and returns every term as a metric.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Mapping
from types import MappingProxyType

import jax
import jax.numpy as jnp

Array = jax.Array


def _check_same_shape(pred: Array, target: Array) -> None:
    if jnp.shape(pred) != jnp.shape(target):
        raise ValueError(f"pred and target must have the same shape, got {jnp.shape(pred)} and {jnp.shape(target)}")


def _check_positive(value: float, name: str) -> None:
    # Only concrete numbers can be checked; traced hyper-parameters pass through.
    if isinstance(value, numbers.Real) and not value > 0:
        raise ValueError(f"{name} must be > 0, got {value}")


def mse(pred: Array, target: Array) -> Array:
    """Mean squared error, paper eq. "MSE": ``mean((y - y_hat)^2)``.

    Args:
      pred: predicted footprints ``y_hat``, any shape, e.g. ``(B, K, K, 3)``.
      target: target footprints ``y``, same shape.

    Returns:
      scalar mean over all elements.
    """
    _check_same_shape(pred, target)
    return jnp.mean(jnp.square(pred - target))


def msle(pred: Array, target: Array, *, eps: float = 1.0) -> Array:
    """Mean squared logarithmic error in the finite form.

    The paper's eq. "MSLE" is ``mean((log y - log y_hat)^2)``, infinite where a target or a
    prediction is zero (most of a footprint). This computes

        ``mean((log(max(y, 0) + eps) - log(max(y_hat, 0) + eps))^2)``
        ``= mean((log1p(max(y, 0) / eps) - log1p(max(y_hat, 0) / eps))^2)``

    which with the default ``eps = 1`` is ``mean((log1p(max(y, 0)) - log1p(max(y_hat, 0)))^2)``,
    the Keras ``mean_squared_logarithmic_error`` convention (``log(1 + x)`` after clamping
    negatives to zero; torchmetrics' ``MeanSquaredLogError`` is the same without the clamp).
    A smaller ``eps`` approaches the paper's pure-log form. The ``log1p(x / eps)`` form cancels
    ``log eps`` exactly and stays accurate for tiny ``x``.

    Gradients are finite everywhere, at zero predictions and zero targets included:
    ``d/dy_hat = -2 (...) / (n (max(y_hat, 0) + eps))`` with ``eps > 0``, halved at
    ``y_hat = 0`` (``jnp.maximum`` splits a tie) and zero for negative predictions (use a
    non-negative output activation).

    Args:
      pred: predicted footprints, any shape.
      target: target footprints, same shape.
      eps: offset inside the logarithm, > 0.

    Returns:
      scalar mean over all elements.
    """
    _check_same_shape(pred, target)
    _check_positive(eps, "eps")
    log_t = jnp.log1p(jnp.maximum(target, 0.0) / eps)
    log_p = jnp.log1p(jnp.maximum(pred, 0.0) / eps)
    return jnp.mean(jnp.square(log_t - log_p))


def inverse_gaussian_weights(target: Array, *, sigma: float = 0.1, eps: float = 1e-8, w_max: float = 100.0) -> Array:
    """Per-element weights of the inverse-Gaussian weighted MSE (paper, "Learning Footprint
    Prediction"): ``P' = P + eps``, ``W = w_max exp(-P'^2 / (2 sigma^2))``,
    ``W = clamp(W, 1, w_max)``; dark target pixels get weights near ``w_max``, bright ones 1.

    Args:
      target: target footprints ``P``, any shape.
      sigma: decay of the weight with the target value, > 0 (paper: 0.1).
      eps: the paper's numerical shift (1e-8).
      w_max: maximum weight, >= 1 (paper: 100).

    Returns:
      weights, same shape as ``target``, in ``[1, w_max]``; not differentiated.
    """
    _check_positive(sigma, "sigma")
    if isinstance(w_max, numbers.Real) and not w_max >= 1.0:
        raise ValueError(f"w_max must be >= 1 (weights are clamped to [1, w_max]), got {w_max}")
    p = target + eps
    w = w_max * jnp.exp(-jnp.square(p) / (2.0 * sigma**2))
    return jax.lax.stop_gradient(jnp.clip(w, 1.0, w_max))


def inverse_gaussian_weighted_mse(
    pred: Array,
    target: Array,
    *,
    sigma: float = 0.1,
    eps: float = 1e-8,
    w_max: float = 100.0,
) -> Array:
    """Inverse-Gaussian weighted MSE, the paper's training loss ("inv wtd Gauss MSE"):
    ``mean((W * y - W * y_hat)^2)`` with ``W = inverse_gaussian_weights(y)``.

    ``W`` is computed from the target only and is not differentiated (``stop_gradient``).

    Args:
      pred: predicted footprints ``y_hat``, any shape, e.g. ``(B, K, K, 3)``.
      target: target footprints ``y = P``, same shape.
      sigma: weight decay, > 0 (paper: 0.1).
      eps: numerical shift added to the target (paper: 1e-8).
      w_max: maximum weight, >= 1 (paper: 100).

    Returns:
      scalar mean over all elements.
    """
    _check_same_shape(pred, target)
    w = inverse_gaussian_weights(target, sigma=sigma, eps=eps, w_max=w_max)
    return jnp.mean(jnp.square(w * target - w * pred))


LOSSES: Mapping[str, Callable[..., Array]] = MappingProxyType(
    {"mse": mse, "msle": msle, "weighted_mse": inverse_gaussian_weighted_mse}
)


def footprint_loss(pred: Array, target: Array, *, name: str, **kwargs: float) -> Array:
    """The footprint loss selected by name from :data:`LOSSES` (config ``loss.name``).

    Args:
      pred: predicted footprints ``(B, K, K, 3)`` (any shape).
      target: target footprints, same shape.
      name: ``"mse"``, ``"msle"`` or ``"weighted_mse"``.
      **kwargs: keyword arguments of that loss (``sigma``, ``eps``, ``w_max``).

    Returns:
      scalar loss.
    """
    if name not in LOSSES:
        raise ValueError(f"name must be one of {sorted(LOSSES)}, got {name!r}")
    return LOSSES[name](pred, target, **kwargs)


def combine(terms: Mapping[str, Array], weights: Mapping[str, float]) -> tuple[Array, dict[str, Array]]:
    """Weighted sum of named scalar loss terms (multinerf ``train_utils`` style).

    ``total = sum_{k: weights[k] > 0} weights[k] * terms[k]``. The training loop computes a
    term only when its weight is > 0, so a term with weight 0 may be absent; a term with a
    positive weight must be present, and every present term must have a weight (0 logs it
    without training on it), so a misspelt name is an error rather than a silent no-op.

    Args:
      terms: name -> scalar loss term.
      weights: name -> non-negative Python float.

    Returns:
      ``(total, metrics)`` with ``metrics = {"loss": total, "loss/<name>": term, ...}`` for
      every present term.
    """
    for name, weight in weights.items():
        if not isinstance(weight, numbers.Real) or weight < 0:
            raise ValueError(f"weights[{name!r}] must be a non-negative number, got {weight!r}")
        if weight > 0 and name not in terms:
            raise ValueError(f"weights[{name!r}] = {weight} but terms has no {name!r} term (terms: {sorted(terms)})")
    for name, term in terms.items():
        if name not in weights:
            raise ValueError(f"terms[{name!r}] has no weight (weights: {sorted(weights)}); give it 0.0 to log it only")
        if jnp.ndim(term) != 0:
            raise ValueError(f"terms[{name!r}] must be a scalar, got shape {jnp.shape(term)}")
    total = jnp.zeros((), jnp.float32)
    for name, weight in weights.items():
        if weight > 0:
            total = total + weight * terms[name]
    metrics = {"loss": total, **{f"loss/{name}": jnp.asarray(t) for name, t in terms.items()}}
    return total, metrics
