"""The object mask (sssjax/mask.py) on a lit background, and its per-session settings."""

from __future__ import annotations

import numpy as np
import pytest

from sssjax import mask as masks
from sssjax.io.session import SessionError, SessionWriter


def _scene(h: int = 64):
    """A lit table (all direct light: A = B) around a scattering disk (half its light global)."""
    yy, xx = np.mgrid[:h, :h]
    disk = (yy - h / 2) ** 2 + (xx - h / 2) ** 2 < (h / 4) ** 2
    mean = np.full((h, h), 0.4, np.float32)
    mod = np.where(disk, 0.2, 0.4).astype(np.float32)
    return mean, mod, disk


def test_a_lit_table_is_kept_by_light_and_dropped_by_global_fraction():
    """On a table that receives as much light as the object, the light threshold keeps the whole
    image; a floor on the global fraction 1 - B / A keeps the object only: all of it but a rim of
    the averaging window's half-width (2 px), nothing of the table farther than that."""
    import cv2

    mean, mod, disk = _scene()
    assert masks.object_mask(mean, mod).mean() > 0.99
    m = masks.object_mask(mean, mod, config=masks.MaskConfig(min_global_fraction=0.2, global_window=5))
    ring = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    inner = cv2.erode(disk.astype(np.uint8), ring) > 0
    outer = cv2.dilate(disk.astype(np.uint8), ring) > 0
    assert np.all(m[inner]) and not np.any(m[~outer])


@pytest.mark.parametrize(
    "mask, message",
    [
        ({"min_global": 0.2}, r"session.json: mask: unknown mask settings \['min_global'\]"),
        ({"min_global_fraction": 2}, r"session.json: mask.min_global_fraction: expected a number from 0 to 1, got 2"),
        ({"open_px": 1.5}, r"session.json: mask.open_px: expected an integer >= 0, got 1.5"),
        ([0.2], r"session.json: mask: expected an object of mask settings, got list"),
    ],
)
def test_bad_mask_settings_in_session_json_are_named_before_anything_is_written(tmp_path, mask, message):
    """A session.json whose ``mask`` has an unknown key or a bad value is refused, naming the file
    and the key, before the session folder is created."""
    meta = {
        "format": "sssjax-session/1",
        "camera": {"height": 8, "width": 8, "cfa": None, "black_level": 0, "white_level": 65535},
        "projector": {"height": 8, "width": 8},
        "rig": {"backend": "test"},
        "mask": mask,
    }
    with pytest.raises(SessionError, match=message):
        SessionWriter(tmp_path / "s", meta)
    assert not (tmp_path / "s").exists()


def test_an_empty_object_mask_is_named_before_extraction(rgb_session, tmp_path):
    """A session whose mask settings leave no object pixel (a global-fraction floor of 1) stops
    extraction with an error naming the session and its decode's object mask, and writes no dataset."""
    import json

    from conftest import filtered_session
    from sssjax.jobs.extract import run_extract

    s = filtered_session(rgb_session, tmp_path / "s", drop=())
    meta = json.loads((s / "session.json").read_text())
    meta["mask"] = {"min_global_fraction": 1.0}
    (s / "session.json").write_text(json.dumps(meta))
    with pytest.raises(SessionError, match=r"s: the decoded object mask is empty .*object_mask.png"):
        run_extract([str(s)], str(tmp_path / "ds"), k=16, progress=False)
    assert not (tmp_path / "ds").exists()
