"""Footprint losses against NumPy (float64) transcriptions of the paper's formulas."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sssjax import losses


def _data(seed: int = 0, shape: tuple[int, ...] = (2, 8, 8, 3)) -> tuple[np.ndarray, np.ndarray]:
    """Footprint-like float32 data: mostly dark, a few bright values, exact zeros included."""
    rng = np.random.default_rng(seed)
    target = (rng.exponential(0.05, shape) * (rng.random(shape) < 0.7)).astype(np.float32)
    target[0, 4, 4] = [1.5, 0.8, 0.3]
    pred = np.abs(target + rng.normal(0.0, 0.05, shape)).astype(np.float32)
    pred[0, 0, 0] = 0.0
    return pred, target


def _mse_ref(pred: np.ndarray, target: np.ndarray) -> float:
    y, yh = target.astype(np.float64), pred.astype(np.float64)
    return float(np.sum((y - yh) ** 2) / y.size)


def _msle_ref(pred: np.ndarray, target: np.ndarray, eps: float = 1.0) -> float:
    y = np.maximum(target.astype(np.float64), 0.0)
    yh = np.maximum(pred.astype(np.float64), 0.0)
    return float(np.sum((np.log(y + eps) - np.log(yh + eps)) ** 2) / y.size)


def _weights_ref(target: np.ndarray, sigma: float, eps: float, w_max: float) -> np.ndarray:
    p = target.astype(np.float64) + eps
    w = w_max * np.exp(-(p**2) / (2 * sigma**2))
    return np.clip(w, 1.0, w_max)


def _wmse_ref(pred: np.ndarray, target: np.ndarray, sigma=0.1, eps=1e-8, w_max=100.0) -> float:
    w = _weights_ref(target, sigma, eps, w_max)
    y, yh = target.astype(np.float64), pred.astype(np.float64)
    return float(np.sum((w * y - w * yh) ** 2) / y.size)


def test_mse_matches_numpy() -> None:
    """mse equals (1/n) sum (y - y_hat)^2 computed in float64 (paper eq. MSE)."""
    pred, target = _data(1)
    np.testing.assert_allclose(float(losses.mse(pred, target)), _mse_ref(pred, target), rtol=1e-5)


@pytest.mark.parametrize("eps", [1.0, 0.01])
def test_msle_matches_numpy(eps: float) -> None:
    """msle equals (1/n) sum (log(max(y,0)+eps) - log(max(y_hat,0)+eps))^2 in float64,
    negatives clamped (Keras convention at eps=1)."""
    pred, target = _data(2)
    pred = pred.copy()
    pred[1, 1, 1] = -0.3  # clamped to zero
    got = float(losses.msle(pred, target, eps=eps))
    np.testing.assert_allclose(got, _msle_ref(pred, target, eps), rtol=1e-5)


def test_msle_default_is_log1p_form() -> None:
    """The default msle is mean((log1p(y) - log1p(y_hat))^2), the brief's finite form."""
    pred, target = _data(3)
    ref = np.mean((np.log1p(target.astype(np.float64)) - np.log1p(pred.astype(np.float64))) ** 2)
    np.testing.assert_allclose(float(losses.msle(pred, target)), ref, rtol=1e-5)


def test_msle_small_eps_approaches_paper_log_form() -> None:
    """On strictly positive data, msle with eps -> 0 tends to the paper's mean (log y - log y_hat)^2."""
    rng = np.random.default_rng(4)
    target = rng.uniform(0.1, 2.0, (64,)).astype(np.float32)
    pred = rng.uniform(0.1, 2.0, (64,)).astype(np.float32)
    paper = np.mean((np.log(target.astype(np.float64)) - np.log(pred.astype(np.float64))) ** 2)
    np.testing.assert_allclose(float(losses.msle(pred, target, eps=1e-7)), paper, rtol=1e-4)


@pytest.mark.parametrize("sigma,w_max", [(0.1, 100.0), (0.3, 10.0)])
def test_weighted_mse_matches_numpy(sigma: float, w_max: float) -> None:
    """inverse_gaussian_weighted_mse equals the paper's (1/n) sum (W y - W y_hat)^2 with
    P' = P + eps, W = clamp(w_max exp(-P'^2 / (2 sigma^2)), 1, w_max), in float64."""
    pred, target = _data(5)
    got = float(losses.inverse_gaussian_weighted_mse(pred, target, sigma=sigma, w_max=w_max))
    np.testing.assert_allclose(got, _wmse_ref(pred, target, sigma, 1e-8, w_max), rtol=1e-5)


def test_weights_clamped_and_decreasing() -> None:
    """Weights lie in [1, w_max], equal w_max at a zero target, 1 for bright targets, and
    decrease with the target value."""
    target = jnp.linspace(0.0, 2.0, 201)
    w = np.asarray(losses.inverse_gaussian_weights(target, sigma=0.1, w_max=100.0))
    assert w.min() >= 1.0 and w.max() <= 100.0
    np.testing.assert_allclose(w[0], 100.0, rtol=1e-6)
    np.testing.assert_allclose(w[-50:], 1.0)
    assert np.all(np.diff(w) <= 0)
    np.testing.assert_allclose(w, _weights_ref(np.asarray(target), 0.1, 1e-8, 100.0), rtol=1e-5)


def test_weighted_mse_gradients_treat_w_as_constant() -> None:
    """W is not differentiated: d loss / d y_hat = -2 W^2 (y - y_hat) / n and
    d loss / d y = 2 W^2 (y - y_hat) / n, with W from the target."""
    pred, target = _data(6)
    gp, gt = jax.grad(losses.inverse_gaussian_weighted_mse, argnums=(0, 1))(jnp.asarray(pred), jnp.asarray(target))
    w = _weights_ref(target, 0.1, 1e-8, 100.0)
    diff = target.astype(np.float64) - pred.astype(np.float64)
    np.testing.assert_allclose(np.asarray(gp), -2 * w**2 * diff / diff.size, rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(np.asarray(gt), 2 * w**2 * diff / diff.size, rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("name", ["mse", "msle", "weighted_mse"])
def test_gradients_finite_at_zero(name: str) -> None:
    """Every loss has finite gradients (w.r.t. prediction and target) at zero predictions,
    zero targets and both zero, where the paper's log form would be infinite."""
    zeros = jnp.zeros((4, 4, 3))
    ones = jnp.full((4, 4, 3), 0.5)
    for pred, target in [(zeros, ones), (ones, zeros), (zeros, zeros)]:
        gp, gt = jax.grad(lambda p, t: losses.footprint_loss(p, t, name=name), argnums=(0, 1))(pred, target)
        assert np.all(np.isfinite(gp)) and np.all(np.isfinite(gt)), (name, pred[0, 0, 0])
    # Nonzero pull towards the target from a zero prediction.
    gp = jax.grad(lambda p: losses.footprint_loss(p, ones, name=name))(zeros)
    assert np.all(np.asarray(gp) < 0)


def test_footprint_loss_dispatch_and_jit() -> None:
    """footprint_loss(name=...) equals the named function (kwargs passed through) and
    jit == eager."""
    pred, target = _data(7)
    for name, fn in losses.LOSSES.items():
        np.testing.assert_allclose(
            float(losses.footprint_loss(pred, target, name=name)), float(fn(pred, target)), rtol=1e-6
        )
    eager = losses.footprint_loss(pred, target, name="weighted_mse", sigma=0.2)
    jitted = jax.jit(lambda p, t: losses.footprint_loss(p, t, name="weighted_mse", sigma=0.2))(pred, target)
    np.testing.assert_allclose(float(jitted), float(eager), rtol=1e-6)
    np.testing.assert_allclose(float(eager), _wmse_ref(pred, target, sigma=0.2), rtol=1e-5)


def test_combine_weights_terms() -> None:
    """combine's total is sum of weight * term over weight > 0 (a weight-0 term, even NaN,
    never enters it) and every term is reported as a metric."""
    terms = {"footprint": jnp.float32(2.0), "relit": jnp.float32(3.0), "tv": jnp.float32(np.nan)}
    total, metrics = losses.combine(terms, {"footprint": 1.0, "relit": 0.5, "tv": 0.0})
    np.testing.assert_allclose(float(total), 2.0 + 1.5)
    assert float(metrics["loss"]) == float(total)
    assert float(metrics["loss/footprint"]) == 2.0 and float(metrics["loss/relit"]) == 3.0
    assert np.isnan(float(metrics["loss/tv"]))
    # A zero weight may name a term the loop never computed.
    total, _ = losses.combine({"footprint": jnp.float32(2.0)}, {"footprint": 2.0, "relit": 0.0})
    np.testing.assert_allclose(float(total), 4.0)
    # jit-friendly with traced terms.
    f = jax.jit(lambda a, b: losses.combine({"a": a, "b": b}, {"a": 1.0, "b": 2.0})[0])
    np.testing.assert_allclose(float(f(1.0, 2.0)), 5.0)


def test_combine_errors() -> None:
    """combine names the offending term: a positive weight for a missing term, a term with
    no weight, a negative weight, a non-scalar term."""
    one = jnp.float32(1.0)
    with pytest.raises(ValueError, match="relit"):
        losses.combine({"footprint": one}, {"footprint": 1.0, "relit": 0.1})
    with pytest.raises(ValueError, match="extra"):
        losses.combine({"footprint": one, "extra": one}, {"footprint": 1.0})
    with pytest.raises(ValueError, match="footprint"):
        losses.combine({"footprint": one}, {"footprint": -1.0})
    with pytest.raises(ValueError, match="scalar"):
        losses.combine({"footprint": jnp.ones(3)}, {"footprint": 1.0})


def test_loss_argument_errors() -> None:
    """Bad arguments raise ValueError naming them: unknown loss name (listing the valid
    ones), mismatched shapes, sigma <= 0, w_max < 1, msle eps <= 0."""
    a, b = jnp.zeros((2, 3)), jnp.zeros((3, 2))
    with pytest.raises(ValueError, match="weighted_mse"):
        losses.footprint_loss(a, a, name="l1")
    for fn in losses.LOSSES.values():
        with pytest.raises(ValueError, match="same shape"):
            fn(a, b)
    with pytest.raises(ValueError, match="sigma"):
        losses.inverse_gaussian_weighted_mse(a, a, sigma=0.0)
    with pytest.raises(ValueError, match="w_max"):
        losses.inverse_gaussian_weighted_mse(a, a, w_max=0.5)
    with pytest.raises(ValueError, match="eps"):
        losses.msle(a, a, eps=0.0)
