"""The ``sssjax`` command line: one verb per job (docs/design.md, CLI)."""

from __future__ import annotations

import argparse
from pathlib import Path
import os
import signal
import sys
from typing import Callable, Sequence


# Argument types: a bad value is reported by argparse as ``argument --flag: ...`` before any work.
def _median(text: str) -> int:
    """``--median``: 0 (off) or an odd size (3, 5, ...)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 0 (off) or an odd size such as 3 or 5, got {text!r}") from None
    if v != 0 and (v < 1 or v % 2 == 0):
        raise argparse.ArgumentTypeError(f"expected 0 (off) or an odd size such as 3 or 5, got {v}")
    return v


def _int_at_least(low: int) -> "Callable[[str], int]":
    """An integer flag of at least ``low``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {v}")
        return v

    return parse


def _tile_size(text: str) -> int:
    """``--k``: the footprint tile size K, 1 to 512 pixels."""
    try:
        v = int(text)
    except ValueError:
        v = None
    if v is None or not 1 <= v <= 512:
        raise argparse.ArgumentTypeError(
            f"the footprint tile size K must be a whole number of pixels from 1 to 512, got {text!r}"
        )
    return v


def _positive_float(text: str) -> float:
    """A finite float flag above 0 (a learning rate)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text}")
    return v


DEMOSAICS = ("bilinear", "malvar2004", "menon2007")


def _simulate_arguments(p, sim_job) -> None:
    """``sssjax simulate``'s flags (:func:`_add_simulate`)."""
    p.add_argument(
        "--renderer",
        choices=("virtual", "mitsuba"),
        default="virtual",
        help="virtual: sssjax's own light-transport model; mitsuba: volumetric path tracing in Mitsuba 3"
        " (pip install 'sssjax[mitsuba]'; docs/capturing.md)",
    )
    p.add_argument(
        "--object",
        required=True,
        help="virtual: object preset (soap, soap2, orange, leaf, marble, printed); mitsuba: scene name"
        " (pair, duo, trio, gloss, marble) or a scene .json file",
    )
    p.add_argument("--view", default="front", help="virtual: front or back; mitsuba: front, side or back")
    p.add_argument("--spp", type=_int_at_least(1), default=None, help="mitsuba: samples per pixel per capture")
    p.add_argument("--truth-spp", type=_int_at_least(1), default=None, help="mitsuba: samples per pixel of gt/expected")
    paths = "mitsuba: each render's own light paths, or the same for every render (the camera's noise only)"
    p.add_argument("--paths", choices=("independent", "common"), default=None, help=paths)
    p.add_argument("--dot-stride", type=_int_at_least(1), default=1, help="every n-th dot shift per axis")
    p.add_argument("--out", required=True, help="session folder to create or resume")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", default="default", help=f"one of {sorted(sim_job.SIZES)}")
    p.add_argument("--smoke", action="store_true", help="same as --size smoke (seconds)")
    p.add_argument(
        "--rgb",
        action="store_true",
        help="an RGB sensor (every channel measured at every pixel) instead of raw RGGB mosaics",
    )
    p.add_argument("--no-dots", action="store_true", help="leave out the dot grid (an inference-only view)")
    p.add_argument("--noiseless", action="store_true", help="switch the sensor noise off")
    p.add_argument("--relight", nargs="*", default=list(sim_job.DEFAULT_RELIGHT), help="relight patterns to capture")
    p.add_argument(
        "--transport",
        choices=sim_job.TRANSPORTS,
        default="columns",
        help="virtual: columns, each pixel's footprint from its own material (what the splat models), or"
        " reciprocal, their symmetric part, as physical transport is (docs/fidelity.md)",
    )


def _add_simulate(sub) -> None:
    from hw import simulate as sim_job

    p = sub.add_parser("simulate", help="acquire a session on the virtual rig (with ground truth in gt/)")
    _simulate_arguments(p, sim_job)

    def run(a):
        size = "smoke" if a.smoke else a.size
        _, spacing = sim_job.sim_config(size)
        shifts = None if a.dot_stride == 1 else sim_job.strided_shifts(spacing, a.dot_stride)
        if a.transport != "columns" and a.renderer == "mitsuba":
            p.error("--transport applies to --renderer virtual only (Mitsuba's transport is physical)")
        if a.renderer == "mitsuba":
            from hw import mitsuba_rig

            out = mitsuba_rig.simulate_mitsuba(
                a.out,
                scene=a.object,
                view=a.view,
                seed=a.seed,
                size=size,
                cfa=None if a.rgb else "RGGB",
                dots=not a.no_dots,
                dot_shifts=shifts,
                relight=a.relight,
                noise=not a.noiseless,
                spp=a.spp,
                truth_spp=a.truth_spp,
                paths=a.paths,
            )
            print(f"rendered {a.object}/{a.view} with Mitsuba -> {out} (ground truth in {out / 'gt'})")
            return
        if a.spp is not None or a.truth_spp is not None or a.paths is not None:
            p.error("--spp, --truth-spp and --paths apply to --renderer mitsuba only")
        out = sim_job.simulate(
            a.out,
            dot_shifts=shifts,
            preset=a.object,
            view=a.view,
            seed=a.seed,
            size=size,
            cfa=None if a.rgb else "RGGB",
            dots=not a.no_dots,
            relight=a.relight,
            noise=not a.noiseless,
            transport=a.transport,
        )
        print(f"simulated {a.object}/{a.view} -> {out} (ground truth in {out / 'gt'})")

    p.set_defaults(func=run)


def _add_decode(sub) -> None:
    p = sub.add_parser("decode", help="decode a session's PSP frames into correspondence, mask, direct/global")
    p.add_argument("session")
    p.add_argument("--out", required=True)
    p.add_argument("--min-modulation", type=float, default=0.01)
    p.add_argument(
        "--median", type=_median, default=0, help="raw sessions: median size per Bayer plane (0 = off, 3, 5)"
    )
    p.add_argument("--demosaic", default="malvar2004", choices=DEMOSAICS, help="raw sessions: the demosaic")

    def run(a):
        from sssjax.io.session import RawPipeline
        from sssjax.jobs.decode import DecodeConfig, run_decode

        run_decode(
            a.session,
            a.out,
            config=DecodeConfig(min_modulation=a.min_modulation),
            pipeline=RawPipeline(median_size=a.median, demosaic=a.demosaic),
        )

    p.set_defaults(func=run)


def _add_extract(sub) -> None:
    p = sub.add_parser("extract", help="sessions with dot captures -> a footprint dataset")
    p.add_argument("--session", action="append", required=True, help="a session folder (repeatable)")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument(
        "--config",
        help="NAME[:ARG] of experiments/NAME.py, or a config file: its data.k, dtype, targets, target_fit, "
        "median_size and demosaic are the defaults of the flags below (--config.data.x=... overrides)",
    )
    p.add_argument("--k", type=_tile_size, help="footprint tile size K (default 16)")
    p.add_argument("--dtype", choices=("float16", "float32"), help="tile storage type (default float16)")
    p.add_argument(
        "--targets",
        choices=("consistent", "crop"),
        help="footprints fitted to reproduce the dot frames (default) or the paper's crop targets",
    )
    p.add_argument("--median", type=_median, help="raw sessions: median size per Bayer plane (0 = off, 3, 5)")
    p.add_argument("--demosaic", choices=DEMOSAICS, help="raw sessions: the demosaic (default malvar2004)")
    p.add_argument(
        "--heldout",
        action="append",
        default=[],
        metavar="OBJECT[/VIEW]",
        help="a view or object the footprint basis and target scale are not fitted on (repeatable): the "
        "views you will evaluate on; they are projected onto the basis of the others",
    )
    p.add_argument(
        "--light-demosaic",
        help="the white and PSP frames the target fit reproduces demosaiced again: 'constant_hue', or '' "
        '(as --demosaic; the default). Rig-dependent: docs/fidelity.md, "The light frames\' demosaic"',
    )

    p.add_argument(
        "--workers", type=_int_at_least(1), default=1, help="views whose targets are fitted at once, in threads"
    )

    def run(a):
        from sssjax.dotfit import TargetFitConfig
        from sssjax.io.session import RawPipeline
        from sssjax.jobs.extract import light_demosaic, run_extract

        settings = dict(k=16, dtype="float16", targets="consistent", median=0, demosaic="malvar2004")
        fit = TargetFitConfig()
        if a.config:
            from sssjax.config import apply_overrides, load_config

            d = apply_overrides(load_config(a.config), a.overrides).data
            settings = dict(
                k=int(d.k), dtype=str(d.dtype), targets=str(d.targets), median=int(d.median_size), demosaic=d.demosaic
            )
            fit = TargetFitConfig(**d.target_fit.to_dict())
        elif a.overrides:
            raise ValueError(f"{a.overrides[0]}: a config override needs --config NAME (the config it changes)")
        given = {n: getattr(a, n) for n in settings if getattr(a, n) is not None}
        settings.update(given)  # a flag wins over the config
        if a.light_demosaic is not None:
            fit = fit._replace(light_demosaic=light_demosaic(a.light_demosaic, "--light-demosaic"))
        run_extract(
            a.session,
            a.out,
            k=settings["k"],
            dtype=settings["dtype"],
            targets=settings["targets"],
            pipeline=RawPipeline(median_size=settings["median"], demosaic=settings["demosaic"]),
            fit=fit,
            heldout=a.heldout,
            workers=a.workers,
        )

    p.set_defaults(func=run)


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train a footprint model (resumes from the workdir)")
    p.add_argument("--config", required=True, help="NAME[:ARG] of experiments/NAME.py, or a config file path")
    p.add_argument("--workdir", required=True)
    p.add_argument("--dataset", help="dataset folder (overrides config.data.dataset)")

    def run(a):
        from sssjax.config import load_config
        from sssjax.jobs.train import train_and_evaluate

        from sssjax.config import apply_overrides

        config = apply_overrides(load_config(a.config), a.overrides)
        if a.dataset:
            config.data.dataset = a.dataset
        if config.data.dataset:  # the run records where its dataset is, from any folder
            config.data.dataset = str(Path(config.data.dataset).resolve())
        if not config.data.dataset:
            raise ValueError("no dataset: pass --dataset DIR (from `sssjax extract`) or set config.data.dataset")
        res = train_and_evaluate(config, a.workdir)  # the loss terms follow config.loss
        for split, m in res.items():
            if isinstance(m, dict) and m:
                print(f"{split}: " + ", ".join(f"{k} {v:.4g}" for k, v in m.items()))
        print(f"run folder: {a.workdir}")

    p.set_defaults(func=run)


def _add_relight(sub) -> None:
    p = sub.add_parser("relight", help="relight a session's object with pattern images from a trained run")
    p.add_argument("--run", required=True, help="training run folder")
    p.add_argument("--session", required=True)
    p.add_argument("--pattern", action="append", required=True, help="pattern image (projector size), repeatable")
    p.add_argument("--out", required=True)
    p.add_argument("--band-rows", type=_int_at_least(1), help="rows per streamed band (memory bound)")

    p.add_argument(
        "--no-refine-energy",
        action="store_true",
        help="keep the predicted footprints as they are (default: per-pixel energy gains, then, for a "
        "run with a basis, the coefficients refined, so the view's own white and PSP captures are "
        "reproduced; config relight.light_frames / refine_shapes)",
    )

    def run(a):
        from sssjax.jobs.relight import run_relight

        run_relight(a.run, a.session, a.pattern, a.out, band_rows=a.band_rows, refine_energy=not a.no_refine_energy)

    p.set_defaults(func=run)


def _add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="the paper's tables, baselines and a report for a trained run")
    p.add_argument("--run", required=True)
    p.add_argument("--out", required=True)
    p.add_argument(
        "--workers", type=_int_at_least(1), help="views evaluated at once, in threads (default the run's eval.workers)"
    )

    def run(a):
        from sssjax.jobs.evaluate import run_evaluate

        run_evaluate(a.run, a.out, workers=a.workers)

    p.set_defaults(func=run)


def _add_adapt(sub) -> None:
    p = sub.add_parser(
        "adapt",
        help="fine-tune a trained run on a view without dot captures (relit-image loss); the output is a run folder",
    )
    p.add_argument("--run", required=True, help="the trained run folder to adapt")
    p.add_argument("--session", required=True, help="the new view's session (PSP, calibration and relight captures)")
    p.add_argument("--out", required=True, help="the adapted run folder (adapt.json, checkpoints; resumed if rerun)")
    p.add_argument("--steps", type=_int_at_least(0), default=200, help="Adam steps")
    p.add_argument("--lr", type=_positive_float, default=1e-4, help="learning rate")
    p.add_argument(
        "--holdout", nargs="*", default=["gradient"], help="relight patterns kept out of the loss and evaluated"
    )
    p.add_argument(
        "--crop", type=_int_at_least(1), help="relit-loss crop size (default: the run's loss.relit.crop, or 16)"
    )
    p.add_argument(
        "--patterns-per-step", type=_int_at_least(1), help="random patterns compared per step (default: all)"
    )
    p.add_argument("--seed", type=int, default=0)

    def run(a):
        from sssjax.jobs.adapt import run_adapt

        run_adapt(
            a.run,
            a.session,
            a.out,
            steps=a.steps,
            lr=a.lr,
            holdout=tuple(a.holdout),
            crop=a.crop,
            patterns_per_step=a.patterns_per_step,
            seed=a.seed,
        )

    p.set_defaults(func=run)


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo", help="the main job on the virtual rig: simulate, decode, extract, train, relight, evaluate"
    )
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--config", default="paper", help="NAME[:ARG] of experiments/NAME.py, or a config file path")
    p.add_argument("--smoke", action="store_true", help="tiny sizes: under a minute")

    def run(a):
        from hw.demo import run_demo  # drives the virtual rig

        run_demo(a.out, config_spec=a.config, smoke=a.smoke, overrides=a.overrides)

    p.set_defaults(func=run)


def _add_acquire(sub) -> None:
    from hw.acquire import add_acquire_parser  # the hardware layer, imported only for this verb

    add_acquire_parser(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sssjax", description=__doc__)
    sub = parser.add_subparsers(dest="verb", required=True)
    for add in (
        _add_simulate,
        _add_acquire,
        _add_decode,
        _add_extract,
        _add_train,
        _add_relight,
        _add_evaluate,
        _add_adapt,
        _add_demo,
    ):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from sssjax.hostdevices import configure_compile_cache, configure_host_devices

    try:
        configure_host_devices()  # before any verb imports JAX (sssjax.hostdevices)
        configure_compile_cache()  # compiles paid once per machine, not once per process
    except ValueError as e:
        print(f"sssjax: error: {e}", file=sys.stderr)
        return 2
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    overrides = [e for e in extra if e.startswith("--config.")]
    if len(overrides) != len(extra):
        parser.parse_args(argv)  # argparse's own error for what is neither an option nor an override
    if overrides and args.verb not in ("train", "demo", "extract"):
        parser.error(f"{overrides[0]}: config overrides apply to the verbs that take --config (train, extract, demo)")
    args.overrides = overrides
    from sssjax.train import NonFiniteLoss

    previous = signal.signal(signal.SIGTERM, _raise_interrupt)  # SIGTERM ends a verb as Ctrl-C does
    try:
        args.func(args)
    except KeyboardInterrupt:
        print(f"sssjax {args.verb}: interrupted; {INTERRUPTED.get(args.verb, INTERRUPTED[''])}", file=sys.stderr)
        if argv is None:
            # The command line's process: leave at once. Interpreter teardown while XLA's threads are
            # still compiling what the interrupt cut short has crashed (SIGSEGV, exit 139).
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130
    except (ValueError, NonFiniteLoss) as e:
        print(f"sssjax {args.verb}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # missing file, unwritable folder, full disk: name the path
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"sssjax {args.verb}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


# What an interrupted verb kept, and how to go on (every verb writes its outputs whole or resumes).
INTERRUPTED = {
    "": "what finished is kept; rerun the same command to go on",
    "simulate": "every finished frame is kept in the session; rerun the same command to resume the acquisition",
    "acquire": "every finished frame is kept in the session; rerun the same command to resume the acquisition",
    "decode": "rerun the same command to decode again (a decode is redone, not resumed)",
    "extract": "a previous dataset there is kept as it was (a dataset is swapped in whole); rerun the same command",
    "train": "the run keeps its last checkpoint; rerun the same command to resume from it",
    "adapt": "the adapted run keeps its last checkpoint; rerun the same command to resume from it",
    "relight": "relit images already written are kept; rerun the same command to redo the rest",
    "evaluate": "report.md is written at the end; rerun the same command",
    "demo": "finished sessions, decodes, the dataset and the last checkpoint are kept; rerun `sssjax demo` to resume",
}


if __name__ == "__main__":
    sys.exit(main())
