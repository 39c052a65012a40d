"""White-balance colour correction (paper, "Inference and Relighting").

The camera's captures of pure red, green, blue (and white) projector images are compared with
the same images relit from footprints; the 3x3 matrix ``X`` solving ``I_rec X = I_cam`` in the
least-squares sense (pixels as rows) corrects the projector-camera colour cross-talk that
per-channel footprints cannot represent. Relit images are then ``relit @ X``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def fit_color_matrix(relit: np.ndarray, captured: np.ndarray, *, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares ``X`` (3, 3) with ``captured ~ relit @ X``.

    Args:
      relit: ``(N, 3)`` relit pixel colours (rows: pixels of all calibration frames stacked).
      captured: ``(N, 3)`` the captured colours of the same pixels.
      weights: optional ``(N,)`` non-negative row weights.
    """
    relit = np.asarray(relit, np.float64)
    captured = np.asarray(captured, np.float64)
    if relit.shape != captured.shape or relit.shape[-1:] != (3,):
        raise ValueError(f"relit {relit.shape} and captured {captured.shape} must both be (N, 3)")
    relit, captured = relit.reshape(-1, 3), captured.reshape(-1, 3)
    if len(relit) < 3:
        raise ValueError(f"need at least 3 pixels to fit a 3x3 colour matrix, got {len(relit)}")
    if weights is not None:
        w = np.sqrt(np.asarray(weights, np.float64).reshape(-1, 1))
        relit, captured = relit * w, captured * w
    x, *_ = np.linalg.lstsq(relit, captured, rcond=None)
    return x.astype(np.float32)


def apply_color_matrix(image, x):
    """``image @ X`` on ``(..., 3)`` images (NumPy or JAX arrays)."""
    if isinstance(image, np.ndarray):
        return image @ np.asarray(x, image.dtype)
    return image @ jnp.asarray(x, image.dtype)
