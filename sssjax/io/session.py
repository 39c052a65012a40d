"""Capture sessions in the ``sssjax-session/1`` format (docs/design.md, "Capture session format").

A session is a folder::

    session.json   written once at the start (format, camera, projector, rig)
    frames.jsonl   one JSON line per finished frame, appended and fsynced
    plan.jsonl     optional: the frames an acquisition intends to take (for resuming)

:class:`Session` reads and validates one; :class:`SessionWriter` writes one crash-safely: each
image goes to a temporary name that keeps the extension (``0042.partial.png``), is fsynced and
renamed, and only then is its line appended (and fsynced) to ``frames.jsonl``. A reader drops a
torn last line; a writer resuming a session truncates it before appending. Unknown keys are kept.

Pixel values: integer frames are sensor units and are normalised with the camera's
``black_level`` and ``white_level`` to ``(x - black) / (white - black)``; float frames (EXR,
float ``.npy``) are taken as already normalised linear values. Frames of a session whose
``cfa`` is set are single-channel mosaics and go through :mod:`sssjax.raw` (levels, median per
Bayer plane, demosaic) as configured by :class:`RawPipeline`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from sssjax import patterns, raw
from sssjax.io import images
from sssjax.mask import MaskConfig

FORMAT = "sssjax-session/1"

# Keys each known sequence's lines must carry (beyond "sequence" and "file").
SEQUENCE_KEYS: dict[str, tuple[str, ...]] = {
    "psp": ("direction", "period", "step", "steps"),
    "dots": ("spacing", "shift"),
    "calib": ("color",),
    "black": (),
    "relight": ("pattern",),
}


class SessionError(ValueError):
    """A session folder is malformed; the message names the file or field."""


@dataclasses.dataclass(frozen=True)
class RawPipeline:
    """How mosaiced (``cfa`` set) frames become linear RGB: each stage configurable.

    ``median_size`` 3 or 5 is the paper's per-plane median filter (Method, step i); 0 (the
    default) switches it off: at the virtual rig's sampling (~2 camera px per projector px, so
    the 4 px fringes span ~8 camera px) a 3x3 median per Bayer plane (6 camera px) erodes the
    fringes' modulation; the raw-pipeline benchmark reports what it costs. ``demosaic`` is one
    of sssjax.raw's methods (step ii).
    """

    median_size: int = 0
    demosaic: str = "malvar2004"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any], source: str = "dataset.json") -> "RawPipeline":
        """The pipeline a dataset was extracted with (its ``raw_pipeline`` entry; absent: the
        default). Every later stage that reads the dataset's sessions (evaluate, relight, the
        relit loss, adapt) opens them through it, so their decoded geometry and captures are the
        ones the targets were fitted to. A malformed entry is a :class:`SessionError` naming
        ``source``."""
        raw = meta.get("raw_pipeline", {})
        fields = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(raw, Mapping) or set(raw) - fields:
            raise SessionError(f"{source}: raw_pipeline={raw!r}: expected an object with keys among {sorted(fields)}")
        return cls(**raw)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _read_jsonl(path: Path) -> tuple[list[dict[str, Any]], int]:
    """Lines of a JSONL file, dropping a torn last line. Returns (records, good_byte_length).

    Every line is written with its newline in one append, so bytes after the last newline are
    a line a crash cut short: they are dropped, parseable or not. A bad line before that is an
    error naming the line.
    """
    if not path.exists():
        return [], 0
    data = path.read_bytes()
    good = data.rfind(b"\n") + 1
    records = []
    for i, line in enumerate(data[:good].split(b"\n")[:-1]):
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError("not an object")
        except ValueError as e:
            raise SessionError(f"{path}: line {i + 1} is not a JSON object ({e})") from e
        records.append(rec)
    return records, good


def _check_dims(meta: Mapping[str, Any], key: str, path: Path) -> tuple[int, int]:
    part = meta.get(key)
    if not isinstance(part, dict):
        raise SessionError(f"{path}: missing '{key}' object")
    try:
        h, w = int(part["height"]), int(part["width"])
    except (KeyError, TypeError, ValueError) as e:
        raise SessionError(f"{path}: '{key}' needs integer 'height' and 'width'") from e
    if h < 1 or w < 1:
        raise SessionError(f"{path}: '{key}' size must be positive, got {h}x{w}")
    return h, w


# How a projector pixel's light reaches a camera pixel: "bilinear" (the paper's interpolation, the
# virtual rig's model) or "box" (a DLP's square pixels averaged over the camera pixel's patch).
PROJECTOR_PIXELS = ("bilinear", "box")


def validate_meta(meta: Mapping[str, Any], path: Path) -> None:
    """Check a session.json object: format version, camera and projector sizes, levels, cfa."""
    if not isinstance(meta, Mapping):
        raise SessionError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    fmt = meta.get("format")
    if fmt != FORMAT:
        raise SessionError(f"{path}: unknown format version {fmt!r}, expected {FORMAT!r}")
    _check_dims(meta, "camera", path)
    _check_dims(meta, "projector", path)
    pixels = meta["projector"].get("pixels", "bilinear")
    if pixels not in PROJECTOR_PIXELS:
        raise SessionError(f"{path}: projector.pixels: expected one of {PROJECTOR_PIXELS}, got {pixels!r}")
    cam = meta["camera"]
    cfa = cam.get("cfa")
    if cfa is not None:
        try:
            raw.check_cfa(cfa)
        except ValueError as e:
            raise SessionError(f"{path}: camera.cfa: {e}") from e
    black, white = cam.get("black_level", 0), cam.get("white_level", 65535)
    blacks = black if isinstance(black, (list, tuple)) else [black]
    for name, vals in (("black_level", blacks), ("white_level", [white])):
        if not vals or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in vals
        ):
            raise SessionError(
                f"{path}: camera.{name} must be a number (or 4 numbers per Bayer site), got {cam.get(name)!r}"
            )
    if any(float(b) >= float(white) for b in blacks):
        raise SessionError(f"{path}: camera.black_level {black} must be below white_level {white}")
    if "mask" in meta:
        try:
            MaskConfig.from_dict(meta["mask"], f"{path}: mask")
        except ValueError as e:
            raise SessionError(str(e)) from None


def validate_record(rec: Mapping[str, Any], where: str) -> None:
    """Check one frames.jsonl line: file, and the keys its sequence needs."""
    if not isinstance(rec.get("file"), str) or not rec["file"]:
        raise SessionError(f"{where}: line has no 'file'")
    for key in ("file", "pattern"):
        val = rec.get(key)
        if key in rec and (not isinstance(val, str) or Path(val).is_absolute() or ".." in Path(val).parts):
            raise SessionError(f"{where}: {key} {rec[key]!r} must be a relative path inside the session")
    seq = rec.get("sequence")
    if not isinstance(seq, str) or not seq:
        raise SessionError(
            f"{where}: frame {rec['file']} has no 'sequence' "
            f"(expected one of {sorted(SEQUENCE_KEYS)} or a name of your own)"
        )
    if seq not in SEQUENCE_KEYS:
        return  # unknown sequences are kept, not interpreted
    missing = [k for k in SEQUENCE_KEYS[seq] if k not in rec]
    if missing:
        raise SessionError(f"{where}: {seq} frame {rec['file']} lacks {missing}")
    if seq == "psp" and rec["direction"] not in patterns.DIRECTIONS:
        raise SessionError(f"{where}: frame {rec['file']}: direction must be 'x' or 'y', got {rec['direction']!r}")
    if seq == "psp":
        for key, kind in (("period", float), ("step", int), ("steps", int)):
            val = rec[key]
            bad = isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val)
            if bad or kind(val) != val or not val >= 0:
                raise SessionError(
                    f"{where}: psp frame {rec['file']}: {key} must be a finite non-negative "
                    f"{'number' if kind is float else 'integer'}, got {val!r}"
                )
        if not rec["period"] > 0 or not 0 <= rec["step"] < rec["steps"]:
            raise SessionError(
                f"{where}: psp frame {rec['file']}: expected period > 0 and 0 <= step < steps, got "
                f"period {rec['period']!r}, step {rec['step']!r}, steps {rec['steps']!r}"
            )
    if seq == "dots":
        try:
            m = int(rec["spacing"])
            sy, sx = (int(v) for v in rec["shift"])
        except (TypeError, ValueError) as e:
            raise SessionError(
                f"{where}: dots frame {rec['file']}: spacing must be an integer and shift [s_y, s_x]"
            ) from e
        if m < 1 or not (0 <= sy < m and 0 <= sx < m):
            raise SessionError(
                f"{where}: dots frame {rec['file']}: shift {[sy, sx]} outside the grid of spacing {m} "
                f"(each of s_y, s_x in 0..{m - 1})"
            )


class Session:
    """A validated, read-only view of a capture session folder.

    Opening checks ``session.json``, every ``frames.jsonl`` line, that each listed file exists,
    and that the PSP schedule is complete (every period has every step once). Pixel shapes and
    NaNs are checked when frames are read.
    """

    def __init__(self, root: str | os.PathLike, *, pipeline: RawPipeline = RawPipeline()):
        self.root = Path(root)
        self.pipeline = pipeline
        meta_path = self.root / "session.json"
        if not self.root.is_dir():
            raise SessionError(f"{self.root}: not a session folder")
        if not meta_path.is_file():
            raise SessionError(f"{meta_path}: missing (not an sssjax session)")
        try:
            self.meta: dict[str, Any] = json.loads(meta_path.read_text())
        except ValueError as e:
            raise SessionError(f"{meta_path}: not valid JSON ({e})") from e
        validate_meta(self.meta, meta_path)
        frames_path = self.root / "frames.jsonl"
        self.frames, _ = _read_jsonl(frames_path)
        files: dict[str, int] = {}
        for i, rec in enumerate(self.frames):
            validate_record(rec, f"{frames_path}:{i + 1}")
            if not (self.root / rec["file"]).is_file():
                raise SessionError(f"{self.root / rec['file']}: missing frame listed in {frames_path} line {i + 1}")
            key = os.path.normpath(rec["file"])
            if key in files:
                raise SessionError(
                    f"{frames_path}: lines {files[key]} and {i + 1} name the same image file {rec['file']!r}; "
                    "each frame line has its own file"
                )
            files[key] = i + 1
        self._check_psp_schedule()
        shifts: dict[tuple[int, int], str] = {}
        for rec in self.select("dots"):
            key = (int(rec["shift"][0]), int(rec["shift"][1]))
            if key in shifts:
                raise SessionError(
                    f"{frames_path}: dot frames {shifts[key]} and {rec['file']} have the same shift "
                    f"{list(key)}; each shift is captured once"
                )
            shifts[key] = rec["file"]

    # -- metadata -------------------------------------------------------------------------
    @property
    def camera_shape(self) -> tuple[int, int]:
        return int(self.meta["camera"]["height"]), int(self.meta["camera"]["width"])

    @property
    def projector_shape(self) -> tuple[int, int]:
        return int(self.meta["projector"]["height"]), int(self.meta["projector"]["width"])

    @property
    def cfa(self) -> str | None:
        return self.meta["camera"].get("cfa")

    def select(self, sequence: str) -> list[dict[str, Any]]:
        """The frame lines of one sequence, in capture order."""
        return [r for r in self.frames if r.get("sequence") == sequence]

    def psp_periods(self, direction: str) -> tuple[tuple[float, ...], int]:
        """The periods (in capture order) and the step count of one direction's PSP frames."""
        recs = [r for r in self.select("psp") if r["direction"] == direction]
        periods: list[float] = []
        for r in recs:
            if float(r["period"]) not in periods:
                periods.append(float(r["period"]))
        steps = int(recs[0]["steps"]) if recs else 0
        return tuple(periods), steps

    def _check_psp_schedule(self) -> None:
        where = self.root / "frames.jsonl"
        for direction in patterns.DIRECTIONS:
            recs = [r for r in self.select("psp") if r["direction"] == direction]
            if not recs:
                continue
            steps = {int(r["steps"]) for r in recs}
            if len(steps) != 1:
                raise SessionError(f"{where}: PSP direction {direction} mixes step counts {sorted(steps)}")
            (n,) = steps
            by_period: dict[float, list[int]] = {}
            for r in recs:
                by_period.setdefault(float(r["period"]), []).append(int(r["step"]))
            for period, got in by_period.items():
                if sorted(got) != list(range(n)):
                    raise SessionError(
                        f"{where}: PSP direction {direction} period {period:g} has steps {sorted(got)}, "
                        f"expected each of 0..{n - 1} once (a missing or duplicated frame)"
                    )

    # -- pixels ---------------------------------------------------------------------------
    def _normalise(self, arr: np.ndarray, path: Path) -> np.ndarray:
        cam = self.meta["camera"]
        if arr.dtype == bool or np.issubdtype(arr.dtype, np.complexfloating) or arr.dtype == np.int8:
            raise SessionError(
                f"{path}: frame of type {arr.dtype}; expected unsigned integer sensor values or float values in [0, 1]"
            )
        if np.issubdtype(arr.dtype, np.integer):
            white_level = cam.get("white_level")
            if white_level is not None and np.iinfo(arr.dtype).max < float(white_level):
                raise SessionError(
                    f"{path}: {arr.dtype} frame cannot hold this session's white_level {white_level} "
                    "(a frame of another bit depth?)"
                )
            if arr.size and (int(arr.min()) < 0 or (white_level is not None and int(arr.max()) > float(white_level))):
                raise SessionError(
                    f"{path}: sensor values {int(arr.min())}..{int(arr.max())} outside 0..white_level {white_level}"
                )
            black = np.asarray(cam.get("black_level", 0), np.float32)
            white = np.float32(cam.get("white_level", np.iinfo(arr.dtype).max))
            if self.cfa is None:
                black = black.mean() if black.ndim else black
                return (arr.astype(np.float32) - black) / (white - black)
            return arr  # raw mosaics are normalised per Bayer plane in the raw pipeline
        arr = arr.astype(np.float32)
        if not np.all(np.isfinite(arr)):
            raise SessionError(f"{path}: frame has NaN or infinite pixels")
        if arr.size and (arr.max() > 2.0 or arr.min() < -1.0):
            raise SessionError(
                f"{path}: float frame spans {arr.min():.4g}..{arr.max():.4g}; float frames hold "
                "normalised values in [0, 1] (store sensor units as unsigned integers)"
            )
        return arr

    def read_file(self, rel: str) -> np.ndarray:
        """A frame as linear RGB ``(H, W, 3)`` float32 in [0, 1] camera units."""
        path = self.root / rel
        arr = images.read_image(path)
        h, w = self.camera_shape
        if self.cfa is None:
            if arr.shape != (h, w, 3):
                raise SessionError(f"{path}: expected an RGB frame of shape {(h, w, 3)}, got {arr.shape}")
            return self._normalise(arr, path)
        if arr.shape != (h, w):
            raise SessionError(f"{path}: expected a {self.cfa} mosaic of shape {(h, w)}, got {arr.shape}")
        arr = self._normalise(arr, path)
        return self._demosaic(arr)

    def _demosaic(self, mosaic: np.ndarray) -> np.ndarray:

        cam = self.meta["camera"]
        if np.issubdtype(mosaic.dtype, np.integer):
            black, white = cam.get("black_level", 0), cam.get("white_level", 65535)
        else:
            black, white = 0.0, 1.0
        out = raw.preprocess_mosaic(
            np.asarray(mosaic, np.float32),
            cfa=self.cfa,
            black_level=black,
            white_level=white,
            median_size=self.pipeline.median_size,
            method=self.pipeline.demosaic,
        )
        return np.asarray(out, np.float32)

    @property
    def projector_pixels(self) -> str:
        """``session.json``'s ``projector.pixels``: ``"bilinear"`` (default) or ``"box"``."""
        return str(self.meta["projector"].get("pixels", "bilinear"))

    def mask_config(self):
        """The object mask's settings for this session (:class:`sssjax.mask.MaskConfig`): the
        defaults, with ``session.json``'s optional ``mask`` object over them (e.g.
        ``{"min_global_fraction": 0.2}`` where the background is lit)."""

        return MaskConfig.from_dict(self.meta.get("mask", {}), f"{self.root / 'session.json'}: mask")

    def black_frame(self) -> np.ndarray | None:
        """The mean of the session's black frames ``(H, W, 3)`` (ambient light), or None when it has
        none. Computed once per Session: decode, extraction and relighting all subtract it."""
        if not hasattr(self, "_black"):
            blacks = self.select("black")
            self._black = np.mean([self.read(r) for r in blacks], axis=0) if blacks else None
        return self._black

    def read(self, record: Mapping[str, Any]) -> np.ndarray:
        """The frame of one frames.jsonl line as linear RGB ``(H, W, 3)``."""
        return self.read_file(record["file"])

    def read_raw_max(self, record: Mapping[str, Any]) -> float:
        """Largest stored value of a frame relative to the white level (saturation check)."""
        arr = images.read_image(self.root / record["file"])
        if np.issubdtype(arr.dtype, np.integer):
            return float(arr.max()) / float(self.meta["camera"].get("white_level", np.iinfo(arr.dtype).max))
        return float(np.max(arr))

    def psp_stack(self, direction: str) -> tuple[tuple[float, ...], np.ndarray]:
        """One direction's PSP frames ``(P, N, H, W, 3)`` (period in capture order, step)."""
        periods, steps = self.psp_periods(direction)
        if not periods:
            raise SessionError(f"{self.root}: no PSP frames of direction {direction!r}")
        h, w = self.camera_shape
        out = np.empty((len(periods), steps, h, w, 3), np.float32)
        for r in self.select("psp"):
            if r["direction"] == direction:
                out[periods.index(float(r["period"])), int(r["step"])] = self.read(r)
        return periods, out

    def high_frequency_records(self) -> list[dict[str, Any]]:
        """The frame lines of the highest-frequency (p0) PSP frames: x steps then y steps."""
        out = []
        for direction in patterns.DIRECTIONS:
            periods, _ = self.psp_periods(direction)
            if not periods:
                raise SessionError(f"{self.root}: no PSP frames of direction {direction!r}")
            p0 = min(periods)
            out += sorted(
                (r for r in self.select("psp") if r["direction"] == direction and float(r["period"]) == p0),
                key=lambda r: int(r["step"]),
            )
        return out

    def high_frequency_frames(self) -> np.ndarray:
        """The six highest-frequency PSP frames ``(6, H, W, 3)``: x steps then y steps (p0 level).

        With N = 3 these are the paper's network input (Inference and Relighting); other N give
        ``2 N`` frames.
        """
        return np.stack([self.read(r) for r in self.high_frequency_records()])

    def projected_pattern(self, record: Mapping[str, Any]) -> np.ndarray:
        """The projector image ``(Hp, Wp, 3)`` a frame line describes (docs/design.md: every frame's
        pattern follows from its line alone)."""
        return pattern_for_record(record, self.projector_shape, root=self.root)


def pattern_for_record(
    record: Mapping[str, Any], projector_shape: tuple[int, int], *, root: Path | None = None
) -> np.ndarray:
    """The linear projector image ``(Hp, Wp, 3)`` of a frame line."""
    hp, wp = projector_shape
    seq = record.get("sequence")
    if seq == "psp":
        f = patterns.psp_fringe(
            hp,
            wp,
            period=float(record["period"]),
            step=int(record["step"]),
            steps=int(record["steps"]),
            direction=record["direction"],
        )
        return np.repeat(f[..., None], 3, axis=-1)
    if seq == "dots":
        d = patterns.dot_grid(hp, wp, spacing=int(record["spacing"]), shift=record["shift"])
        return np.repeat(d[..., None], 3, axis=-1)
    if seq == "calib":
        return patterns.flat(hp, wp, record["color"])
    if seq == "black":
        return np.zeros((hp, wp, 3), np.float32)
    if seq == "relight":
        if root is None:
            raise SessionError("relight frames need the session folder to find their pattern file")
        return read_pattern(root / record["pattern"], (hp, wp))
    raise SessionError(f"frame {record.get('file')}: no projector pattern for sequence {seq!r}")


def read_pattern(path: str | os.PathLike, projector_shape: tuple[int, int]) -> np.ndarray:
    """A pattern image file as linear projector values ``(Hp, Wp, 3)`` float32: integer images are
    scaled by their type's maximum, grey images repeated over RGB; the size must be the
    projector's and the values finite and non-negative (SessionError naming the file)."""
    if Path(path).is_dir():
        raise SessionError(f"{path}: a directory; a pattern is an image file (PNG, EXR, TIFF, .npy)")
    if not Path(path).is_file():
        raise SessionError(f"{path}: no such pattern file")
    img = images.read_image(path)
    if np.issubdtype(img.dtype, np.integer):
        img = img.astype(np.float32) / np.iinfo(img.dtype).max
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    if img.shape != tuple(projector_shape) + (3,):
        raise SessionError(f"{path}: pattern must be {tuple(projector_shape) + (3,)} (the projector), got {img.shape}")
    if not np.issubdtype(img.dtype, np.floating):
        raise SessionError(f"{path}: pattern of type {img.dtype}; expected an integer or float image")
    if not np.isfinite(img).all():
        raise SessionError(f"{path}: pattern holds NaN or Inf values; expected projector light in [0, 1]")
    if img.min() < 0:
        raise SessionError(
            f"{path}: pattern holds negative values (min {float(img.min()):.3g}); a projector emits light in [0, 1]"
        )
    return img.astype(np.float32)


def enclosing_session(path: str | os.PathLike) -> Path | None:
    """The capture session folder (one holding ``session.json``) that ``path`` is or lies inside,
    or None; ``path`` need not exist."""
    p = Path(os.path.abspath(path))
    for d in (p, *p.parents):
        if (d / "session.json").is_file():
            return d
    return None


def refuse_output_in_session(path: str | os.PathLike, flag: str, *, allow: str | None = None) -> None:
    """An error if the output folder ``path`` (the verb's ``flag``) is or lies inside a capture
    session: a verb's outputs would mix with, or overwrite, the session's frames (its relight/
    captures share names with relit images). ``allow``: a subfolder of the session that a verb
    owns (decode's ``decoded``)."""
    root = enclosing_session(path)
    if root is None:
        return
    p = Path(os.path.abspath(path))
    if allow is not None and (p == root / allow or root / allow in p.parents):
        return
    raise ValueError(
        f"{flag} {path}: inside the capture session {root}; sssjax writes no output into a session "
        f"folder{f' (except its {allow}/)' if allow else ''}, so choose a folder outside it"
    )


def temp_path(root: Path, path: Path) -> Path:
    """A fresh temporary name beside ``path`` (``NAME.partial.EXT``) inside the folder ``root``.

    Refuses a destination whose folder leads outside ``root`` (a planted symlink) and a temporary
    name that is a symlink; the temporary file is created exclusively (``O_EXCL | O_NOFOLLOW``),
    so nothing is ever written through a link."""
    root_r = Path(root).resolve()
    parent = path.parent.resolve()
    if parent != root_r and root_r not in parent.parents:
        raise SessionError(f"{path}: its folder resolves to {parent}, outside {root_r}; refusing to write there")
    tmp = path.with_name(path.stem + ".partial" + path.suffix)
    if tmp.is_symlink():
        raise SessionError(f"{tmp}: is a symbolic link; refusing to write through it")
    if tmp.exists():
        tmp.unlink()  # left by a killed writer
    fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY | getattr(os, "O_NOFOLLOW", 0), 0o644)
    os.close(fd)
    return tmp


class SessionWriter:
    """Crash-safe, resumable writer of a session folder.

    Creating a writer on an existing folder resumes it: ``session.json`` must agree on format,
    camera, projector and rig (object, view, seed, noise, ...; not the sssjax version); a torn
    last ``frames.jsonl`` line is truncated; :meth:`has` tells which
    frames are done (line present and file intact).
    """

    def __init__(self, root: str | os.PathLike, meta: Mapping[str, Any]):
        self.root = Path(root)
        meta = dict(meta)
        meta.setdefault("format", FORMAT)
        meta_path = self.root / "session.json"
        validate_meta(meta, meta_path)
        self.root.mkdir(parents=True, exist_ok=True)
        if meta_path.exists():
            try:
                old = json.loads(meta_path.read_text())
            except ValueError as e:
                raise SessionError(f"{meta_path}: exists but is not valid JSON ({e}); refusing to overwrite") from e

            def rig(m):  # the recorded rig setting (object, view, seed, noise, ...), not the version
                return {k: v for k, v in (m.get("rig") or {}).items() if k != "sssjax"}

            for key in ("format", "camera", "projector", "rig"):
                a, b = (rig(old), rig(meta)) if key == "rig" else (old.get(key), meta.get(key))
                if a != b:
                    raise SessionError(
                        f"{meta_path}: existing session has {key}={a!r}, new one {b!r}; "
                        "refusing to mix two sessions in one folder"
                    )
            self.meta = old
        else:
            self._atomic_text(meta_path, json.dumps(meta, indent=2, sort_keys=True) + "\n")
            self.meta = meta
        self.frames_path = self.root / "frames.jsonl"
        records, good = _read_jsonl(self.frames_path)
        if self.frames_path.exists() and self.frames_path.stat().st_size != good:
            with open(self.frames_path, "r+b") as f:  # drop the torn tail before appending
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())
        self._done = {r["file"]: r for r in records if "file" in r}

    def _atomic_text(self, path: Path, text: str) -> None:
        tmp = temp_path(self.root, path)
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)

    def write_plan(self, records: Iterable[Mapping[str, Any]]) -> None:
        """Write ``plan.jsonl`` (the intended frames) once; an existing plan must be identical."""
        lines = "".join(json.dumps(dict(r), sort_keys=True) + "\n" for r in records)
        path = self.root / "plan.jsonl"
        if path.exists():
            if path.read_text() != lines:
                raise SessionError(
                    f"{path}: an existing plan differs from the new one; refusing to resume "
                    "a different acquisition into this folder"
                )
            return
        self._atomic_text(path, lines)

    def has(self, file: str) -> bool:
        """Whether a frame is done: its line exists and its file is intact (readable)."""
        if file not in self._done:
            return False
        try:
            images.read_image(self.root / file)
        except images.ImageReadError:
            return False
        return True

    def write_frame(self, record: Mapping[str, Any], image: np.ndarray) -> None:
        """Write one frame atomically, then append and fsync its line.

        ``record`` is the frames.jsonl line (``file`` relative to the session). A frame whose line
        already exists with an intact file is an error (no duplicates); one whose file is damaged
        is rewritten and gets no second line.
        """
        record = dict(record)
        validate_record(record, str(self.frames_path))
        rel = record["file"]
        if self.has(rel):
            raise SessionError(f"{self.root / rel}: frame already recorded; refusing to write a duplicate")
        image = np.asarray(image)
        if not np.all(np.isfinite(image)):
            raise SessionError(f"{self.root / rel}: refusing to write a frame with NaN or infinite pixels")
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_path(self.root, path)
        images.write_image(tmp, image)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
        if rel in self._done:
            return  # the line exists; the file was damaged and has been replaced
        with open(self.frames_path, "a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self._done[rel] = record


def quantise(image: np.ndarray, *, black_level: float, white_level: float, bits: int = 16) -> np.ndarray:
    """Normalised linear values -> integer sensor units ``round(x (white - black) + black)``,
    clipped to the container (uint16)."""
    x = np.asarray(image, np.float64) * (white_level - black_level) + black_level
    return np.clip(np.round(x), 0, 2**bits - 1).astype(np.uint16)
