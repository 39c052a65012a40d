"""``sssjax simulate``: acquire a session on the virtual rig and write its ground truth.

It lives in ``hw`` because it acquires through the same runner as a real rig; the library
(``sssjax``) never imports ``hw``, only the CLI front-end does, lazily, for this verb and ``acquire``.

The session is captured through the same runner a real rig uses (:mod:`hw.runner`) with the
virtual backends (:mod:`hw.virtual`), so it is an ordinary ``sssjax-session/1`` folder. Beside
the frames, ``gt/`` holds what only a simulator knows::

    gt/gt.json             what is here, sizes, K, the simulation config, the seed
    gt/correspondence.exr  float32 (x_p, y_p), NaN where the projector does not reach
    gt/lit.png             uint8 255 where the projector reaches the pixel
    gt/mask.png            uint8 255 on the object (lit, not the table): the ideal object mask
    gt/jacobian.exr        float32 |det d pi / d x| (projector px per camera px)
    gt/albedo.exr          float32 RGB
    gt/footprints.npy      float32 (H, W, K, K, 3): each pixel's footprint per unit projector
                           light, before colour cross-talk (docs/design.md's F_x)
    gt/relit/NAME.exr      float32 RGB: splat(F, P(pi(x))) of each relight pattern: what ideal
                           relighting from footprints must reproduce (no ambient, no cross-talk)
    gt/expected/NAME.exr   float32 RGB: the noiseless expected capture of each relight pattern
                           and of the flat calibration frames (``red``, ``green``, ``blue``,
                           ``white``) and the black frame (``black``): projector LUT and response,
                           ambient, cross-talk; normalised camera units, before quantisation. A
                           capture minus the black frame is scored against ``NAME - black``.
    gt/noiseless_frames.npy  (only with ``noiseless_frames=True``) float32 ``(F, H, W, 3)``: the
                           noiseless expected capture of every PSP and dot frame, in the order of
    gt/noiseless_frames.json its list of the frames' session files: what an oracle fit sees
                           (the evaluation's ``oracle`` ceiling, docs/fidelity.md)

Sizes: ``SIZES`` maps a name to a :class:`sssjax.sim.SimConfig`; ``smoke`` runs in seconds.
"""

from __future__ import annotations

import dataclasses
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Iterable, Sequence

import jax
import numpy as np

from hw.runner import Rig, acquire
from hw.virtual import VirtualCamera, VirtualProjector
from sssjax import patterns, plan as plans, sim
from sssjax.io import images
from sssjax.io.ground_truth import read_ground_truth  # noqa: F401  (re-exported: notebooks, tests)
from sssjax.io.session import SessionWriter, pattern_for_record
from sssjax.jobs import check_workers
from sssjax.sim.scene import SimConfig

SIZES: dict[str, dict[str, Any]] = {
    # name: SimConfig overrides and the dot spacing (projector px) that keeps dots >= K camera px
    # apart. The camera sees ~2 px per projector px (projector_density 0.25), like the paper's rig.
    "smoke": dict(config=dict(camera_shape=(64, 64), projector_shape=(48, 48), k=16, grid=128), dot_spacing=10),
    "default": dict(config=dict(camera_shape=(128, 128), projector_shape=(80, 80), k=16, grid=256), dot_spacing=12),
    "large": dict(config=dict(camera_shape=(256, 256), projector_shape=(160, 160), k=32, grid=384), dot_spacing=20),
}

DEFAULT_RELIGHT = ("red_white", "green_white", "gradient")
# The virtual rig's light transports (simulate's ``transport``, config ``sim.transport``).
TRANSPORTS = ("columns", "reciprocal")


def sim_config(size: str = "default", *, cfa: str | None = "RGGB", **overrides: Any) -> tuple[SimConfig, int]:
    """The :class:`SimConfig` and dot spacing of a named size."""
    if size not in SIZES:
        raise ValueError(f"unknown simulation size {size!r}; choose one of {sorted(SIZES)}")
    spec = SIZES[size]
    cfg = SimConfig(**{**spec["config"], **overrides})
    cfg = dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, cfa=cfa))
    return cfg, int(spec["dot_spacing"])


def relight_pattern_images(names: Iterable[str], projector_shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """The named relighting patterns (:func:`sssjax.patterns.relight_test_patterns` and more)."""
    hp, wp = projector_shape
    available = patterns.relight_test_patterns(hp, wp)
    out = {}
    for n in names:
        if n not in available:
            raise ValueError(f"unknown relight pattern {n!r}; choose from {sorted(available)}")
        out[n] = available[n]
    return out


def write_ground_truth(
    out: Path, scene: sim.Scene, config: SimConfig, pattern_images: dict[str, np.ndarray], info: dict[str, Any]
) -> None:
    """Write ``gt/`` (see the module docstring)."""
    gt = out / "gt"
    (gt / "relit").mkdir(parents=True, exist_ok=True)
    (gt / "expected").mkdir(parents=True, exist_ok=True)
    images.write_image(gt / "correspondence.exr", np.asarray(scene.correspondence), channel_names=("x_p", "y_p"))
    images.write_image(gt / "lit.png", (np.asarray(scene.lit) * 255).astype(np.uint8))
    images.write_image(gt / "mask.png", (np.asarray(scene.object_mask) * 255).astype(np.uint8))
    images.write_image(gt / "jacobian.exr", np.asarray(scene.jacobian))
    images.write_image(gt / "albedo.exr", np.asarray(scene.albedo))
    np.save(gt / "footprints.npy", np.asarray(sim.footprints.to_tiles(scene.footprints)))
    proj = VirtualProjector(config)
    if pattern_images:
        names = list(pattern_images)
        stack = np.stack([pattern_images[n] for n in names])
        relit = np.asarray(sim.render_relit(scene, stack))
        for n, r in zip(names, relit):
            images.write_image(gt / "relit" / f"{n}.exr", r)
    flat = {
        name: np.broadcast_to(np.asarray(col, np.float32), tuple(config.projector_shape) + (3,))
        for name, col in patterns.CALIBRATION_COLORS.items()
    }
    flat["black"] = np.zeros(tuple(config.projector_shape) + (3,), np.float32)
    for n, pat in {**pattern_images, **flat}.items():
        proj.show(np.ascontiguousarray(pat))
        expected = np.asarray(sim.render(scene, proj.emitted[None], ambient=config.ambient))[0]
        images.write_image(gt / "expected" / f"{n}.exr", expected)
    (gt / "gt.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")


def session_meta(cfg: SimConfig, *, rig: dict) -> dict:
    """``session.json`` of a virtual-rig session with the simulator's camera, projector and sensor."""
    s = cfg.sensor
    return {
        "format": "sssjax-session/1",
        "camera": {
            "height": cfg.camera_shape[0],
            "width": cfg.camera_shape[1],
            "cfa": s.cfa,
            "black_level": s.black_level,
            "white_level": s.white_level,
        },
        "projector": {"height": cfg.projector_shape[0], "width": cfg.projector_shape[1]},
        "rig": rig,
    }


def config_views(config: Any) -> list[str]:
    """A config's views (``object/view``) in order: training, validation, test, unseen (``config.sim``)."""
    sim_cfg = config.sim
    return list(sim_cfg.train_views) + list(sim_cfg.val_views) + list(sim_cfg.test_views) + list(sim_cfg.unseen_views)


def strided_shifts(spacing: int, stride: int) -> list[tuple[int, int]]:
    """Every ``stride``-th dot shift per axis of a grid of ``spacing`` (``(s_y, s_x)`` pairs)."""
    return [(y, x) for y in range(0, spacing, stride) for x in range(0, spacing, stride)]


def simulate_views(
    config: Any,
    root: str | Path,
    *,
    views: Sequence[str] | None = None,
    noiseless: bool | None = None,
    dot_stride: int | None = None,
    progress: bool = False,
    workers: int = 1,
) -> list[str]:
    """Simulate a config's views (``config.sim``: size, seed, cfa, relight patterns, dot stride)
    into ``root/OBJECT-VIEW`` (resumable); returns the session paths in order.

    ``views``: default :func:`config_views`. ``noiseless``: write the noiseless expected frames (the
    oracle's input) for every view (True), none (False) or, by default, the views the report scores
    (all but the training views). ``dot_stride`` (default ``config.sim.dot_stride``): every n-th
    dot shift per axis (1: the full m x m grid). ``workers``: sessions simulated at once, in
    threads (each session's frames come from its own key: the same sessions for any count)."""
    workers = check_workers(workers, what="sessions simulated at once")
    transport = str(config.sim.get("transport", "columns"))
    if transport not in TRANSPORTS:
        raise ValueError(f"config sim.transport={transport!r}: expected one of {list(TRANSPORTS)}")
    silhouette = config.sim.get("silhouette", False)
    if not isinstance(silhouette, bool):
        raise ValueError(f"config sim.silhouette={silhouette!r}: expected true or false")
    root = Path(root)
    stride = int(config.sim.dot_stride if dot_stride is None else dot_stride)
    m = int(SIZES[str(config.sim.size)]["dot_spacing"])
    shifts = None if stride == 1 else strided_shifts(m, stride)

    def one(v: str) -> str:
        obj, view = v.split("/")
        path = root / f"{obj}-{view}"
        simulate(
            path,
            preset=obj,
            view=view,
            seed=int(config.sim.seed),
            size=str(config.sim.size),
            cfa=config.sim.cfa,
            relight=list(config.sim.relight),
            dot_shifts=shifts,
            progress=progress and workers == 1,  # one bar per session, unless they interleave
            noiseless_frames=(v not in config.sim.train_views) if noiseless is None else noiseless,
            transport=transport,
            silhouette=silhouette,
        )
        if progress and workers > 1:
            print(f"  simulated {path}", flush=True)
        return str(path)

    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(one, config_views(config) if views is None else views))


def simulate(
    out: str | Path,
    *,
    preset: str,
    view: str = "front",
    seed: int = 0,
    size: str = "default",
    cfa: str | None = "RGGB",
    dots: bool = True,
    dot_shifts: Sequence[Sequence[int]] | None = None,
    relight: Iterable[str] = DEFAULT_RELIGHT,
    noise: bool = True,
    progress: bool = True,
    fail_after: int | None = None,
    config: SimConfig | None = None,
    dot_spacing: int | None = None,
    noiseless_frames: bool = False,
    transport: str = "columns",
    silhouette: bool = False,
) -> Path:
    """Acquire a virtual-rig session of ``preset``/``view`` into ``out`` (resumable) plus ``gt/``;
    ``noiseless_frames`` also writes the noiseless expected PSP and dot frames (module docstring).
    ``transport`` (:data:`TRANSPORTS`): ``"columns"``, each pixel's footprint from its own material
    (the rig's default), or ``"reciprocal"``, their symmetric part (``SimConfig.reciprocal``); a
    given ``config`` keeps its own, as it does ``silhouette`` (``SimConfig.silhouette``: the
    subsurface light cut at the object's silhouette)."""
    if preset not in sim.PRESETS:
        raise ValueError(f"unknown object preset {preset!r}; choose one of {sorted(sim.PRESETS)}")
    if view not in sim.VIEWS:
        raise ValueError(f"unknown view {view!r}; choose one of {list(sim.VIEWS)}")
    if transport not in TRANSPORTS:
        raise ValueError(f"transport={transport!r}: expected one of {list(TRANSPORTS)}")
    cfg, spacing = sim_config(size, cfa=cfa, reciprocal=transport == "reciprocal", silhouette=bool(silhouette))
    if config is not None:
        cfg = config
    spacing = dot_spacing or spacing
    out = Path(out)
    key = jax.random.fold_in(jax.random.key(seed), sum(map(ord, preset + "/" + view)))
    k_scene, k_noise = jax.random.split(key)
    scene = sim.build_scene(k_scene, preset, view, cfg)
    relight = list(relight)
    pattern_images = relight_pattern_images(relight, cfg.projector_shape)
    meta = session_meta(
        cfg,
        rig={
            "backend": "virtual",
            "object": preset,
            "view": view,
            "seed": seed,
            "size": size,
            "noise": noise,
            "sssjax": __import__("sssjax").__version__,
            **({"silhouette": True} if cfg.silhouette else {}),
            **({"transport": "reciprocal"} if cfg.reciprocal else {}),
        },
    )
    writer = SessionWriter(out, meta)
    info = {
        "object": preset,
        "view": view,
        "seed": seed,
        "size": size,
        "k": cfg.k,
        "dot_spacing": spacing,
        "config": json.loads(json.dumps(dataclasses.asdict(cfg))),
        "footprint_units": "camera irradiance per unit projector light, before cross-talk",
    }
    if not (out / "gt" / "gt.json").is_file():
        write_ground_truth(out, scene, cfg, pattern_images, info)
    plan = plans.paper_plan(
        cfg.projector_shape, dot_spacing=spacing if dots else None, dot_shifts=dot_shifts, relight=relight
    )
    projector = VirtualProjector(cfg)
    camera = VirtualCamera(scene, projector, cfg, key=k_noise, noise=noise, fail_after=fail_after)
    acquire(Rig(projector, camera), plan, writer, pattern_images=pattern_images, progress=progress)
    if noiseless_frames:
        write_noiseless_frames(out, scene, cfg, [r for r in plan if r["sequence"] in ("psp", "dots")])
    return out


def write_noiseless_frames(
    out: Path, scene: sim.Scene, config: SimConfig, records: list[dict], chunk: int = 16
) -> None:
    """``gt/noiseless_frames.{npy,json}``: the noiseless expected capture of each frame line in
    ``records`` (kept when already written for the same lines)."""
    gt = Path(out) / "gt"
    listing = gt / "noiseless_frames.json"
    files = [r["file"] for r in records]
    if listing.is_file() and json.loads(listing.read_text()).get("files") == files:
        return
    proj = VirtualProjector(config)
    stack = np.zeros((len(records),) + tuple(config.camera_shape) + (3,), np.float32)
    for s in range(0, len(records), chunk):
        emitted = []
        for r in records[s : s + chunk]:
            proj.show(np.ascontiguousarray(pattern_for_record(r, tuple(config.projector_shape))))
            emitted.append(proj.emitted)
        stack[s : s + len(emitted)] = np.asarray(sim.render(scene, np.stack(emitted), ambient=config.ambient))
    tmp = gt / "noiseless_frames.partial.npy"
    np.save(tmp, stack)
    tmp.replace(gt / "noiseless_frames.npy")
    listing.write_text(json.dumps({"files": files}) + "\n")
