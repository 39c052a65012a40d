"""Rig configuration files (YAML): which devices, how they are set up, what was calibrated.

A rig file describes one projector-camera rig; ``experiments/rigs/example_rig.yaml`` documents
every key for the paper's rig (BenQ 1920x1080 DLP projector, FLIR Oryx 10GigE camera) and
``experiments/rigs/virtual.yaml`` is the simulated rig. Top-level sections::

    name:         free text, recorded in sessions
    projector:    backend (pyglet | virtual), width, height, monitor (name or geometry), lut,
                  vsync, flips, display
    camera:       backend (harvesters | pyspin | tethered | virtual), serial, cti, pixel_format,
                  exposure_us, gain_db, trigger (auto | software | free_run), timeout_s,
                  black_level, white_level; tethered cameras: folder, command, width, height, cfa
    virtual:      the simulated scene when the backends are virtual: object, view, seed, size,
                  cfa, noise
    acquisition:  settle_s, retries, black_frames
    plan:         dot_spacing, dot_shifts, relight, p0, steps
    calibration:  written by ``python -m hw.calibrate`` (lut, settle_s, black, latency, ...)

:func:`load_rig_config` validates a file and returns a frozen :class:`RigConfig`; every problem
is a :class:`RigConfigError` naming the file and the dotted key (``camera.exposure_us``).
Unknown keys are errors too (they are usually typos). Relative paths (``lut``, ``folder``,
``cti``) are relative to the rig file's folder. :func:`update_calibration` rewrites only the
``calibration:`` block of a rig file, keeping every other line (and comment) as it was.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

PROJECTOR_BACKENDS = ("pyglet", "virtual")
CAMERA_BACKENDS = ("harvesters", "pyspin", "tethered", "virtual")
TRIGGERS = ("auto", "software", "free_run")
VIRTUAL_SIZES = ("smoke", "default", "large")
CFA_NAMES = ("RGGB", "BGGR", "GRBG", "GBRG")
MAX_PSP_STEPS = 32  # phase steps per period (the paper: 3)
MAX_DOT_SPACING = 256  # dot grid spacing (the paper: 55, so 55 x 55 dot frames)
MAX_BLACK_FRAMES = 1024
SECTIONS = ("name", "projector", "camera", "virtual", "acquisition", "plan", "calibration")

_MISSING = object()


class RigConfigError(ValueError):
    """A rig file is malformed; the message names the file and the key."""


@dataclasses.dataclass(frozen=True)
class ProjectorConfig:
    """How to open the projector. ``monitor_name`` / ``monitor_geometry`` ``(x, y, w, h)``
    choose the display output (see :func:`hw.projector.select_monitor`)."""

    backend: str
    width: int | None = None
    height: int | None = None
    monitor_name: str | None = None
    monitor_geometry: tuple[int, int, int, int] | None = None
    lut: Path | None = None
    vsync: bool = True
    flips: int = 1
    display: str | None = None

    @property
    def shape(self) -> tuple[int, int] | None:
        """``(height, width)`` if both are set."""
        return None if self.height is None or self.width is None else (self.height, self.width)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """How to open and set up the camera (GenICam feature values; ``None`` leaves a feature
    as the camera has it)."""

    backend: str
    serial: str | None = None
    cti: tuple[Path, ...] = ()
    pixel_format: str | None = None
    exposure_us: float | None = None
    gain_db: float | None = None
    trigger: str = "auto"
    timeout_s: float = 5.0
    black_level: float | tuple[float, ...] | None = None
    white_level: float | None = None
    folder: Path | None = None
    command: str | tuple[str, ...] | None = None
    width: int | None = None
    height: int | None = None
    cfa: str | None = None


@dataclasses.dataclass(frozen=True)
class VirtualConfig:
    """The simulated scene of a virtual rig (:func:`hw.simulate.simulate`'s arguments)."""

    object: str = "soap"
    view: str = "front"
    seed: int = 0
    size: str = "smoke"
    cfa: str | None = "RGGB"
    noise: bool = True


@dataclasses.dataclass(frozen=True)
class AcquisitionConfig:
    """Runner settings. ``settle_s`` None means: the calibrated value, else 0.1 s on a real rig."""

    settle_s: float | None = None
    retries: int = 2
    black_frames: int = 32


@dataclasses.dataclass(frozen=True)
class PlanConfig:
    """Plan parameters. ``dot_spacing`` None means the paper's 55 (the simulated size's spacing
    on a virtual rig); ``dot_shifts`` None means all ``m * m`` shifts."""

    dot_spacing: int | None = None
    dot_shifts: tuple[tuple[int, int], ...] | None = None
    relight: tuple[str, ...] = ("red_white", "green_white", "gradient")
    p0: float = 4.0
    steps: int = 3


@dataclasses.dataclass(frozen=True)
class RigConfig:
    """A validated rig file."""

    path: Path | None
    name: str
    projector: ProjectorConfig
    camera: CameraConfig
    virtual: VirtualConfig | None
    acquisition: AcquisitionConfig
    plan: PlanConfig
    calibration: Mapping[str, Any]

    @property
    def is_virtual(self) -> bool:
        return self.camera.backend == "virtual"

    @property
    def lut_path(self) -> Path | None:
        """The projector LUT file: ``projector.lut``, else ``calibration.lut``, else None."""
        if self.projector.lut is not None:
            return self.projector.lut
        lut = self.calibration.get("lut")
        return None if lut is None else _resolve(self.path, lut)

    @property
    def settle_s(self) -> float:
        """Seconds to wait after each pattern change: configured, else calibrated, else a
        safe default (0.1 s on a real rig, 0 on the virtual one)."""
        if self.acquisition.settle_s is not None:
            return self.acquisition.settle_s
        if "settle_s" in self.calibration:
            return float(self.calibration["settle_s"])
        return 0.0 if self.is_virtual else 0.1

    def calibrated_black_level(self, exposure_us: float | None) -> list[float] | None:
        """The black level measured at (within 1 % of) ``exposure_us``, if calibrated."""
        for entry in self.calibration.get("black") or []:
            e = entry.get("exposure_us")
            if (e is None and exposure_us is None) or (
                e is not None
                and exposure_us is not None
                and abs(float(e) - float(exposure_us)) <= 0.01 * abs(float(exposure_us))
            ):
                level = entry["level"]
                return [float(v) for v in (level if isinstance(level, (list, tuple)) else [level])]
        return None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable copy (for the session's ``rig`` metadata)."""

        def conv(v: Any) -> Any:
            if isinstance(v, Path):
                return str(v)
            if isinstance(v, tuple):
                return [conv(x) for x in v]
            if isinstance(v, dict):
                return {k: conv(x) for k, x in v.items()}
            if isinstance(v, list):
                return [conv(x) for x in v]
            return v

        out = {
            f.name: conv(
                dataclasses.asdict(getattr(self, f.name))
                if dataclasses.is_dataclass(getattr(self, f.name))
                else getattr(self, f.name)
            )
            for f in dataclasses.fields(self)
        }
        out["calibration"] = conv(dict(self.calibration))
        return out


def _resolve(base: Path | None, p: str | os.PathLike) -> Path:
    p = Path(os.path.expanduser(str(p)))
    return p if p.is_absolute() or base is None else (base.parent / p)


class _Section:
    """Reads the keys of one mapping, each checked, and refuses unknown ones."""

    def __init__(self, data: Any, where: str, file: str):
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise RigConfigError(f"{file}: {where or 'the file'} must be a mapping of keys, got {type(data).__name__}")
        self.data, self.where, self.file, self.used = dict(data), where, file, set()

    def key(self, k: str) -> str:
        return f"{self.where}.{k}" if self.where else k

    def error(self, k: str, msg: str) -> RigConfigError:
        return RigConfigError(f"{self.file}: {self.key(k)}: {msg}")

    def get(self, k: str, default: Any = _MISSING) -> Any:
        self.used.add(k)
        if self.data.get(k) is not None:
            return self.data[k]
        if default is _MISSING:
            raise self.error(k, "is required")
        return default

    def str_(self, k: str, default: Any = _MISSING, *, choices: Sequence[str] | None = None) -> Any:
        v = self.get(k, default)
        if default is not _MISSING and v is default:
            return v
        if isinstance(v, (int, float)) and not isinstance(v, bool) and choices is None:
            v = str(v)  # serial numbers are often written without quotes
        if not isinstance(v, str):
            raise self.error(k, f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.error(k, f"must be one of {list(choices)}, got {v!r}")
        return v

    def int_(self, k: str, default: Any = _MISSING, *, minimum: int | None = None, maximum: int | None = None) -> Any:
        v = self.get(k, default)
        if default is not _MISSING and v is default:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(k, f"must be an integer, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.error(k, f"must be >= {minimum}, got {v}")
        if maximum is not None and v > maximum:
            raise self.error(k, f"must be <= {maximum}, got {v}")
        return v

    def float_(self, k: str, default: Any = _MISSING, *, minimum: float | None = None, positive: bool = False) -> Any:
        v = self.get(k, default)
        if default is not _MISSING and v is default:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.error(k, f"must be a number, got {v!r}")
        if positive and v <= 0:
            raise self.error(k, f"must be > 0, got {v}")
        if minimum is not None and v < minimum:
            raise self.error(k, f"must be >= {minimum}, got {v}")
        return float(v)

    def bool_(self, k: str, default: Any = _MISSING) -> Any:
        v = self.get(k, default)
        if not isinstance(v, bool):
            raise self.error(k, f"must be true or false, got {v!r}")
        return v

    def section(self, k: str) -> "_Section":
        self.used.add(k)
        return _Section(self.data.get(k), self.key(k), self.file)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.error(unknown[0], f"unknown key (known keys here: {sorted(self.used)})")


def _geometry(sec: _Section, k: str) -> tuple[int, int, int, int] | None:
    v = sec.get(k, None)
    if v is None:
        return None
    from hw.projector import parse_geometry  # light: no pyglet import at module level

    try:
        return parse_geometry(v)
    except ValueError as e:
        raise sec.error(k, str(e)) from None


def _projector(sec: _Section, base: Path | None) -> ProjectorConfig:
    backend = sec.str_("backend", choices=PROJECTOR_BACKENDS)
    mon = sec.get("monitor", None)
    name = geometry = None
    if isinstance(mon, str):
        sec.used.add("monitor")
        name = mon
    elif mon is not None:
        m = sec.section("monitor")
        name = m.str_("name", None)
        geometry = _geometry(m, "geometry")
        m.done()
    lut = sec.str_("lut", None)
    cfg = ProjectorConfig(
        backend=backend,
        width=sec.int_("width", None, minimum=1),
        height=sec.int_("height", None, minimum=1),
        monitor_name=name,
        monitor_geometry=geometry,
        lut=None if lut is None else _resolve(base, lut),
        vsync=sec.bool_("vsync", True),
        flips=sec.int_("flips", 1, minimum=1),
        display=sec.str_("display", None),
    )
    if backend == "pyglet" and cfg.shape is None:
        raise sec.error(
            "width" if cfg.width is None else "height",
            "is required for the pyglet projector (the projector's native resolution)",
        )
    sec.done()
    return cfg


def _black_level(sec: _Section) -> float | tuple[float, ...] | None:
    v = sec.get("black_level", None)
    if v is None:
        return None
    if isinstance(v, (list, tuple)):
        if len(v) != 4 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise sec.error("black_level", f"must be a number or four numbers [R, G1, G2, B], got {v!r}")
        return tuple(float(x) for x in v)
    return sec.float_("black_level", None, minimum=0.0)


def _camera(sec: _Section, base: Path | None) -> CameraConfig:
    backend = sec.str_("backend", choices=CAMERA_BACKENDS)
    cti = sec.get("cti", None)
    if isinstance(cti, str):
        cti = [cti]
    if cti is not None and (not isinstance(cti, list) or not all(isinstance(c, str) for c in cti)):
        raise sec.error("cti", f"must be a path or a list of paths to GenTL producer (.cti) files, got {cti!r}")
    command = sec.get("command", None)
    if isinstance(command, list):
        if not command or not all(isinstance(c, str) for c in command):
            raise sec.error("command", "must be a shell command string or a non-empty list of strings")
        command = tuple(command)
    elif command is not None and not isinstance(command, str):
        raise sec.error("command", f"must be a shell command string or a list of strings, got {command!r}")
    folder = sec.str_("folder", None)
    cfa = sec.str_("cfa", None, choices=CFA_NAMES)
    cfg = CameraConfig(
        backend=backend,
        serial=sec.str_("serial", None),
        cti=tuple(_resolve(base, c) for c in (cti or [])),
        pixel_format=sec.str_("pixel_format", None),
        exposure_us=sec.float_("exposure_us", None, positive=True),
        gain_db=sec.float_("gain_db", None),
        trigger=sec.str_("trigger", "auto", choices=TRIGGERS),
        timeout_s=sec.float_("timeout_s", 5.0, positive=True),
        black_level=_black_level(sec),
        white_level=sec.float_("white_level", None, positive=True),
        folder=None if folder is None else _resolve(base, folder),
        command=command,
        width=sec.int_("width", None, minimum=2),
        height=sec.int_("height", None, minimum=2),
        cfa=cfa,
    )
    if cfg.pixel_format is not None:
        from hw.camera import pixel_format_info

        try:
            pixel_format_info(cfg.pixel_format)
        except ValueError as e:
            raise sec.error("pixel_format", str(e)) from None
    if backend == "tethered":
        if cfg.folder is None:
            raise sec.error("folder", "is required for the tethered camera (where its raw files arrive)")
        if cfg.command is None:
            raise sec.error("command", "is required for the tethered camera (the shell command that takes a shot)")
    sec.done()
    return cfg


def _virtual(sec: _Section) -> VirtualConfig:
    from sssjax.sim.objects import PRESETS, VIEWS

    cfa = sec.get("cfa", "RGGB")
    if cfa is not None and cfa not in CFA_NAMES:
        raise sec.error("cfa", f"must be one of {list(CFA_NAMES)} or null (RGB frames), got {cfa!r}")
    cfg = VirtualConfig(
        object=sec.str_("object", "soap", choices=sorted(PRESETS)),
        view=sec.str_("view", "front", choices=list(VIEWS)),
        seed=sec.int_("seed", 0),
        size=sec.str_("size", "smoke", choices=VIRTUAL_SIZES),
        cfa=cfa,
        noise=sec.bool_("noise", True),
    )
    sec.done()
    return cfg


def _acquisition(sec: _Section) -> AcquisitionConfig:
    cfg = AcquisitionConfig(
        settle_s=sec.float_("settle_s", None, minimum=0.0),
        retries=sec.int_("retries", 2, minimum=0),
        black_frames=sec.int_("black_frames", 32, minimum=0, maximum=MAX_BLACK_FRAMES),
    )
    sec.done()
    return cfg


def _plan(sec: _Section) -> PlanConfig:
    shifts = sec.get("dot_shifts", None)
    if shifts is not None:
        if not isinstance(shifts, list) or not all(
            isinstance(s, (list, tuple))
            and len(s) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) for v in s)
            for s in shifts
        ):
            raise sec.error("dot_shifts", f"must be a list of [sy, sx] integer pairs, got {shifts!r}")
        shifts = tuple((int(a), int(b)) for a, b in shifts)
    relight = sec.get("relight", ["red_white", "green_white", "gradient"])
    if not isinstance(relight, list) or not all(isinstance(r, str) for r in relight):
        raise sec.error("relight", f"must be a list of relight pattern names, got {relight!r}")
    cfg = PlanConfig(
        # Bounds keep a typo from planning hours of frames: the paper's rig uses 55 and 3.
        dot_spacing=sec.int_("dot_spacing", None, minimum=2, maximum=MAX_DOT_SPACING),
        dot_shifts=shifts,
        relight=tuple(relight),
        p0=sec.float_("p0", 4.0, positive=True),
        steps=sec.int_("steps", 3, minimum=3, maximum=MAX_PSP_STEPS),
    )
    if cfg.dot_spacing is not None and cfg.dot_shifts is not None:
        for s in cfg.dot_shifts:
            if not all(0 <= v < cfg.dot_spacing for v in s):
                raise sec.error("dot_shifts", f"shift {list(s)} is outside [0, dot_spacing={cfg.dot_spacing})")
    sec.done()
    return cfg


def _calibration(sec: _Section) -> dict[str, Any]:
    # Free-form (written by hw.calibrate), but the keys the rig reads are checked.
    sec.str_("lut", None)
    sec.float_("settle_s", None, minimum=0.0)
    black = sec.get("black", None)
    if black is not None:
        if not isinstance(black, list) or not all(isinstance(b, Mapping) and "level" in b for b in black):
            raise sec.error("black", "must be a list of {exposure_us, level} entries")
    return dict(sec.data)


def parse_rig_config(data: Any, *, path: str | os.PathLike | None = None) -> RigConfig:
    """Validate a rig configuration mapping (a loaded YAML document). Raises RigConfigError."""
    file = str(path) if path is not None else "<rig config>"
    base = Path(path) if path is not None else None
    top = _Section(data, "", file)
    name = top.str_("name", base.stem if base is not None else "rig")
    projector = _projector(top.section("projector"), base) if "projector" in top.data else None
    if projector is None:
        raise top.error("projector", "is required (a section with at least 'backend')")
    if "camera" not in top.data:
        raise top.error("camera", "is required (a section with at least 'backend')")
    camera = _camera(top.section("camera"), base)
    if (projector.backend == "virtual") != (camera.backend == "virtual"):
        raise top.error(
            "camera.backend" if camera.backend != "virtual" else "projector.backend",
            "the virtual camera renders the virtual projector's light: use both virtual "
            f"backends or neither (projector: {projector.backend}, camera: {camera.backend})",
        )
    virtual = _virtual(top.section("virtual")) if camera.backend == "virtual" else None
    if virtual is None and "virtual" in top.data:
        raise top.error("virtual", "only applies to the virtual backends")
    acquisition = _acquisition(top.section("acquisition"))
    plan = _plan(top.section("plan"))
    calibration = _calibration(top.section("calibration"))
    top.done()
    return RigConfig(
        path=base,
        name=name,
        projector=projector,
        camera=camera,
        virtual=virtual,
        acquisition=acquisition,
        plan=plan,
        calibration=calibration,
    )


def load_rig_config(path: str | os.PathLike) -> RigConfig:
    """Read and validate a rig YAML file."""
    path = Path(path)
    if not path.is_file():
        raise RigConfigError(f"{path}: rig file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise RigConfigError(f"{path}: not valid YAML ({e})") from None
    return parse_rig_config(data, path=path)


_TOP_KEY = re.compile(r"^calibration\s*:")


def update_calibration(path: str | os.PathLike, updates: Mapping[str, Any]) -> RigConfig:
    """Merge ``updates`` into the rig file's ``calibration:`` block and rewrite only that block
    (atomically); the rest of the file, comments included, is kept byte for byte. Returns the
    re-validated config."""
    path = Path(path)
    old = load_rig_config(path)
    merged = {**dict(old.calibration), **_plain(dict(updates))}
    lines = path.read_text().splitlines(keepends=True)
    block = (
        "# Written by `python -m hw.calibrate`; edit or delete to recalibrate.\n"
        if not any(_TOP_KEY.match(l) for l in lines)
        else ""
    )
    block += yaml.safe_dump({"calibration": merged}, sort_keys=False, default_flow_style=None, width=100)
    start = next((i for i, l in enumerate(lines) if _TOP_KEY.match(l)), None)
    if start is None:
        text = "".join(lines)
        text = text + ("" if not text or text.endswith("\n") else "\n") + "\n" + block
    else:
        end = next(
            (j for j in range(start + 1, len(lines)) if lines[j].strip() and not lines[j][0].isspace()), len(lines)
        )
        text = "".join(lines[:start]) + block + "".join(lines[end:])
    parse_rig_config(yaml.safe_load(text), path=path)  # never write a file that does not load
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    os.replace(tmp, path)
    return load_rig_config(path)


def _plain(v: Any) -> Any:
    """NumPy scalars/arrays and tuples -> plain YAML-safe Python values."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    if hasattr(v, "tolist"):
        return _plain(v.tolist())
    if isinstance(v, float):
        return float(f"{v:.6g}")
    return v


def relative_to_rig(config: RigConfig, path: Path) -> str:
    """``path`` written relative to the rig file's folder when it lies inside it."""
    if config.path is None:
        return str(path)
    try:
        return str(Path(path).resolve().relative_to(config.path.resolve().parent))
    except ValueError:
        return str(path)
