"""sssjax: neural acquisition and representation of subsurface scattering, in JAX.

Pure JAX modules (``patterns``, ``psp``, ``splat``, ``raw``, ``sim``, ``models``,
``losses``, ``metrics``) take arrays and return arrays; ``sssjax.io`` and the CLI are
the only places that touch files.
"""

__version__ = "0.1.0"
