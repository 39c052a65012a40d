"""Footprint parameterisations (sssjax.models.parameterisation): raw, energy_shape, energy_correction."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sssjax.models import parameterisation as fp
from sssjax.train import build_model, make_predict

K = 16


@pytest.fixture(scope="module")
def nets():
    out = {}
    x = jax.random.uniform(jax.random.key(1), (4, K, K, 18))
    for p in fp.PARAMETERISATIONS:
        model, parameterisation = build_model({"name": "attention_unet", "features": (4, 8), "parameterisation": p})
        params = model.init(jax.random.key(0), x)["params"]
        out[p] = (model, parameterisation, params)
    return x, out


@pytest.mark.slow
def test_energy_shape_sums_to_measured_energy_exactly(nets):
    """energy_shape footprints sum, per tile and channel, to the measured energy (float32 exact up
    to rounding), and are non-negative."""
    x, out = nets
    model, parameterisation, params = out["energy_shape"]
    energy = jnp.array([[0.5, 1.0, 2.0], [3.0, 0.1, 0.0], [1e-3, 5.0, 1.0], [1.0, 1.0, 1.0]])
    f = make_predict(model, parameterisation)(params, x, energy)
    np.testing.assert_allclose(np.asarray(f.sum((1, 2))), np.asarray(energy), rtol=1e-5, atol=1e-7)
    assert float(f.min()) >= 0


@pytest.mark.slow
def test_energy_correction_is_bounded(nets):
    """energy_correction footprints sum to the measured energy times a factor within
    [2^-max_log2, 2^max_log2]."""
    x, out = nets
    model, parameterisation, params = out["energy_correction"]
    energy = jnp.ones((4, 3))
    params = jax.tree.map(lambda p: p * 30.0, params)  # push the correction to its bounds
    f = make_predict(model, parameterisation, max_log2=1.0)(params, x, energy)
    s = np.asarray(f.sum((1, 2)))
    assert np.all(s >= 0.5 - 1e-5) and np.all(s <= 2.0 + 1e-5)


@pytest.mark.slow
def test_gradients_flow_through_normalisation(nets):
    """The loss gradient with respect to every parameter leaf is finite, and non-zero for the
    head, through the softmax normalisation of energy_shape and energy_correction."""
    x, out = nets
    for p in ("energy_shape", "energy_correction"):
        model, parameterisation, params = out[p]
        target = jax.random.uniform(jax.random.key(2), (4, K, K, 3))
        predict = make_predict(model, parameterisation)
        g = jax.jit(jax.grad(lambda q: jnp.mean((predict(q, x, jnp.ones((4, 3))) - target) ** 2)))(params)
        leaves = jax.tree.leaves(g)
        assert all(bool(jnp.all(jnp.isfinite(v))) for v in leaves)
        assert float(jnp.abs(g["head"]["kernel"]).sum()) > 0


@pytest.mark.slow
def test_raw_is_the_network_output_bit_for_bit(nets):
    """raw returns the network's (softplus) output unchanged: the paper's behaviour, bit for bit."""
    x, out = nets
    model, parameterisation, params = out["raw"]
    direct = model.apply({"params": params}, x)
    via = make_predict(model, parameterisation)(params, x, None)
    assert np.array_equal(np.asarray(direct), np.asarray(via))


def test_bad_parameterisation():
    """An unknown parameterisation, or an energy one without energy, is a clear error."""
    with pytest.raises(ValueError, match="model.parameterisation must be one of"):
        fp.check("log")
    with pytest.raises(ValueError, match="needs the measured energy"):
        fp.to_footprint(jnp.zeros((1, 4, 4, 3)), None, parameterisation="energy_shape")
