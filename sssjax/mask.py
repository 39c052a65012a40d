"""Object masks: the pixels that received enough projector light (paper, Method step iii and
"Inference and Relighting": "We remove the background that did not receive sufficient
projector illumination").

The built-in mask thresholds the projector light a pixel received, ``2A - black`` (direct +
global of the high-frequency fringes minus what the black frames show), against a fraction of
its high percentile, requires modulation ``B`` above a floor, optionally a global fraction
``G / (D + G)`` above a floor (a lit background: ``MaskConfig.min_global_fraction``, set per
session in ``session.json``'s ``mask``), cleans the result with a morphological opening and
closing, and keeps the largest connected components. It is NumPy +
OpenCV on small boolean maps (not differentiated, not jitted).

The paper uses Segment Anything instead; :func:`sam_mask` is an optional adapter that runs only
when the ``segment_anything`` package is installed and a local checkpoint is given. Nothing is
downloaded.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class MaskConfig:
    """Thresholds of the built-in mask (camera values in [0, 1])."""

    light_fraction: float = 0.4  # of the 99th percentile of received light
    min_light: float = 0.02  # absolute floor of received light
    min_modulation: float = 0.02  # floor of the HF modulation B
    open_px: int = 1  # radius of the opening (removes specks)
    close_px: int = 2  # radius of the closing (fills pinholes)
    keep_components: int = 1  # largest connected components kept
    min_component_fraction: float = 0.01  # components smaller than this share of the image are dropped
    # A lit background (a real table is not dark) receives as much light as the object; what sets a
    # scattering object apart is its global light. > 0: a pixel must have at least this global
    # fraction G / (D + G) = 1 - B / A (both averaged over `global_window` px) to be on the object.
    min_global_fraction: float = 0.0
    global_window: int = 5

    @classmethod
    def from_dict(cls, d: Any, where: str) -> "MaskConfig":
        """A MaskConfig from a JSON object of its fields (e.g. ``session.json``'s ``mask``), each
        checked; an unknown key or a bad value is an error naming ``where`` and the key."""
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected an object of mask settings, got {type(d).__name__}")
        fields = {f.name: f.type for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise ValueError(f"{where}: unknown mask settings {unknown}; known: {sorted(fields)}")
        for key, v in d.items():
            integer = key in ("open_px", "close_px", "keep_components", "global_window")
            ok = isinstance(v, int) if integer else isinstance(v, (int, float)) and math.isfinite(v)
            if isinstance(v, bool) or not ok or v < 0 or (key.endswith("fraction") and v > 1):
                want = (
                    "an integer >= 0"
                    if integer
                    else "a number from 0 to 1"
                    if key.endswith("fraction")
                    else "a number >= 0"
                )
                raise ValueError(f"{where}.{key}: expected {want}, got {v!r}")
        return cls(**d)


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def object_mask(
    mean: np.ndarray,
    modulation: np.ndarray,
    *,
    black: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    config: MaskConfig = MaskConfig(),
) -> np.ndarray:
    """Boolean object mask ``(H, W)``.

    Args:
      mean: ``(H, W)`` or ``(H, W, C)`` mean A of the high-frequency fringes.
      modulation: ``(H, W)`` or ``(H, W, C)`` modulation B of the same fringes.
      black: optional black-frame image (same shape as ``mean``) to subtract (ambient light).
      valid: optional ``(H, W)`` decoded-correspondence validity, AND-ed in last.
    """
    mean = np.asarray(mean, np.float32)
    if mean.ndim == 3:
        mean = mean.mean(-1)
    mod = np.asarray(modulation, np.float32)
    if mod.ndim == 3:
        mod = mod.mean(-1)
    if mod.shape != mean.shape:
        raise ValueError(f"modulation shape {mod.shape} differs from mean shape {mean.shape}")
    light = 2.0 * mean
    if black is not None:
        b = np.asarray(black, np.float32)
        b = b.mean(-1) if b.ndim == 3 else b
        if b.shape != mean.shape:
            raise ValueError(f"black frame shape {b.shape} differs from mean shape {mean.shape}")
        light = light - b
    high = float(np.percentile(light, 99)) if light.size else 0.0
    thresh = max(config.min_light, config.light_fraction * high)
    m = (light > thresh) & (mod > config.min_modulation)
    if config.min_global_fraction > 0:
        win = (max(1, config.global_window),) * 2
        a = cv2.blur(0.5 * light, win)  # A less the black frame's share
        frac = 1.0 - cv2.blur(mod, win) / np.maximum(a, 1e-9)
        m &= frac >= config.min_global_fraction
    m8 = m.astype(np.uint8)
    if config.open_px > 0:
        m8 = cv2.morphologyEx(m8, cv2.MORPH_OPEN, _disk(config.open_px))
    if config.close_px > 0:
        m8 = cv2.morphologyEx(m8, cv2.MORPH_CLOSE, _disk(config.close_px))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m8, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas)[: config.keep_components]
    keep = [i + 1 for i in order if areas[i] >= config.min_component_fraction * m8.size]
    out = np.isin(labels, keep)
    if valid is not None:
        out &= np.asarray(valid, bool)
    return out


def sam_mask(
    image: np.ndarray, *, checkpoint: str | os.PathLike, model_type: str = "vit_b", point: tuple[int, int] | None = None
) -> np.ndarray:
    """Segment Anything mask of the object in ``image`` ``(H, W, 3)`` linear RGB in [0, 1].

    Runs only when ``segment_anything`` (and torch) are installed and ``checkpoint`` is a local
    file; otherwise raises ``RuntimeError`` saying what is missing (the caller falls back to
    :func:`object_mask`). ``point`` (y, x) prompts the object; default: the image centre.
    """
    ckpt = Path(checkpoint)
    try:
        from segment_anything import SamPredictor, sam_model_registry  # type: ignore
    except ImportError as e:
        raise RuntimeError(
            "Segment Anything is not installed (pip install segment-anything torch); using the built-in mask instead"
        ) from e
    if not ckpt.is_file():
        raise RuntimeError(
            f"{ckpt}: Segment Anything checkpoint not found (sssjax never downloads it); "
            "using the built-in mask instead"
        )
    sam = sam_model_registry[model_type](checkpoint=str(ckpt))
    predictor = SamPredictor(sam)
    disp = (np.clip(image, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)
    predictor.set_image(disp)
    h, w = disp.shape[:2]
    py, px = point if point is not None else (h // 2, w // 2)
    masks, scores, _ = predictor.predict(
        point_coords=np.array([[px, py]]), point_labels=np.array([1]), multimask_output=True
    )
    return np.asarray(masks[int(np.argmax(scores))], bool)
