"""The virtual rig (pure JAX): height-field scenes with subsurface-scattering materials, their
ground truth, and rendering through the shared light-transport model (docs/design.md)."""

from sssjax.sim.objects import PRESETS, VIEWS, Material, make_material
from sssjax.sim.scene import Scene, SimConfig, build_scene, render, render_relit
from sssjax.sim.sensor import ProjectorResponse, SensorModel, apply_lut, expose

__all__ = [
    "PRESETS",
    "VIEWS",
    "Material",
    "make_material",
    "Scene",
    "SimConfig",
    "build_scene",
    "render",
    "render_relit",
    "ProjectorResponse",
    "SensorModel",
    "apply_lut",
    "expose",
]
