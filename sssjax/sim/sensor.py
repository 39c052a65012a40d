"""Virtual projector response and camera sensor (pure JAX; randomness from a ``key``).

Projector: a display value ``v`` in [0, 255] (8 bit) emits ``black + (1 - black) (v / 255)^gamma``
per channel. The acquisition runner applies the inverse LUT at display time so that sessions
record linear pattern values (docs/design.md); the residual is 8-bit quantisation.

Camera: linear irradiance (1 = the sensor's full range at unit exposure) times ``exposure``
becomes ``full_well`` electrons at saturation; shot noise is Poisson (approximated by a Gaussian
of variance equal to the mean, accurate above ~10 e-), read noise Gaussian in DN; black level
offset, quantisation to ``bits`` bits, clipping at the white level (saturation), and an optional
Bayer mosaic that keeps one channel per site.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from sssjax import raw


@dataclasses.dataclass(frozen=True)
class ProjectorResponse:
    """Per-channel gamma and black level of the virtual projector."""

    gamma: tuple[float, float, float] = (2.2, 2.1, 2.3)
    black: float = 0.002

    def emit(self, display: jax.Array) -> jax.Array:
        """8-bit display values ``(..., 3)`` -> linear emitted light ``(..., 3)``."""
        v = jnp.asarray(display, jnp.float32) / 255.0
        return self.black + (1.0 - self.black) * v ** jnp.asarray(self.gamma)

    def lut(self) -> jax.Array:
        """The inverse LUT ``(4096, 3)`` uint8: linear value index ``i / 4095`` -> display value."""
        lin = jnp.linspace(0.0, 1.0, 4096)[:, None]
        v = jnp.clip((lin - self.black) / (1.0 - self.black), 0.0, 1.0) ** (1.0 / jnp.asarray(self.gamma))
        return jnp.round(v * 255.0).astype(jnp.uint8)


def apply_lut(linear: jax.Array, lut: jax.Array) -> jax.Array:
    """Linear pattern ``(..., 3)`` in [0, 1] -> 8-bit display values through a ``(L, 3)`` LUT."""
    n = lut.shape[0]
    idx = jnp.clip(jnp.round(jnp.asarray(linear) * (n - 1)), 0, n - 1).astype(jnp.int32)
    return jnp.stack([lut[idx[..., c], c] for c in range(3)], axis=-1)


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """Camera sensor parameters (12-bit machine-vision camera by default)."""

    full_well: float = 10000.0
    read_noise: float = 2.0  # DN
    black_level: int = 256
    bits: int = 12
    exposure: float = 1.0
    cfa: str | None = "RGGB"

    @property
    def white_level(self) -> int:
        return 2**self.bits - 1


def expose(key: jax.Array, irradiance: jax.Array, sensor: SensorModel, *, noise: bool = True) -> jax.Array:
    """Irradiance ``(H, W, 3)`` -> raw sensor values: ``(H, W)`` uint16 mosaic if ``sensor.cfa``,
    else ``(H, W, 3)`` uint16."""
    k_shot, k_read = jax.random.split(key)
    scale = sensor.white_level - sensor.black_level
    electrons = jnp.maximum(irradiance, 0.0) * sensor.exposure * sensor.full_well
    if noise:
        electrons = electrons + jnp.sqrt(electrons) * jax.random.normal(k_shot, electrons.shape)
    dn = electrons / sensor.full_well * scale + sensor.black_level
    if noise:
        dn = dn + sensor.read_noise * jax.random.normal(k_read, dn.shape)
    if sensor.cfa is not None:
        masks = raw.cfa_masks(dn.shape[:2], cfa=sensor.cfa)
        dn = jnp.sum(dn * masks, axis=-1)
    dn = jnp.clip(jnp.round(dn), 0, sensor.white_level)
    return dn.astype(jnp.uint16)
