"""Rig calibration: projector response LUT, settle time, black frames, latency.

- :func:`measure_response` shows a ramp of raw display values on each projector channel (no
  LUT) and records the camera's mean response over the lit pixels; :func:`fit_lut` turns it into
  the linear -> display LUT the projector applies at display time: the normalised response is
  made monotone by isotonic regression (pool adjacent violators; Ayer et al. 1955, Barlow et al.
  1972), interpolated to every 8-bit value by a monotone cubic (PCHIP; Fritsch & Carlson 1980),
  and inverted by picking, for each linear value, the display value whose light is nearest.
  After it the projector's light is affine in the pattern value (exactly linear above the
  projector's black level), which PSP decoding assumes.
- :func:`measure_settle_time` finds how long after :meth:`show` returns the camera sees the new
  pattern (display latency, DLP colour wheel, LCD response): black -> white and white -> black
  steps with increasing delays; the settle time is the smallest delay from which on every
  capture equals the steady state within noise.
- :func:`measure_black_frames` averages frames with the projector dark, per exposure.
- :func:`measure_latency` times :meth:`show` and :meth:`capture` (for the ETA).

``python -m hw.calibrate --rig rig.yaml`` runs them on a rig and stores the results in the
rig file's ``calibration:`` block (:func:`hw.rigconfig.update_calibration`), the LUT as
``<rig>.lut.npy`` beside it; sessions then record them in their ``rig`` metadata.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import sys
import time
from pathlib import Path
from types import EllipsisType
from typing import Any, Callable, Sequence

import numpy as np

from hw.devices import Camera, Projector
from hw.projector import check_lut, identity_lut

DEFAULT_LEVELS = 33
DEFAULT_DELAYS = (0.0, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5)


# -- frames -----------------------------------------------------------------------------------


def bayer_planes(mosaic: np.ndarray, cfa: str) -> np.ndarray:
    """``(H, W)`` mosaic -> ``(H/2, W/2, 4)`` planes [R, G1, G2, B] (G1 on the red rows), the
    NumPy twin of :func:`sssjax.raw.split_bayer`."""
    cfa = cfa.upper()
    r, b = cfa.index("R"), cfa.index("B")
    greens = [i for i in range(4) if cfa[i] == "G"]
    g1 = next(i for i in greens if i // 2 == r // 2)
    g2 = next(i for i in greens if i != g1)
    h, w = mosaic.shape[0] // 2, mosaic.shape[1] // 2
    sites = np.asarray(mosaic)[: 2 * h, : 2 * w].reshape(h, 2, w, 2).transpose(0, 2, 1, 3).reshape(h, w, 4)
    return sites[..., [r, g1, g2, b]]


def frame_rgb(image: np.ndarray, cfa: str | None) -> np.ndarray:
    """A frame as float ``(h, w, 3)``: RGB frames as they are, mosaics at half resolution
    (R, mean of the greens, B per 2x2 cell)."""
    img = np.asarray(image, np.float64)
    if cfa is None:
        if img.ndim != 3 or img.shape[-1] != 3:
            raise ValueError(f"an RGB frame must be (H, W, 3), got {img.shape}; set cfa for mosaics")
        return img
    if img.ndim != 2:
        raise ValueError(f"a {cfa} mosaic must be (H, W), got {img.shape}")
    p = bayer_planes(img, cfa)
    return np.stack([p[..., 0], 0.5 * (p[..., 1] + p[..., 2]), p[..., 3]], axis=-1)


def _capture_mean(camera: Camera, cfa: str | None, frames: int, index: int) -> np.ndarray:
    acc = None
    for i in range(frames):
        rgb = frame_rgb(camera.capture(index=index + i).image, cfa)
        acc = rgb if acc is None else acc + rgb
    return acc / frames


def show_display(projector: Projector, values: np.ndarray) -> None:
    """Show raw 8-bit display values ``(Hp, Wp, 3)`` (no LUT): through the backend's
    ``show_display`` if it has one, else through ``show`` with its ``lut`` swapped for the
    identity for the call."""
    values = np.asarray(values, np.uint8)
    if hasattr(projector, "show_display"):
        projector.show_display(values)
        return
    if not hasattr(projector, "lut"):
        raise TypeError(f"{type(projector).__name__} can show neither raw display values nor swap its LUT")
    saved = projector.lut
    projector.lut = identity_lut(256)
    try:
        projector.show(values.astype(np.float32) / 255.0)
    finally:
        projector.lut = saved


def _flat(projector: Projector, value: Sequence[int]) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, np.uint8), tuple(projector.shape) + (3,)).copy()


# -- projector response and LUT -----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Response:
    """Camera response to raw display values: ``response[l, c]`` is the mean camera value
    (channel c) over the lit pixels when projector channel c shows ``levels[l]`` (others 0)."""

    levels: np.ndarray  # (L,) int, increasing, 0 ... 255
    response: np.ndarray  # (L, 3) float, camera units
    lit_pixels: int


def default_levels(n: int = DEFAULT_LEVELS) -> np.ndarray:
    """``n`` display values from 0 to 255 inclusive, evenly spaced (``n`` >= 3)."""
    if n < 3:
        raise ValueError(f"need at least 3 levels, got {n}")
    return np.unique(np.round(np.linspace(0, 255, n)).astype(int))


def measure_response(
    projector: Projector,
    camera: Camera,
    *,
    levels: Sequence[int] | int = DEFAULT_LEVELS,
    cfa: str | None | EllipsisType = ...,
    frames: int = 1,
    settle_s: float = 0.0,
    white_level: float | None = None,
    sleep: Callable[[float], None] = time.sleep,
    progress: bool = False,
) -> Response:
    """Show each projector channel at ``levels`` raw display values and record the camera's
    response (:class:`Response`). ``cfa`` defaults to the camera's ``cfa`` attribute; a white
    frame that saturates more than 1 % of the lit pixels (``white_level``) is an error."""
    levels = default_levels(levels) if isinstance(levels, int) else np.asarray(levels, int)
    if levels.ndim != 1 or levels[0] != 0 or levels[-1] != 255 or np.any(np.diff(levels) <= 0):
        raise ValueError(f"levels must increase strictly from 0 to 255, got {levels.tolist()}")
    cfa = getattr(camera, "cfa", None) if cfa is ... else cfa
    index = 0
    show_display(projector, _flat(projector, (255, 255, 255)))
    sleep(settle_s)
    white = _capture_mean(camera, cfa, frames, index)
    index += frames
    show_display(projector, _flat(projector, (0, 0, 0)))
    sleep(settle_s)
    black = _capture_mean(camera, cfa, frames, index)
    index += frames
    d = (white - black).sum(-1)
    mask = d > 0.25 * np.percentile(d, 99)
    if mask.sum() < 16:
        raise ValueError(
            f"the projector's light reaches only {int(mask.sum())} camera pixels: aim the "
            "camera at the lit area and check the exposure"
        )
    if white_level is not None:
        sat = float(np.mean(np.any(white[mask] >= 0.98 * white_level, axis=-1)))
        if sat > 0.01:
            raise ValueError(f"the white frame saturates {100 * sat:.1f}% of the lit pixels: lower the exposure")
    out = np.zeros((len(levels), 3))
    steps = [(c, li) for c in range(3) for li in range(len(levels))]
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc="projector response", unit="frame")
    for c, li in steps:
        value = [0, 0, 0]
        value[c] = int(levels[li])
        show_display(projector, _flat(projector, value))
        sleep(settle_s)
        out[li, c] = _capture_mean(camera, cfa, frames, index)[..., c][mask].mean()
        index += frames
    return Response(levels, out, int(mask.sum()))


def pav(y: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Isotonic (non-decreasing) least-squares fit of ``y`` ``(N,)``: pool adjacent violators
    (Ayer et al. 1955)."""
    y = np.asarray(y, np.float64)
    w = np.ones_like(y) if weights is None else np.asarray(weights, np.float64)
    vals, wts, counts = [], [], []
    for yi, wi in zip(y, w):
        vals.append(yi)
        wts.append(wi)
        counts.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            v2, w2, c2 = vals.pop(), wts.pop(), counts.pop()
            v1, w1, c1 = vals.pop(), wts.pop(), counts.pop()
            vals.append((v1 * w1 + v2 * w2) / (w1 + w2))
            wts.append(w1 + w2)
            counts.append(c1 + c2)
    return np.repeat(vals, counts)


def response_curves(levels: np.ndarray, response: np.ndarray) -> np.ndarray:
    """The normalised, monotone light of every display value ``(256, 3)`` in [0, 1]:
    ``(R(v) - R(0)) / (R(255) - R(0))`` made monotone (PAV) and interpolated by PCHIP."""
    from scipy.interpolate import PchipInterpolator

    levels = np.asarray(levels, np.float64)
    response = np.asarray(response, np.float64)
    if response.shape != (levels.size, 3):
        raise ValueError(f"response must be (L, 3) for {levels.size} levels, got {response.shape}")
    if levels[0] != 0 or levels[-1] != 255 or np.any(np.diff(levels) <= 0):
        raise ValueError(f"levels must increase strictly from 0 to 255, got {levels.tolist()}")
    curves = np.zeros((256, 3))
    v = np.arange(256.0)
    for c in range(3):
        span = response[-1, c] - response[0, c]
        if not span > 0:
            raise ValueError(
                f"channel {'RGB'[c]}: the camera sees no more light at 255 than at 0 "
                f"({response[0, c]:.4g} -> {response[-1, c]:.4g})"
            )
        y = pav((response[:, c] - response[0, c]) / span)
        y = np.clip(y, 0.0, 1.0)
        y[0], y[-1] = 0.0, 1.0
        curves[:, c] = np.maximum.accumulate(np.clip(PchipInterpolator(levels, y)(v), 0.0, 1.0))
    return curves


def fit_lut(levels: np.ndarray, response: np.ndarray, *, size: int = 4096) -> np.ndarray:
    """The linear -> display LUT ``(size, 3)`` uint8 that linearises a measured response
    (:func:`response_curves`): entry ``i`` is the display value whose normalised light is
    nearest ``i / (size - 1)``."""
    if size < 2:
        raise ValueError(f"size must be >= 2, got {size}")
    curves = response_curves(levels, response)
    t = np.linspace(0.0, 1.0, size)
    lut = np.zeros((size, 3), np.uint8)
    for c in range(3):
        y = curves[:, c]
        hi = np.clip(np.searchsorted(y, t, side="left"), 0, 255)
        lo = np.clip(hi - 1, 0, 255)
        pick = np.where(np.abs(y[lo] - t) <= np.abs(y[hi] - t), lo, hi)
        lut[:, c] = pick
    return lut


def predicted_nonlinearity(levels: np.ndarray, response: np.ndarray, lut: np.ndarray) -> float:
    """Largest deviation (fraction of full scale) of the measured light through ``lut`` from a
    straight line: the residual nonlinearity the LUT leaves (8-bit steps included)."""
    curves = response_curves(levels, response)
    lut = check_lut(lut)
    t = np.linspace(0.0, 1.0, lut.shape[0])
    worst = 0.0
    for c in range(3):
        light = curves[lut[:, c].astype(int), c]
        a, b = np.polyfit(t, light, 1)
        worst = max(worst, float(np.max(np.abs(light - (a * t + b))) / max(a, 1e-12)))
    return worst


# -- settle time ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SettleTime:
    """Result of :func:`measure_settle_time`: ``settle_s`` (None if even the longest delay did
    not settle), per-delay relative errors ``(D, repeats)`` of both steps, the tolerance used."""

    settle_s: float | None
    delays: tuple[float, ...]
    rise_error: np.ndarray
    fall_error: np.ndarray
    tolerance: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "settle_s": self.settle_s,
            "delays": list(self.delays),
            "tolerance": self.tolerance,
            "rise_error": np.round(self.rise_error.max(axis=1), 5).tolist(),
            "fall_error": np.round(self.fall_error.max(axis=1), 5).tolist(),
        }


def measure_settle_time(
    projector: Projector,
    camera: Camera,
    *,
    delays: Sequence[float] = DEFAULT_DELAYS,
    repeats: int = 3,
    frames: int = 4,
    steady_s: float | None = None,
    noise_sigmas: float = 4.0,
    min_tolerance: float = 0.005,
    cfa: str | None | EllipsisType = ...,
    sleep: Callable[[float], None] = time.sleep,
) -> SettleTime:
    """Smallest delay after :meth:`show` from which every capture equals the steady state.

    Steady white and black are the means of ``frames`` captures taken ``steady_s`` (default:
    twice the longest delay, at least 0.5 s) after the change; their frame-to-frame spread sets
    the tolerance ``max(min_tolerance, noise_sigmas * sigma / (white - black))``. Then, for each
    delay and ``repeats`` times, black -> white and white -> black steps are captured ``delay``
    after show returns; the error is ``|signal - steady| / (white - black)`` of the mean over
    the lit pixels.
    """
    delays = tuple(sorted(float(d) for d in delays))
    if not delays or delays[0] < 0:
        raise ValueError(f"delays must be non-negative seconds, got {delays}")
    if repeats < 1 or frames < 1:
        raise ValueError(f"repeats and frames must be >= 1, got {repeats}, {frames}")
    steady_s = max(0.5, 2 * delays[-1]) if steady_s is None else float(steady_s)
    cfa = getattr(camera, "cfa", None) if cfa is ... else cfa
    white_v, black_v = _flat(projector, (255, 255, 255)), _flat(projector, (0, 0, 0))
    index = 0

    def grab() -> np.ndarray:
        nonlocal index
        index += 1
        return frame_rgb(camera.capture(index=index).image, cfa)

    def steady(values: np.ndarray) -> list[np.ndarray]:
        show_display(projector, values)
        sleep(steady_s)
        return [grab() for _ in range(frames)]

    whites, blacks = steady(white_v), steady(black_v)
    w_img, b_img = np.mean(whites, axis=0), np.mean(blacks, axis=0)
    d = (w_img - b_img).sum(-1)
    mask = d > 0.25 * np.percentile(d, 99)
    if mask.sum() < 16:
        raise ValueError("the projector's light reaches too few camera pixels to measure the settle time")

    def signal(img: np.ndarray) -> float:
        return float(img[mask].mean())

    sw, sb = [signal(x) for x in whites], [signal(x) for x in blacks]
    mw, mb = float(np.mean(sw)), float(np.mean(sb))
    span = mw - mb
    if not span > 0:
        raise ValueError("white and black frames look the same: is the projector on and in view?")
    sigma = max(np.std(sw, ddof=1) if frames > 1 else 0.0, np.std(sb, ddof=1) if frames > 1 else 0.0)
    tol = max(min_tolerance, noise_sigmas * float(sigma) / span)
    rise = np.zeros((len(delays), repeats))
    fall = np.zeros((len(delays), repeats))
    for i, delay in enumerate(delays):
        for r in range(repeats):
            show_display(projector, black_v)
            sleep(steady_s)
            show_display(projector, white_v)
            sleep(delay)
            rise[i, r] = abs(signal(grab()) - mw) / span
            sleep(steady_s)
            show_display(projector, black_v)
            sleep(delay)
            fall[i, r] = abs(signal(grab()) - mb) / span
    ok = (rise.max(axis=1) <= tol) & (fall.max(axis=1) <= tol)
    settle = None
    for i in range(len(delays)):
        if ok[i:].all():
            settle = delays[i]
            break
    return SettleTime(settle, delays, rise, fall, tol)


# -- black frames and latency ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BlackFrame:
    """Dark frames at one exposure: ``level`` per Bayer plane [R, G1, G2, B] (mosaics) or per
    channel (RGB), ``noise_dn`` the temporal noise (mean per-pixel std over the frames), ``mean``
    the averaged frame."""

    exposure_us: float | None
    level: tuple[float, ...]
    noise_dn: float
    mean: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {
            "exposure_us": self.exposure_us,
            "level": [round(v, 3) for v in self.level],
            "noise_dn": round(self.noise_dn, 4),
        }


def measure_black_frames(
    camera: Camera,
    *,
    projector: Projector | None = None,
    exposures_us: Sequence[float] | None = None,
    frames: int = 8,
    cfa: str | None | EllipsisType = ...,
    settle_s: float = 0.0,
    sleep: Callable[[float], None] = time.sleep,
) -> list[BlackFrame]:
    """Average ``frames`` dark frames at each exposure (None: the current one only) with the
    projector black. With the lens capped this is the sensor's black level; with the lens open
    it also holds the room's ambient light (what a session's ``black`` frames capture)."""
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    cfa = getattr(camera, "cfa", None) if cfa is ... else cfa
    if projector is not None:
        show_display(projector, _flat(projector, (0, 0, 0)))
        sleep(settle_s)
    current = getattr(camera, "exposure_us", None)
    if exposures_us is not None and not hasattr(camera, "set_exposure"):
        raise TypeError(f"{type(camera).__name__} cannot change its exposure; measure at the current one")
    out = []
    try:
        for exp in exposures_us if exposures_us is not None else [current]:
            if exposures_us is not None:
                camera.set_exposure(float(exp))
            stack = np.stack([np.asarray(camera.capture(index=i).image, np.float64) for i in range(frames)])
            mean = stack.mean(axis=0)
            if cfa is not None:
                level = tuple(float(v) for v in bayer_planes(mean, cfa).reshape(-1, 4).mean(axis=0))
            elif mean.ndim == 3:
                level = tuple(float(v) for v in mean.reshape(-1, mean.shape[-1]).mean(axis=0))
            else:
                level = (float(mean.mean()),)
            noise = float(stack.std(axis=0, ddof=1).mean()) if frames > 1 else 0.0
            out.append(BlackFrame(None if exp is None else float(exp), level, noise, mean))
    finally:
        if exposures_us is not None and current is not None:
            camera.set_exposure(float(current))
    return out


def measure_latency(projector: Projector, camera: Camera, *, n: int = 5) -> dict[str, float]:
    """Median seconds of one :meth:`show` (a full-frame pattern through the LUT) and of one
    :meth:`capture`; their sum plus the settle time is the time per frame."""
    rng = np.random.default_rng(0)
    shows, caps = [], []
    for i in range(n):
        img = rng.random(tuple(projector.shape) + (3,), dtype=np.float32)
        t0 = time.perf_counter()
        projector.show(img)
        t1 = time.perf_counter()
        camera.capture(index=i)
        t2 = time.perf_counter()
        shows.append(t1 - t0)
        caps.append(t2 - t1)
    return {"show_s": float(np.median(shows)), "capture_s": float(np.median(caps))}


# -- a rig ----------------------------------------------------------------------------------------


def run_calibrate(
    rig_path: str | Path,
    *,
    steps: Sequence[str] = ("lut", "settle", "black", "latency"),
    levels: int = DEFAULT_LEVELS,
    frames: int = 1,
    delays: Sequence[float] = DEFAULT_DELAYS,
    repeats: int = 3,
    steady_s: float | None = None,
    exposures_us: Sequence[float] | None = None,
    black_frames: int = 8,
    progress: bool = True,
) -> dict[str, Any]:
    """Calibrate the rig of ``rig_path`` and store the results in its ``calibration:`` block.

    ``steps`` is any of "lut", "settle", "black", "latency" (arguments as in the functions they
    name). The LUT goes to ``<rig stem>.lut.npy`` beside the rig file. Returns what was written.
    """
    from hw.acquire import open_rig
    from hw.rigconfig import load_rig_config, relative_to_rig, update_calibration
    from hw.projector import save_lut

    unknown = sorted(set(steps) - {"lut", "settle", "black", "latency"})
    if unknown:
        raise ValueError(f"unknown calibration steps {unknown}; choose from lut, settle, black, latency")
    rig_path = Path(rig_path)
    config = load_rig_config(rig_path)
    rig, meta = open_rig(config, identity_lut=True, require_black_level=False)
    date = datetime.datetime.now().isoformat(timespec="seconds")
    results: dict[str, Any] = {}
    try:
        projector, camera = rig.projector, rig.camera
        cfa = meta["camera"].get("cfa")
        if "lut" in steps:
            resp = measure_response(
                projector,
                camera,
                levels=levels,
                cfa=cfa,
                frames=frames,
                settle_s=rig.settle_s,
                white_level=meta["camera"].get("white_level"),
                progress=progress,
            )
            lut = fit_lut(resp.levels, resp.response)
            lut_path = rig_path.with_name(rig_path.stem + ".lut.npy")
            save_lut(lut_path, lut)
            results["lut"] = relative_to_rig(config, lut_path)
            results["lut_fit"] = {
                "date": date,
                "levels": resp.levels.tolist(),
                "lit_pixels": resp.lit_pixels,
                "response": np.round(resp.response, 3).tolist(),
                "predicted_nonlinearity": predicted_nonlinearity(resp.levels, resp.response, lut),
            }
        if "settle" in steps:
            st = measure_settle_time(projector, camera, delays=delays, repeats=repeats, steady_s=steady_s, cfa=cfa)
            if st.settle_s is None:
                raise ValueError(
                    f"the rig did not settle within {max(st.delays)} s (errors {st.to_dict()}); "
                    "try longer delays (--delays) or check the projector"
                )
            results["settle_s"] = st.settle_s
            results["settle"] = {"date": date, **st.to_dict()}
        if "black" in steps:
            bf = measure_black_frames(
                camera,
                projector=projector,
                exposures_us=exposures_us,
                frames=black_frames,
                cfa=cfa,
                settle_s=rig.settle_s,
            )
            results["black"] = [{**b.to_dict(), "date": date} for b in bf]
        if "latency" in steps:
            results["latency"] = {"date": date, **measure_latency(projector, camera)}
    finally:
        rig.close()
    update_calibration(rig_path, results)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hw.calibrate", description=__doc__.split("\n\n")[0])
    p.add_argument("--rig", required=True, help="rig YAML file (its calibration: block is updated)")
    p.add_argument(
        "--steps",
        nargs="+",
        default=["lut", "settle", "black", "latency"],
        help="any of lut settle black latency (default: all)",
    )
    p.add_argument("--levels", type=int, default=DEFAULT_LEVELS, help="display values per channel in the ramp")
    p.add_argument("--frames", type=int, default=1, help="frames averaged per ramp level")
    p.add_argument("--delays", type=float, nargs="+", default=list(DEFAULT_DELAYS), help="settle delays to try (s)")
    p.add_argument("--exposures", type=float, nargs="+", default=None, help="black frames at these exposures (µs)")
    a = p.parse_args(argv)
    try:
        res = run_calibrate(
            a.rig, steps=a.steps, levels=a.levels, frames=a.frames, delays=a.delays, exposures_us=a.exposures
        )
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"calibrate: error: {e}", file=sys.stderr)
        return 2
    short = {k: v for k, v in res.items() if k in ("lut", "settle_s", "black", "latency")}
    print(f"calibrated {a.rig}: {short}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
