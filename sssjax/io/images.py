"""Image files: OpenImageIO (16-bit PNG/TIFF, EXR), ``.npy`` and camera raw files (rawpy).

Integer images come back in their stored units (sensor units for camera frames); float images
(EXR, float ``.npy``) come back as stored. Normalisation to [0, 1] of the sensor range is the
session reader's job, because it needs the session's black and white levels.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import threading
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

# matplotlib is not thread-safe: figures are drawn one at a time, wherever views run at once
_FIGURES = threading.Lock()

RAW_EXTENSIONS = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw", ".raw")


class ImageReadError(ValueError):
    """An image file is missing, truncated or unreadable; the message names the file."""


@dataclasses.dataclass(frozen=True)
class RawFile:
    """A camera raw file read with rawpy, without any rawpy post-processing.

    ``mosaic`` is the visible sensor area ``(H, W)`` uint16; ``cfa`` its Bayer layout (e.g.
    "RGGB") for the visible area's top-left 2x2; black levels per [R, G1, G2, B].
    """

    mosaic: np.ndarray
    cfa: str
    black_level: tuple[float, float, float, float]
    white_level: float


def read_raw(path: str | os.PathLike) -> RawFile:
    """Read a camera raw file with rawpy: its mosaic, CFA layout, black and white levels."""
    import rawpy  # optional at import time: only raw sessions need it

    path = Path(path)
    try:
        with rawpy.imread(str(path)) as raw:
            mosaic = np.array(raw.raw_image_visible, dtype=np.uint16)
            pattern = [int(i) for i in np.array(raw.raw_pattern)[:2, :2].reshape(-1)]
            desc = raw.color_desc.decode() if isinstance(raw.color_desc, bytes) else str(raw.color_desc)
            # Raster order of the 2x2 cell; rawpy calls the second green "G" too (desc "RGBG").
            letters = [desc[i].upper() for i in pattern]
            cfa = "".join(letters)
            if sorted(cfa) != sorted("RGGB"):
                raise ImageReadError(f"{path}: not a Bayer raw file (colour pattern {cfa!r})")
            black_at = [float(raw.black_level_per_channel[i]) for i in pattern]
            r, b = letters.index("R"), letters.index("B")
            g1, g2 = sorted((k for k, c in enumerate(letters) if c == "G"), key=lambda k: k // 2 != r // 2)
            black = (black_at[r], black_at[g1], black_at[g2], black_at[b])
            white = float(raw.white_level)
    except ImageReadError:
        raise
    except Exception as e:  # rawpy raises LibRawError subclasses and OSError
        raise ImageReadError(f"{path}: rawpy cannot read this camera raw file ({type(e).__name__}: {e})") from e
    return RawFile(mosaic, cfa, black, white)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file: ``(H, W)`` or ``(H, W, C)``, dtype as stored (uint8/uint16/float32).

    ``.npy`` files are loaded with NumPy; camera raw files return their visible mosaic; anything
    else goes through OpenImageIO. Missing, truncated or unreadable files raise
    :class:`ImageReadError` naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"{path}: file not found")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as e:
            raise ImageReadError(f"{path}: unreadable .npy file ({e})") from e
    elif suffix in RAW_EXTENSIONS:
        arr = read_raw(path).mosaic
    else:
        arr = _read_oiio(path)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim not in (2, 3):
        raise ImageReadError(f"{path}: expected a 2-D or 3-D image, got shape {arr.shape}")
    return arr


def _read_oiio(path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageReadError(f"{path}: OpenImageIO cannot open it ({oiio.geterror()})")
    try:
        spec = inp.spec()
        fmt = {"uint8": "uint8", "uint16": "uint16"}.get(str(spec.format), "float")
        data = inp.read_image(0, 0, 0, spec.nchannels, fmt)
        err = inp.geterror()
    finally:
        inp.close()
    if data is None or err:
        raise ImageReadError(f"{path}: truncated or unreadable image ({err or oiio.geterror()})")
    data = np.asarray(data)
    expected = (spec.height, spec.width, spec.nchannels)
    if data.shape != expected and data.reshape(-1).size != np.prod(expected):
        raise ImageReadError(f"{path}: read {data.shape}, header says {expected}")
    return data.reshape(expected)


def write_image(path: str | os.PathLike, image: np.ndarray, *, channel_names: Sequence[str] | None = None) -> None:
    """Write ``image`` ``(H, W)`` or ``(H, W, C)`` to ``path``; the format follows the extension.

    ``.npy`` via NumPy; PNG/TIFF keep uint8/uint16 as is; EXR is written as float32 (NaN kept).
    Not atomic by itself: :class:`sssjax.io.session.SessionWriter` adds that.
    """
    path = Path(path)
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise ValueError(f"{path}: image must be (H, W) or (H, W, C), got shape {image.shape}")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        with open(path, "wb") as f:
            np.save(f, image, allow_pickle=False)
        return
    import OpenImageIO as oiio

    if suffix == ".exr":
        image = image.astype(np.float32)
        fmt = oiio.FLOAT
    elif image.dtype == np.uint8:
        fmt = oiio.UINT8
    elif image.dtype == np.uint16:
        fmt = oiio.UINT16
    elif suffix in (".tif", ".tiff"):
        image = image.astype(np.float32)
        fmt = oiio.FLOAT
    else:
        raise ValueError(f"{path}: {suffix} needs uint8 or uint16 data, got {image.dtype}")
    h, w = image.shape[:2]
    c = 1 if image.ndim == 2 else image.shape[2]
    spec = oiio.ImageSpec(w, h, c, fmt)
    if channel_names is not None:
        if len(channel_names) != c:
            raise ValueError(f"{path}: {len(channel_names)} channel names for {c} channels")
        spec.channelnames = tuple(channel_names)
    if suffix == ".exr":
        spec.attribute("compression", "zip")
        # OpenImageIO stamps EXRs with the current time; an empty DateTime keeps files a pure
        # function of their pixels (simulated sessions must be byte-identical for one seed).
        spec.attribute("DateTime", "")
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise ValueError(f"{path}: OpenImageIO cannot write this format ({oiio.geterror()})")
    try:
        if not out.open(str(path), spec):
            raise ValueError(f"{path}: cannot open for writing ({out.geterror()})")
        # OpenImageIO's Python binding misreads 2-D arrays (rows come out transposed): always (H, W, C).
        if not out.write_image(np.ascontiguousarray(image.reshape(h, w, c))):
            raise ValueError(f"{path}: write failed ({out.geterror()})")
    finally:
        out.close()


def to_uint8_preview(image: np.ndarray, *, gamma: float = 2.2, scale: float | None = None) -> np.ndarray:
    """A display preview of a linear image: scaled to its 99.5th percentile (or ``scale``),
    gamma-encoded, uint8; NaN becomes 0."""
    img = np.nan_to_num(np.asarray(image, np.float32), nan=0.0)
    if scale is None:
        finite = img[np.isfinite(img)]
        scale = float(np.percentile(finite, 99.5)) if finite.size else 1.0
    scale = scale if scale > 0 else 1.0
    img = np.clip(img / scale, 0.0, 1.0) ** (1.0 / gamma)
    return (img * 255.0 + 0.5).astype(np.uint8)


def metadata(path: str | os.PathLike) -> dict[str, Any]:
    """Size and stored type of an image file without reading pixels (OpenImageIO formats)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageReadError(f"{path}: OpenImageIO cannot open it ({oiio.geterror()})")
    spec = inp.spec()
    inp.close()
    return {"height": spec.height, "width": spec.width, "channels": spec.nchannels, "format": str(spec.format)}


@contextlib.contextmanager
def figure_file(path: str | os.PathLike, *, dpi: int = 100, **kw: Any) -> Iterator[Any]:
    """A matplotlib :class:`~matplotlib.figure.Figure` (``kw``: its arguments, e.g. ``figsize``)
    to draw on, written to ``path`` (PNG) on exit. It keeps no pyplot state, and one figure is
    drawn at a time across threads (the evaluation runs views in threads)."""
    from matplotlib.figure import Figure

    with _FIGURES:
        fig = Figure(**kw)
        yield fig
        fig.savefig(path, dpi=dpi)
