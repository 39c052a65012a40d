"""``sssjax acquire``: capture a session on a rig described by a rig file (real or virtual).

:func:`run_acquire` loads the rig file (:mod:`hw.rigconfig`), opens the devices it names
(:func:`open_rig`: projector and camera backends, the camera wrapped in
:class:`hw.camera.CheckedCamera`), builds the plan, checks that the disk can hold what is left
to capture, and runs the resumable runner (:func:`hw.runner.acquire`, progress with an ETA).
Rerunning the same command resumes: finished frames are kept, the rest are captured; resuming
with a rig whose exposure, gain, pixel format, LUT or scene differs is refused.

Plans (:data:`PLANS`, from :func:`sssjax.plan.paper_plan`):

- ``paper``: black frames, R/G/B/W calibration, PSP (54 frames on the paper's projector), the
  full dot grid (m = 55: 3025 frames; on a virtual rig the simulated size's spacing), relight
  captures (red_white, green_white, gradient);
- ``view``: the paper plan without the dot grid (black, calibration, PSP, relight captures): a
  view to relight, with its colour matrix and captures to compare against;
- ``psp``: PSP only (a scan);
- ``quick``: one black frame, calibration, PSP, four dot shifts ``(0|m/2, 0|m/2)`` and the first
  relight pattern: a minutes-long check that the rig and the pipeline work end to end.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.metadata
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from hw.camera import CheckedCamera
from hw.devices import Frame
from hw.rigconfig import RigConfig, RigConfigError, load_rig_config
from hw.runner import AcquisitionAborted, Rig, acquire
from sssjax.io.space import DiskSpaceError, check_space

PLANS = ("paper", "view", "psp", "quick")
PAPER_DOT_SPACING = 55
MARGIN_FRACTION = 0.10
MARGIN_BYTES = 64 * 2**20


@dataclasses.dataclass(frozen=True)
class AcquireResult:
    """What :func:`run_acquire` did: the session folder, frames captured now and in all, and
    the frame checks' counts (``stale``, ``dropped``, ``incomplete`` frames that were retried)."""

    session: Path
    captured: int
    total: int
    checks: Mapping[str, int]


# -- plans ----------------------------------------------------------------------------------


def quick_shifts(spacing: int) -> list[tuple[int, int]]:
    """Four dot shifts spread over the cell: ``(0|m/2, 0|m/2)``."""
    h = spacing // 2
    return [(0, 0), (0, h), (h, 0), (h, h)]


def build_plan(
    name: str, config: RigConfig, projector_shape: tuple[int, int], *, default_spacing: int = PAPER_DOT_SPACING
) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
    """The plan records and relight pattern images of plan ``name`` (:data:`PLANS`)."""
    from sssjax import patterns, plan as plans

    if name not in PLANS:
        raise ValueError(f"unknown plan {name!r}; choose one of {list(PLANS)}")
    p = config.plan
    spacing = p.dot_spacing or default_spacing
    available = patterns.relight_test_patterns(*projector_shape)
    unknown = [r for r in p.relight if r not in available]
    if unknown:
        raise RigConfigError(
            f"{config.path}: plan.relight: unknown pattern(s) {unknown}; choose from {sorted(available)}"
        )
    if name == "psp":
        return plans.psp_records(projector_shape, p0=p.p0, steps=p.steps), {}
    if name == "quick":
        relight = list(p.relight[:1])
        plan = plans.paper_plan(
            projector_shape,
            dot_spacing=spacing,
            dot_shifts=quick_shifts(spacing),
            relight=relight,
            p0=p.p0,
            steps=p.steps,
            black=1,
        )
    else:
        relight = list(p.relight)
        plan = plans.paper_plan(
            projector_shape,
            dot_spacing=None if name == "view" else spacing,
            dot_shifts=p.dot_shifts,
            relight=relight,
            p0=p.p0,
            steps=p.steps,
            black=config.acquisition.black_frames,
        )
    return plan, {n: available[n] for n in relight}


# -- disk space -----------------------------------------------------------------------------


def frame_bytes(camera_meta: Mapping[str, Any]) -> int:
    """Bytes of one uncompressed 16-bit frame (a mosaic, or RGB when ``cfa`` is null)."""
    channels = 1 if camera_meta.get("cfa") else 3
    return int(camera_meta["height"]) * int(camera_meta["width"]) * channels * 2


def check_disk_space(
    out: str | Path, needed_bytes: int, *, margin_fraction: float = MARGIN_FRACTION, margin_bytes: int = MARGIN_BYTES
) -> int:
    """Raise :class:`DiskSpaceError` unless the disk of ``out`` has ``needed_bytes`` plus a
    margin free (:func:`sssjax.io.space.check_space`). Returns the free bytes."""
    return check_space(
        out,
        needed_bytes,
        what="the frames still to capture",
        margin_fraction=margin_fraction,
        margin_bytes=margin_bytes,
    )


# -- opening a rig --------------------------------------------------------------------------


class _DeviceIds:
    """Gives a virtual camera device-like frame ids (a capture counter) for CheckedCamera;
    the virtual camera's own ``frame_id`` is the plan index, which repeats on a retry."""

    def __init__(self, camera: Any):
        self.camera, self.count = camera, 0

    def __getattr__(self, name: str) -> Any:
        if name == "camera":
            raise AttributeError(name)
        return getattr(self.camera, name)

    def capture(self, *, index: int) -> Frame:
        frame = self.camera.capture(index=index)
        self.count += 1
        return Frame(frame.image, {**frame.metadata, "plan_index": index, "frame_id": self.count, "discarded": 0})

    def close(self) -> None:
        self.camera.close()


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _lut_meta(lut: np.ndarray | None, source: str) -> dict[str, Any]:
    if lut is None:
        return {"source": source}
    arr = np.ascontiguousarray(lut, np.uint8)
    return {"source": source, "size": int(arr.shape[0]), "sha256": hashlib.sha256(arr.tobytes()).hexdigest()}


def _projector_shape(config: RigConfig) -> tuple[int, int]:
    if config.is_virtual:
        from hw.simulate import sim_config

        cfg, _ = sim_config(config.virtual.size, cfa=config.virtual.cfa)
        shape = tuple(cfg.projector_shape)
        if config.projector.shape is not None and config.projector.shape != shape:
            raise RigConfigError(
                f"{config.path}: projector.height/width {config.projector.shape} differ from the "
                f"virtual size {config.virtual.size!r} projector {shape}; leave them out"
            )
        return shape  # type: ignore[return-value]
    return config.projector.shape  # type: ignore[return-value]


def _open_virtual(config: RigConfig, lut: np.ndarray | None) -> tuple[Any, Any, dict[str, Any], dict[str, Any]]:
    import jax

    from hw.virtual import VirtualCamera, VirtualProjector
    from sssjax import sim
    from hw.simulate import sim_config

    v = config.virtual
    cfg, spacing = sim_config(v.size, cfa=v.cfa)
    # The same keys as hw.simulate.simulate: a virtual rig session equals `sssjax simulate`'s.
    key = jax.random.fold_in(jax.random.key(v.seed), sum(map(ord, v.object + "/" + v.view)))
    k_scene, k_noise = jax.random.split(key)
    scene = sim.build_scene(k_scene, v.object, v.view, cfg)
    projector = VirtualProjector(cfg, lut=lut)
    camera = VirtualCamera(scene, projector, cfg, key=k_noise, noise=v.noise)
    s = cfg.sensor
    cam_meta = {
        "height": cfg.camera_shape[0],
        "width": cfg.camera_shape[1],
        "cfa": s.cfa,
        "black_level": s.black_level,
        "white_level": s.white_level,
    }
    rig_meta = {
        "virtual": dataclasses.asdict(v),
        "dot_spacing_default": spacing,
        "camera_settings": {"exposure": s.exposure, "bits": s.bits},
    }
    return projector, _DeviceIds(camera), cam_meta, rig_meta


def _open_camera(config: RigConfig) -> Any:
    c = config.camera
    if c.backend == "harvesters":
        from hw.camera import HarvestersCamera

        return HarvestersCamera.open(
            cti=list(c.cti) or None,
            serial=c.serial,
            pixel_format=c.pixel_format,
            exposure_us=c.exposure_us,
            gain_db=c.gain_db,
            trigger=c.trigger,
            timeout_s=c.timeout_s,
        )
    if c.backend == "pyspin":
        from hw.camera import PySpinCamera

        return PySpinCamera(
            serial=c.serial,
            pixel_format=c.pixel_format,
            exposure_us=c.exposure_us,
            gain_db=c.gain_db,
            timeout_s=c.timeout_s,
        )
    if c.backend == "tethered":
        from hw.camera import TetheredRawCamera

        cam = TetheredRawCamera(c.folder, c.command, timeout_s=c.timeout_s)
        if c.width is None or c.height is None or c.cfa is None or c.white_level is None:
            cam.probe()  # learn size, CFA and levels from one shot
        return cam
    raise RigConfigError(f"{config.path}: camera.backend: {c.backend!r} is not a real camera backend")


def _real_camera_meta(config: RigConfig, camera: Any, *, require_black_level: bool) -> dict[str, Any]:
    c = config.camera
    shape = tuple(camera.shape) if camera.shape is not None else (c.height, c.width)
    cfa = getattr(camera, "cfa", None) or c.cfa
    for key, want, got in (("height", c.height, shape[0]), ("width", c.width, shape[1])):
        if want is not None and want != got:
            raise RigConfigError(f"{config.path}: camera.{key}: rig file says {want}, the camera delivers {got}")
    if c.cfa is not None and cfa != c.cfa:
        raise RigConfigError(f"{config.path}: camera.cfa: rig file says {c.cfa}, the camera delivers {cfa}")
    white = c.white_level if c.white_level is not None else getattr(camera, "white_level", None)
    if white is None:
        raise RigConfigError(f"{config.path}: camera.white_level: the camera does not report it; set it")
    black: Any = c.black_level
    if black is None:
        black = config.calibrated_black_level(getattr(camera, "exposure_us", None))
    if black is None and getattr(camera, "black_level", None) is not None:
        black = list(camera.black_level)  # raw files carry theirs
    if black is None:
        if require_black_level:
            raise RigConfigError(
                f"{config.path}: camera.black_level: not set, and no black frames were calibrated at exposure "
                f"{getattr(camera, 'exposure_us', None)} µs; run `python -m hw.calibrate --rig {config.path} "
                "--steps black` (lens capped) or set camera.black_level"
            )
        black = 0.0
    if isinstance(black, (list, tuple)):
        black = [float(b) for b in black]
        if cfa is None or len(black) != 4:
            black = float(np.mean(black))
    return {
        "height": int(shape[0]),
        "width": int(shape[1]),
        "cfa": cfa,
        "black_level": black,
        "white_level": float(white),
    }


def open_rig(
    config: RigConfig, *, identity_lut: bool = False, require_black_level: bool = True
) -> tuple[Rig, dict[str, Any]]:
    """Open the devices of a rig config. Returns the :class:`hw.runner.Rig` (camera wrapped in
    :class:`~hw.camera.CheckedCamera`) and the ``session.json`` metadata it produces.

    ``identity_lut`` shows raw display values (for measuring the projector's response).
    """
    from hw.projector import identity_lut as identity, load_lut

    if identity_lut:
        lut, lut_source = identity(256), "identity (calibration)"
    elif config.lut_path is not None:
        lut, lut_source = load_lut(config.lut_path), str(config.lut_path.name)
    else:
        lut, lut_source = None, "virtual exact inverse" if config.is_virtual else "identity (uncalibrated)"
    projector = camera = None
    try:
        shape = _projector_shape(config)
        if config.is_virtual:
            projector, raw_camera, cam_meta, extra = _open_virtual(config, lut)
            projector_info = {"backend": "virtual"}
        else:
            from hw.projector import PygletProjector

            p = config.projector
            projector = PygletProjector(
                shape,
                name=p.monitor_name,
                geometry=p.monitor_geometry,
                lut=lut,
                vsync=p.vsync,
                flips=p.flips,
                display=p.display,
            )
            projector_info = projector.info()
            raw_camera = _open_camera(config)
            cam_meta = _real_camera_meta(config, raw_camera, require_black_level=require_black_level)
            extra = {
                "camera_settings": dict(getattr(raw_camera, "settings", {})),
                "camera_unsupported": list(getattr(raw_camera, "unsupported", [])),
                "camera_device": dict(getattr(raw_camera, "device", {})),
            }
        want = (
            (cam_meta["height"], cam_meta["width"]) if cam_meta["cfa"] else (cam_meta["height"], cam_meta["width"], 3)
        )
        camera = CheckedCamera(raw_camera, shape=want)
        if lut is None and config.is_virtual:
            lut = np.asarray(projector.lut)
        rig = Rig(projector, camera, settle_s=config.settle_s)
    except BaseException:
        for dev in (camera, projector):
            if dev is not None:
                try:
                    dev.close()
                except Exception:
                    pass
        raise
    rig_meta = {
        "name": config.name,
        "backend": {"projector": config.projector.backend, "camera": config.camera.backend},
        "rig_file": config.path.name if config.path is not None else None,
        "rig_sha256": hashlib.sha256(config.path.read_bytes()).hexdigest() if config.path is not None else None,
        "config": config.to_dict(),
        "projector_info": projector_info,
        "lut": _lut_meta(lut, lut_source),
        "settle_s": config.settle_s,
        "retries": config.acquisition.retries,
        "calibration": json.loads(json.dumps(dict(config.calibration), default=str)),
        "versions": {
            "sssjax": __import__("sssjax").__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
            "harvesters": _version("harvesters"),
            "pyglet": _version("pyglet"),
        },
        **extra,
    }
    meta = {
        "format": "sssjax-session/1",
        "camera": cam_meta,
        "projector": {"height": int(shape[0]), "width": int(shape[1])},
        "rig": rig_meta,
    }
    return rig, meta


# -- resuming -------------------------------------------------------------------------------


def _setup_keys(meta: Mapping[str, Any]) -> dict[str, Any]:
    """What must not change between the runs of one session (frames must be comparable)."""
    rig = meta.get("rig") or {}
    settings = rig.get("camera_settings") or {}
    return {
        "backend": rig.get("backend"),
        "virtual": rig.get("virtual"),
        "lut.sha256": (rig.get("lut") or {}).get("sha256"),
        **{
            f"camera_settings.{k}": settings.get(k)
            for k in ("PixelFormat", "ExposureTime", "ExposureTimeAbs", "Gain", "exposure", "bits")
        },
    }


def _check_resume(out: Path, new_meta: Mapping[str, Any]) -> None:
    path = out / "session.json"
    try:
        old = json.loads(path.read_text())
    except ValueError:
        return  # SessionWriter reports the broken file
    a, b = _setup_keys(old), _setup_keys(new_meta)
    for k in a:
        if a[k] != b[k]:
            raise RigConfigError(
                f"{path}: the session was captured with rig {k}={a[k]!r}, the rig now gives "
                f"{b[k]!r}; resuming would mix two setups (restore it, or use a new --out)"
            )


def _done_files(out: Path) -> set[str]:
    path = out / "frames.jsonl"
    if not path.is_file():
        return set()
    done = set()
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a torn last line
        if isinstance(rec, dict) and "file" in rec:
            done.add(rec["file"])
    return done


# -- the job --------------------------------------------------------------------------------


def run_acquire(
    rig_path: str | Path, plan_name: str, out: str | Path, *, resume: bool = True, progress: bool = True
) -> AcquireResult:
    """Capture plan ``plan_name`` on the rig of ``rig_path`` into the session folder ``out``.

    Raises :class:`~hw.rigconfig.RigConfigError` (bad rig file), ValueError (unknown plan),
    FileExistsError (``out`` holds a session and ``resume`` is False), :class:`DiskSpaceError`,
    and :class:`~hw.runner.AcquisitionAborted` (the session stays resumable: run it again).
    """
    from sssjax.io.session import SessionWriter

    config = load_rig_config(rig_path)
    if plan_name not in PLANS:
        raise ValueError(f"unknown plan {plan_name!r}; choose one of {list(PLANS)}")
    out = Path(out)
    if (out / "session.json").exists() and not resume:
        raise FileExistsError(f"{out} already holds a session; resume it (the default) or choose another --out")
    shape = _projector_shape(config)
    default_spacing = PAPER_DOT_SPACING
    if config.is_virtual:
        from hw.simulate import sim_config

        default_spacing = sim_config(config.virtual.size)[1]
    plan, pattern_images = build_plan(plan_name, config, shape, default_spacing=default_spacing)
    rig, meta = open_rig(config)
    meta["rig"]["plan"] = plan_name
    try:
        if (out / "session.json").exists():
            _check_resume(out, meta)
        done = _done_files(out)
        todo = sum(1 for r in plan if r["file"] not in done)
        hp, wp = shape
        needed = todo * frame_bytes(meta["camera"]) + len(pattern_images) * hp * wp * 3 * 4
        check_disk_space(out, needed)
        writer = SessionWriter(out, meta)
        t0 = time.monotonic()
        captured = acquire(
            rig, plan, writer, pattern_images=pattern_images, retries=config.acquisition.retries, progress=progress
        )
        checks = {k: v for k, v in rig.camera.stats.items()} if isinstance(rig.camera, CheckedCamera) else {}
        checks["seconds"] = round(time.monotonic() - t0, 3)
    finally:
        rig.close()
    return AcquireResult(out, captured, len(plan), checks)


def _run_from_args(args: argparse.Namespace) -> None:
    try:
        res = run_acquire(args.rig, args.plan, args.out, resume=not args.no_resume, progress=not args.no_progress)
    except AcquisitionAborted as e:
        raise SystemExit(f"sssjax acquire: stopped: {e}\nrerun the same command to resume") from None
    except (
        RigConfigError,
        DiskSpaceError,
        FileExistsError,
        FileNotFoundError,
        ValueError,
        ImportError,
        RuntimeError,
    ) as e:
        raise SystemExit(f"sssjax acquire: error: {e}") from None
    retried = {k: v for k, v in res.checks.items() if k in ("stale", "dropped", "incomplete") and v}
    print(
        f"acquired {res.captured} frames now, {res.total} in the plan -> {res.session}"
        + (f" (retried: {retried})" if retried else "")
    )


def add_acquire_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``acquire`` verb to an argparse subparsers object (``sssjax acquire --rig R
    --plan P --out DIR``); its ``func`` default runs :func:`run_acquire`."""
    p = subparsers.add_parser(
        "acquire", help="capture a session on a real or virtual rig (resumable)", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--rig", required=True, help="rig YAML file (see experiments/rigs/example_rig.yaml)")
    p.add_argument("--plan", default="paper", choices=PLANS, help="what to capture (default: paper)")
    p.add_argument("--out", required=True, help="session folder to create or resume")
    p.add_argument("--no-resume", action="store_true", help="refuse to continue an existing session")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_from_args)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hw.acquire ...``: the acquire verb on its own."""
    parser = argparse.ArgumentParser(prog="python -m hw.acquire")
    sub = parser.add_subparsers(dest="verb", required=True)
    add_acquire_parser(sub)
    args = parser.parse_args(["acquire", *(argv if argv is not None else sys.argv[1:])])
    args.func(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
