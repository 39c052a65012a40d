"""Footprint parameterisations: how a network's output becomes a footprint (issue: physically
consistent footprints).

- ``raw`` (the paper's): the network's non-negative output is the footprint.
- ``energy_shape``: the network predicts a per-channel shape (softmax over the K x K tile, so it
  sums to one exactly) and the energy comes from the measurement: ``F = E_meas * shape`` with
  ``E_meas`` the light measured at the pixel in the high-frequency PSP frames (2A - black, in the
  dataset's target units).
- ``energy_correction``: the measured energy times a predicted bounded correction,
  ``F = E_meas * 2^(max_log2 * tanh(c)) * shape``; ``c`` is the tile mean of three extra output
  channels, so the correction lies in ``[2^-max_log2, 2^max_log2]``.

All are pure functions of the network output; losses, the relit-image loss and relighting see
only the resulting footprints.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

PARAMETERISATIONS = ("raw", "energy_shape", "energy_correction")


def check(parameterisation: str) -> str:
    if parameterisation not in PARAMETERISATIONS:
        raise ValueError(f"model.parameterisation must be one of {PARAMETERISATIONS}, got {parameterisation!r}")
    return parameterisation


def network_channels(parameterisation: str, channels: int = 3) -> int:
    """Output channels the network needs for a parameterisation."""
    return 2 * channels if check(parameterisation) == "energy_correction" else channels


def network_activation(parameterisation: str, raw_activation: str) -> str:
    """The network's output activation: the configured one for ``raw``, none (logits) otherwise."""
    return raw_activation if check(parameterisation) == "raw" else "none"


def to_footprint(
    out: jax.Array, energy: jax.Array | None, *, parameterisation: str, max_log2: float = 1.0
) -> jax.Array:
    """Network output ``(B, K, K, C')`` and measured energy ``(B, C)`` -> footprints ``(B, K, K, C)``."""
    check(parameterisation)
    if parameterisation == "raw":
        return out
    if energy is None:
        raise ValueError(f"parameterisation {parameterisation!r} needs the measured energy per pixel")
    b, k1, k2, _ = out.shape
    c = energy.shape[-1]
    logits = out[..., :c].reshape(b, k1 * k2, c)
    shape = jax.nn.softmax(logits, axis=1).reshape(b, k1, k2, c)
    e = jnp.maximum(energy, 0.0)
    if parameterisation == "energy_correction":
        corr = jnp.exp2(max_log2 * jnp.tanh(jnp.mean(out[..., c:], axis=(1, 2))))
        e = e * corr
    return shape * e[:, None, None, :]
