"""sssjax: neural acquisition and representation of subsurface scattering, in JAX.

The numerics take arrays and return arrays (docs/design.md, "Layers"):

    sssjax.patterns   PSP fringes, dot grids, test patterns
    sssjax.psp        PSP decoding: phases, heterodyne unwrapping, direct/global
    sssjax.raw        levels, median per Bayer plane, demosaicing (bilinear, Malvar 2004, Menon 2007)
    sssjax.splat      the light-transport operator (splat) and its adjoint (gather)
    sssjax.lowrank    relighting from low-rank footprints by FFT
    sssjax.basis      low-rank footprint bases; sssjax.dotfit footprints that reproduce dot frames
    sssjax.models     the Attention U-Net; sssjax.losses, sssjax.metrics
    sssjax.tiles      the footprint dataset's input and target tiles
    sssjax.inference  relighting with a model, energy gains, refinement; sssjax.color the 3x3 colour matrix
    sssjax.sim        the virtual rig's scenes and sensor

``sssjax.base_config`` holds every knob's default. ``sssjax.io`` reads and writes,
``sssjax.predictors`` are the tile and dense models behind one interface, ``sssjax.jobs`` runs
the CLI's verbs. Submodules load on first
use (``import sssjax; sssjax.psp.decode(...)``), so importing the package starts no JAX backend
(``sssjax.hostdevices`` must configure XLA's CPU devices first).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

__all__ = [
    "base_config", "basis", "baselines", "color", "dotfit", "inference", "io", "jobs", "losses", "lowrank",
    "metrics", "models", "patterns", "predictors", "psp", "raw", "relit_loss", "sim", "splat", "tiles", "train",
]  # fmt: skip


def __getattr__(name: str) -> Any:
    if name in __all__:
        return importlib.import_module(f"sssjax.{name}")
    raise AttributeError(f"module 'sssjax' has no attribute {name!r}")
