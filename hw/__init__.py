"""Hardware layer: projector and camera backends and the acquisition runner (impure)."""
