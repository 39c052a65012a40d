"""Virtual projector and camera: the projected image goes through the simulator.

The virtual projector applies its calibration LUT (linear -> 8-bit display values) and its
response curve, exactly as a real one would be driven; the virtual camera renders the current
emitted light with :func:`sssjax.sim.render` and exposes it with the sensor model. Noise keys are
``fold_in(key, index)`` so every frame is a pure function of (seed, plan position): a resumed
session is byte-identical to an uninterrupted one.
"""

from __future__ import annotations

import jax
import numpy as np

from hw.devices import Frame
from sssjax import sim
from sssjax.sim.scene import Scene, SimConfig


class VirtualProjector:
    """A projector of ``config.projector_shape`` with the config's response and LUT."""

    def __init__(self, config: SimConfig, *, lut: np.ndarray | None = None):
        self.shape = tuple(config.projector_shape)
        self.response = config.projector
        self.lut = np.asarray(self.response.lut() if lut is None else lut)
        self.emitted: np.ndarray = np.zeros(self.shape + (3,), np.float32)
        self.display: np.ndarray = np.zeros(self.shape + (3,), np.uint8)

    def show(self, linear: np.ndarray) -> None:
        if linear.shape != self.shape + (3,):
            raise ValueError(f"projector image must be {self.shape + (3,)}, got {linear.shape}")
        self.display = np.asarray(sim.apply_lut(linear, self.lut))
        self.emitted = np.asarray(self.response.emit(self.display))

    def close(self) -> None:
        pass


@jax.jit
def _render_one(scene: Scene, emitted: jax.Array, ambient: float) -> jax.Array:
    return sim.render(scene, emitted[None], ambient=ambient)[0]


def sensor_frame(raw, sensor, *, frame_id: int, index: int, backend: str) -> Frame:
    """A simulated camera's :class:`hw.devices.Frame` of raw sensor values, with the metadata a
    real camera reports (exposure, gain, bit depth)."""
    return Frame(
        np.asarray(raw),
        {
            "frame_id": frame_id,
            "index": index,
            "exposure": sensor.exposure,
            "gain": 1.0,
            "bit_depth": sensor.bits,
            "backend": backend,
        },
    )


# One compile per sensor model and shape, shared by every camera (a jitted lambda per camera
# compiled once per session).
_expose = jax.jit(sim.expose, static_argnames=("sensor", "noise"))


class VirtualCamera:
    """Renders what the virtual projector shows. ``fail_after`` makes it raise after n captures
    (fault injection for resume tests); ``noise=False`` gives the noiseless expected value."""

    def __init__(
        self,
        scene: Scene,
        projector: VirtualProjector,
        config: SimConfig,
        *,
        key: jax.Array,
        noise: bool = True,
        fail_after: int | None = None,
    ):
        self.scene, self.projector, self.config = scene, projector, config
        self.key, self.noise, self.fail_after = key, noise, fail_after
        self.count = 0

    def capture(self, *, index: int) -> Frame:
        if self.fail_after is not None and self.count >= self.fail_after:
            raise RuntimeError(f"virtual camera: injected failure after {self.fail_after} frames")
        self.count += 1
        irr = _render_one(self.scene, self.projector.emitted, self.config.ambient)
        raw = _expose(jax.random.fold_in(self.key, index), irr, self.config.sensor, noise=self.noise)
        return sensor_frame(raw, self.config.sensor, frame_id=self.count, index=index, backend="virtual")

    def close(self) -> None:
        pass
