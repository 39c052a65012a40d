"""The main job on captures sssjax did not render: Mitsuba 3 scenes (hw/mitsuba_rig.py).

    python experiments/mitsuba_scenes.py                    # render, decode, extract, train, evaluate
    python experiments/mitsuba_scenes.py --render-only      # the sessions only (resumable)
    python experiments/mitsuba_scenes.py --smoke            # 32 spp, no gloss, the smoke config

Views and their roles (scenes in ``hw.mitsuba_rig.SCENES``): training ``pair/front`` and
``duo/front``; validation ``duo/side`` (every default is chosen on it); test ``pair/back`` (a
held-out view of trained objects), ``trio/front`` (held-out objects: a ketchup blob and a skin2
soap, neither shape-medium pair trained on) and ``gloss/front`` (trio with the soap behind a
rough dielectric boundary: highlights, and the renderer's hardest case). Each
session is rendered at the virtual rig's ``smoke`` size (64 x 64 camera, 48 x 48 projector,
K = 16) with dot spacing 12, not the smoke size's 10 (dots 10 projector px apart land only 15.4
camera px apart on the object sides that face the projector, less than K), ``--spp`` samples per
pixel per capture. With ``--paths common`` (the default) every render of a view traces the same
light paths: a capture's only noise is the camera's, ``gt/expected`` is exact, and the scored
views (validation and test) get every dot shift and their noiseless PSP and dot frames, so the
report has the ``light_transport`` baseline and the ``oracle`` ceiling; the training views keep
every second dot shift per axis. ``--paths independent`` draws every render's own paths (Monte
Carlo noise in each capture, every second shift everywhere, ``--truth-spp`` for ``gt/expected``).
Common-path renders are kept in ``--render-cache`` (default ``OUT/render-cache``): a run of the
same scenes with another sensor (``--rgb``: no mosaic, the same light transport) renders nothing.
The pipeline is the demo's (``sssjax.jobs.pipeline``) with the base config; the report lands in
``OUT/report`` with the truth columns (noise floor, every method against the expected capture).
docs/fidelity.md ("Physically based captures") has the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

DOT_SPACING = 12
ROLES = {
    "pair/front": "train",
    "duo/front": "train",
    "duo/side": "validation",
    "pair/back": "heldout_view",
    "trio/front": "heldout_object",
    "gloss/front": "heldout_object",
}


def get_config(smoke: bool = False):
    import common

    c = common.get_base_config(smoke=smoke)
    c.sim.size = "smoke"  # 64 x 64 camera (docs/fidelity.md has the rendering cost)
    c.sim.dot_stride = 2
    c.relight.light_frames = "psp"
    return c


def smoke_roles() -> dict[str, str]:
    """The smoke run's views: all but ``gloss``, whose rough-dielectric soap decodes to an empty
    object mask below about 256 spp."""
    return {v: r for v, r in ROLES.items() if not v.startswith("gloss/")}


def render(
    out: Path,
    *,
    spp: int,
    truth_spp: int,
    relight,
    progress: bool = True,
    pixels: str = "bilinear",
    roles: dict[str, str] | None = None,
    paths: str = "common",
    cfa: str | None = "RGGB",
    render_cache: Path | None = None,
    spacing: int = DOT_SPACING,
    scored_stride: int = 1,
    table: float | None = None,
) -> list[str]:
    from hw.mitsuba_rig import simulate_mitsuba
    from hw.simulate import strided_shifts

    made = []
    roles = ROLES if roles is None else roles
    for v in roles:
        scene, view = v.split("/")
        scored = roles[v] != "train"
        t = time.time()
        path = out / "sessions" / f"{scene}-{view}"
        simulate_mitsuba(
            path,
            scene=scene,
            view=view,
            size="smoke",
            dot_spacing=spacing,
            dot_shifts=strided_shifts(spacing, scored_stride if scored and paths == "common" else 2),
            relight=relight,
            spp=spp,
            truth_spp=truth_spp,
            progress=progress,
            projector_pixels=pixels,
            paths=paths,
            noiseless_frames=scored and paths == "common",
            cfa=cfa,
            table=table,
            render_cache=render_cache if paths == "common" else None,
        )
        print(f"  {v}: {time.time() - t:.0f} s -> {path}", flush=True)
        made.append(str(path))
    return made


def box_pixel_table(out: Path) -> str:
    """Where bilinear projector sampling loses dB: on the lit table around the objects (diffuse,
    direct light only, away from the objects' spill), each relight pattern's expected capture
    against the white one times the pattern sampled at the true correspondence, bilinearly
    (:func:`sssjax.splat.sample_projector`) and as box pixels averaged over the camera pixel
    (:func:`sssjax.splat.sample_projector_box`, extent ``sqrt|det J|`` of the true correspondence)."""
    import cv2
    import jax.numpy as jnp
    import numpy as np

    from sssjax import patterns
    from sssjax.io.ground_truth import read_ground_truth
    from sssjax.splat import pixel_extent, sample_projector, sample_projector_box

    rows = ["| view | pattern | table px | bilinear (dB) | box (dB) |", "|---|---|---|---|---|"]
    for v in ROLES:
        gt = read_ground_truth(out / "sessions" / v.replace("/", "-"))
        corr, lit, obj = gt["correspondence"], gt["lit"], gt["mask"]
        ext = pixel_extent(corr, lit)
        near = cv2.dilate(obj.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        table = lit & ~near
        e = gt["expected"]
        white = e["white"] - e["black"]
        hp, wp = gt["info"]["config"]["projector_shape"]
        pats = patterns.relight_test_patterns(hp, wp)
        for n in [k for k in e if k in pats]:
            want = (e[n] - e["black"])[table]
            peak = float(np.percentile(want, 99.5))
            db = []
            for w in (
                sample_projector(jnp.asarray(pats[n]), jnp.asarray(corr)),
                sample_projector_box(jnp.asarray(pats[n]), jnp.asarray(corr), jnp.asarray(ext)),
            ):
                err = (white * np.asarray(w))[table] - want
                db.append(10 * np.log10(peak**2 / np.mean(err**2)))
            rows.append(f"| {v} | {n} | {int(table.sum())} | {db[0]:.2f} | {db[1]:.2f} |")
    return "\n".join(rows) + "\n"


def mask_table(out: Path, view: str = "duo/side") -> str:
    """The decoded object mask against ``gt/mask`` on ``view`` (the validation view) for the
    defaults and for global-fraction floors: what ``hw.mitsuba_rig.LIT_TABLE_MASK`` was chosen by."""

    from sssjax.io import images
    from sssjax.io.session import RawPipeline, Session
    from sssjax.jobs.decode import DecodeConfig, decode_session
    from sssjax.mask import MaskConfig

    root = out / "sessions" / view.replace("/", "-")
    s = Session(root, pipeline=RawPipeline(demosaic="malvar2004"))
    gm = images.read_image(root / "gt" / "mask.png") > 127
    rows = ["| mask settings | IoU | table in mask | object missed |", "|---|---|---|---|"]
    variants = [("defaults", MaskConfig())] + [
        (f"global >= {g}, light >= {lf} x p99, 2 components",
         MaskConfig(min_global_fraction=g, light_fraction=lf, keep_components=2))
        for lf in (0.4, 0.1)
        for g in (0.1, 0.15, 0.2, 0.25)
    ]  # fmt: skip
    for label, cfg in variants:
        m = decode_session(s, DecodeConfig(mask=cfg), cache=False).object_mask
        iou = (m & gm).sum() / (m | gm).sum()
        rows.append(
            f"| {label} | {iou:.3f} | {(m & ~gm).sum() / max(m.sum(), 1):.3f} | {(gm & ~m).sum() / gm.sum():.3f} |"
        )
    return "\n".join(rows) + "\n"


def footprint_k_table(out: Path, views=("pair/front", "duo/front", "trio/front"), spp: int = 1024) -> str:
    """How much of a footprint a K x K tile holds: one projector pixel lit at the centre of each
    object (a connected part of ``gt/mask``), rendered at ``spp``; the share of the image's light
    per channel inside a K x K window centred on it, K = 16, 24, 32."""
    import cv2
    import numpy as np

    from hw import mitsuba_rig as mr

    rows = ["| view | object (medium) | K = 16 (R, G, B) | K = 24 | K = 32 |", "|---|---|---|---|---|"]
    for v in views:
        root = out / "sessions" / v.replace("/", "-")
        info = json.loads((root / "gt" / "gt.json").read_text())
        spec = mr.MitsubaScene.from_dict(info["scene"])
        cfg = info["config"]
        r = mr.MitsubaRenderer(
            spec, sorted((root / "gt" / "scene").glob("*.ply")), cfg["camera_shape"], cfg["projector_shape"]
        )
        hits = r.first_hits()
        n, lab = cv2.connectedComponents(hits["mask"].astype(np.uint8))
        for i in range(1, n):
            ys, xs = np.nonzero(lab == i)
            if len(ys) < 50:
                continue
            cy, cx = int(np.median(ys)), int(np.median(xs))
            xp, yp = np.round(hits["correspondence"][cy, cx]).astype(int)
            img = np.zeros(tuple(cfg["projector_shape"]) + (3,), np.float32)
            img[yp, xp] = 1.0
            light = r.render(img, spp=spp, seed=5)
            total = light.sum((0, 1))
            shares = []
            for k in (16, 24, 32):
                win = light[max(cy - k // 2, 0) : cy + k - k // 2, max(cx - k // 2, 0) : cx + k - k // 2]
                shares.append(", ".join(f"{x:.3f}" for x in win.sum((0, 1)) / total))
            x, y = cx, cy
            obj = min(range(len(spec.objects)), key=lambda j: _distance_to(spec.objects[j], info, x, y))
            rows.append(
                f"| {v} | {spec.objects[obj].shape} ({spec.objects[obj].medium}) | " + " | ".join(shares) + " |"
            )
    return "\n".join(rows) + "\n"


def floor_table(out: Path, *, key: int = 0) -> str:
    """Where a single capture's dB go, per view and test pattern, inside ``gt/mask`` where the
    expected capture does not saturate the sensor (a clipped pixel is the same error in every
    column; ``clipped px`` counts them). Columns: the session's capture itself (``capture``:
    noise, 12 bits, RGGB, demosaiced by the session's raw pipeline) against ``gt/expected``; and
    ``gt/expected`` exposed again by the same sensor with its noise only (an RGB sensor: ``sensor
    noise``) and with its mosaic only (noiseless, RGGB, demosaiced: ``demosaic``). With common
    paths ``gt/expected`` is the captures' own expected value, so the last two add up (as MSEs) to
    the first."""
    import cv2
    import jax
    import numpy as np

    from sssjax import raw, sim
    from sssjax.io.ground_truth import read_ground_truth
    from sssjax.io.session import Session
    from sssjax.jobs.evaluate import relit_metrics
    from sssjax.sim.sensor import SensorModel

    rows = [
        "| view | pattern | clipped px | capture (dB) | sensor noise (dB) | demosaic (dB) |",
        "|---|---|---|---|---|---|",
    ]
    for v in ROLES:
        root = out / "sessions" / v.replace("/", "-")
        if not (root / "gt" / "gt.json").is_file():
            continue
        gt, s = read_ground_truth(root), Session(root)
        sensor = SensorModel(**gt["info"]["config"]["sensor"])
        rgb = dataclasses.replace(sensor, cfa=None)
        scale = (sensor.white_level - sensor.black_level) * sensor.exposure

        def exposed(img, sensor_, noise, i):
            dn = np.asarray(
                sim.expose(jax.random.fold_in(jax.random.key(key), i), img, sensor_, noise=noise), np.float32
            )
            if sensor_.cfa is None:
                return (dn - sensor_.black_level) / scale
            return np.asarray(raw.preprocess_mosaic(dn, cfa=sensor_.cfa, black_level=sensor_.black_level,
                                                    white_level=sensor_.white_level, median_size=s.pipeline.median_size,
                                                    method=s.pipeline.demosaic)) / sensor_.exposure  # fmt: skip

        e, black = gt["expected"], s.black_frame()
        for i, r in enumerate(s.select("relight")):
            n = Path(r["pattern"]).stem
            want = e[n] - e["black"]
            clipped = cv2.dilate((e[n].max(-1) >= 0.99).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            where = gt["mask"] & ~clipped  # a clipped pixel's demosaic spreads over its 5 x 5 neighbours
            db = [relit_metrics(s.read(r) - black, want, where, lpips=False)["psnr"]]
            db.append(relit_metrics(exposed(e[n], rgb, True, i) - e["black"], want, where, lpips=False)["psnr"])
            db.append(relit_metrics(exposed(e[n], sensor, False, i) - e["black"], want, where, lpips=False)["psnr"])
            rows.append(
                f"| {v} | {n} | {int((gt['mask'] & clipped).sum())} | " + " | ".join(f"{x:.2f}" for x in db) + " |"
            )
    return "\n".join(rows) + "\n"


def _distance_to(obj, info, x: int, y: int) -> float:
    """Image distance of pixel (y, x) to an object's centre (camera looking down: image x along
    world x, image y against world y)."""
    h, w = info["config"]["camera_shape"]
    mm = info["scene"]["field_mm"] / w
    cx, cy = w / 2 - 0.5 + obj.center[0] / mm, h / 2 - 0.5 - obj.center[1] / mm
    return (x - cx) ** 2 + (y - cy) ** 2


def evaluate_as(out: Path, pixels: str) -> Path:
    """The ablation of the projector's pixel model: the sessions' ``projector.pixels`` set to
    ``pixels`` (``bilinear``: the paper's sampling) for one evaluation of the same run into
    ``OUT/report-PIXELS``, then restored. Returns the report folder."""
    from sssjax.jobs.evaluate import run_evaluate

    metas = {p: p.read_text() for p in sorted((out / "sessions").glob("*/session.json"))}
    try:
        for p, text in metas.items():
            meta = json.loads(text)
            meta["projector"]["pixels"] = pixels
            p.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        run_evaluate(out / "run", out / f"report-{pixels}", progress=True)
    finally:
        for p, text in metas.items():
            p.write_text(text)
    return out / f"report-{pixels}"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE.parent / "runs" / "mitsuba"))
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--truth-spp", type=int, default=1024, help="with --paths independent only")
    ap.add_argument(
        "--paths",
        choices=("common", "independent"),
        default="common",
        help="common: every render of a view traces the same light paths (one fixed transport; the"
        " captures' noise is the camera's, gt/ exact); independent: each capture its own Monte Carlo noise",
    )
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the base config's)")
    ap.add_argument("--render-only", action="store_true")
    ap.add_argument(
        "--box", action="store_true", help="sessions declare box projector pixels (targets, relighting, refinement)"
    )
    ap.add_argument(
        "--pixels",
        choices=("bilinear", "box"),
        default=None,
        help="only evaluate the trained run again with the sessions' projector pixels set so (an ablation)",
    )
    ap.add_argument(
        "--tables", action="store_true", help="only the analyses of rendered sessions: box pixels, the mask"
    )
    ap.add_argument("--smoke", action="store_true", help="32 / 64 spp, no gloss, the smoke config")
    ap.add_argument("--rgb", action="store_true", help="an RGB sensor (no mosaic), the same light transport")
    ap.add_argument("--k", type=int, default=None, help="footprint size K (default the base config's, 16)")
    ap.add_argument("--table", type=float, default=None, help="the table's reflectance (0: a black background)")
    ap.add_argument("--dot-spacing", type=int, default=DOT_SPACING, help="dot grid spacing m (projector px)")
    ap.add_argument(
        "--scored-stride", type=int, default=1, help="every n-th dot shift per axis on the scored views (common paths)"
    )
    ap.add_argument(
        "--render-cache",
        default=None,
        help="folder of common-path renders shared by runs of the same scenes (default OUT/render-cache)",
    )
    a = ap.parse_args(argv)
    from sssjax.hostdevices import configure_host_devices

    configure_host_devices()
    from sssjax.patterns import TEST_PATTERNS

    out = Path(a.out).resolve()
    if a.pixels:
        print(f"report: {evaluate_as(out, a.pixels) / 'report.md'}")
        return
    if a.tables:
        text = (
            "## Box pixels\n\n" + box_pixel_table(out) + "\n## Object mask (validation view)\n\n" + mask_table(out)
            + "\n## Footprints against K\n\n" + footprint_k_table(out)
            + "\n## A single capture's error\n\n" + floor_table(out)
        )  # fmt: skip
        (out / "analysis.md").write_text(text)
        print(text)
        return
    config = get_config(smoke=a.smoke)
    if a.steps is not None:
        config.train.steps = a.steps
    if a.k is not None:
        config.data.k = a.k
    spp, truth = (32, 64) if a.smoke else (a.spp, a.truth_spp)  # below 32 spp the lit-table mask fails
    truth = spp if a.paths == "common" else truth
    roles = smoke_roles() if a.smoke else ROLES
    t0 = time.time()
    what = f"{spp} spp, {a.paths} paths, truth {truth} spp"
    print(f"[1/5] rendering {len(roles)} Mitsuba sessions ({what}) in {out / 'sessions'}")
    relight = list(config.sim.relight if a.smoke else TEST_PATTERNS)
    pixels = "box" if a.box else "bilinear"
    cache = Path(a.render_cache).resolve() if a.render_cache else out / "render-cache"
    sessions = render(out, spp=spp, truth_spp=truth, relight=relight, pixels=pixels, roles=roles, paths=a.paths,
                      cfa=None if a.rgb else "RGGB", render_cache=cache, spacing=a.dot_spacing,
                      scored_stride=a.scored_stride, table=a.table)  # fmt: skip
    print(f"  ({time.time() - t0:.0f} s)")
    if a.render_only:
        return
    from sssjax.jobs.pipeline import run_pipeline

    result = run_pipeline(
        config,
        sessions,
        out,
        heldout_views=[v for v, r in roles.items() if r == "heldout_view"],
        heldout_objects=sorted({v.split("/")[0] for v, r in roles.items() if r == "heldout_object"}),
        validation_views=[v for v, r in roles.items() if r == "validation"],
        progress=True,
        t0=t0,
        first_stage=2,
        stages=5,
    )
    (out / "timing.json").write_text(
        json.dumps({"seconds": time.time() - t0, "spp": spp, "truth_spp": truth, "paths": a.paths, "rgb": a.rgb}) + "\n"
    )
    print(
        f"report: {out / 'report' / 'report.md'} ({time.time() - t0:.0f} s); roles: {sorted(result['roles'].items())}"
    )


if __name__ == "__main__":
    main()
