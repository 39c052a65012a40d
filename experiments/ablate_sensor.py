"""Where the consistent targets' dB go, by capture (docs/fidelity.md, "The light frames' demosaic").

One view is simulated three times with the same seed and geometry: on the demo's sensor (noisy
RGGB), on an RGB sensor (noisy, every channel measured at every pixel) and noiseless RGGB. The
RGGB session is decoded once; then its targets are fitted with the default target fit
(``common.get_base_config().data.target_fit``) once per row, with one group of its captures read
from another of the three sessions instead (:class:`BorrowedFrames`) and the light frames
demosaiced as the row says (``light_demosaic``), and relit with that decode.
Every row is scored against the noiseless image of the view, beside the pipeline ceiling and the
capture-noise floor. The basis is the PCA of the view's own crop targets (rank 8 + 9 deltas), so
the rows differ from the demo dataset's targets by a little but are comparable with each other.

    python experiments/ablate_sensor.py [size=smoke|default] [view=soap/back] [only=rggb+rgb_light]
        [rim=cut]   # the simulator's subsurface light cut at the silhouette (SimConfig.silhouette)

Writes runs/ablate_sensor/table_SIZE_OBJECT-VIEW.md (and .json) and prints the table.
"""

import json
import sys
import time
from pathlib import Path

import common
from sssjax.config import parse_arg
from sssjax.io.session import Session, SessionError

# row: (donor session, the sequences read from it, data.target_fit.light_demosaic); the sequences
# a target fit reads are the dot frames ("dots"), the PSP frames ("psp": the six HF ones and every
# period with light_frames="psp") and the flat R/G/B/W frames ("calib": the white and the colour
# mixing). Rows with frames of the RGB sensor keep them as captured (light_demosaic "").
ROWS = {
    "rggb": (None, (), ""),
    "rggb_hue": (None, (), "constant_hue"),
    "rgb_dots": ("rgb", ("dots",), ""),
    "rgb_white": ("rgb", ("calib",), ""),
    "rgb_hf": ("rgb", ("psp",), ""),
    "rgb_light": ("rgb", ("psp", "calib"), ""),
    "noiseless_light": ("noiseless", ("psp", "calib"), ""),
    "noiseless_light_hue": ("noiseless", ("psp", "calib"), "constant_hue"),
    "rgb_all": ("rgb", ("dots", "psp", "calib"), ""),
}
LABELS = {
    "rggb": "as captured (noisy RGGB), the session's demosaic (Malvar)",
    "rggb_hue": "as captured, the light frames demosaiced by constant hue (the experiments' default)",
    "rgb_dots": "dot frames from the RGB sensor",
    "rgb_white": "flat frames (white, R/G/B) from the RGB sensor",
    "rgb_hf": "PSP frames from the RGB sensor",
    "rgb_light": "PSP and flat frames (the light frames) from the RGB sensor",
    "noiseless_light": "the light frames noiseless, still RGGB (Malvar)",
    "noiseless_light_hue": "the light frames noiseless, still RGGB, constant hue",
    "rgb_all": "every fitted capture from the RGB sensor",
}


class BorrowedFrames(Session):
    """A session whose frames of some sequences are read from a donor session of the same plan
    (the same view simulated with another sensor); geometry, black and every other frame are its own.

    The donor must have the camera and projector sizes of the session and, for every borrowed
    frame, a frame of the same name (its file path without the extension)."""

    def __init__(self, root, donor: Session, sequences, **kw):
        super().__init__(root, **kw)
        self.donor = donor
        self.sequences = tuple(sequences)
        for attr in ("camera_shape", "projector_shape"):
            a, b = tuple(getattr(self, attr)), tuple(getattr(donor, attr))
            if a != b:
                raise SessionError(f"{donor.root}: {attr} {b} differs from {self.root}'s {a}; expected the same view")
        theirs = {}
        for s in self.sequences:
            for r in donor.select(s):
                key = Path(r["file"]).with_suffix("").as_posix()
                if key in theirs:
                    raise SessionError(f"{donor.root}: two frames named {key!r}; expected one per name")
                theirs[key] = r
        self._borrowed = {}
        for s in self.sequences:
            for r in self.select(s):
                key = Path(r["file"]).with_suffix("").as_posix()
                if key not in theirs:
                    raise SessionError(
                        f"{donor.root}: no frame {key!r} of sequence {s!r} to lend to {self.root}; "
                        "expected a session of the same capture plan"
                    )
                mine = {k: v for k, v in r.items() if k != "file"}
                other = {k: v for k, v in theirs[key].items() if k != "file"}
                if mine != other:
                    raise SessionError(
                        f"{donor.root}: frame {key!r} was captured as {other}, {self.root}'s as {mine}; "
                        "expected a session of the same capture plan"
                    )
                self._borrowed[r["file"]] = theirs[key]["file"]

    def read_file(self, file):
        if file in self._borrowed:
            return self.donor.read_file(self._borrowed[file])
        return super().read_file(file)


def _fit_row(session, own, part, basis, dec, view, fit, k):
    """Targets fitted on ``session``'s captures (some borrowed), relit and scored on ``own``'s:
    its relight captures, its R/G/B/W flats for the colour matrix, its noiseless images."""
    from sssjax import baselines
    from sssjax.jobs.evaluate import evaluate_view
    from sssjax.jobs.extract import fit_consistent

    t = time.time()
    targets, info, _ = fit_consistent(session, part, basis, k=k, decoded=dec, config=fit)
    preds = {"consistent": baselines.measured(part["coords"], targets, view["mask"].shape)}
    res = evaluate_view("view", own, predictors=preds, view=view, k=k, scale=1.0, band_rows=16, batch=512, fig_dir=None)
    return res, time.time() - t


def main(argv):
    opts = parse_arg(",".join(argv))
    only = str(opts.get("only", "")).split("+") if opts.get("only") else list(ROWS)
    unknown = [n for n in only if n not in ROWS]
    if unknown:
        raise SystemExit(f"only={opts['only']!r}: unknown row(s) {unknown}; expected '+'-joined names of {list(ROWS)}")
    size = str(opts.get("size", "default"))
    name = str(opts.get("view", "soap/back"))
    if name.count("/") != 1:
        raise SystemExit(f"view={name!r}: expected OBJECT/VIEW, e.g. soap/back")
    obj, side = name.split("/")
    rim = str(opts.get("rim", "soft"))
    if rim not in ("soft", "cut"):
        raise SystemExit(f"rim={rim!r}: expected 'soft' (the default simulator) or 'cut' (SimConfig.silhouette)")

    import dataclasses

    from hw.simulate import sim_config, simulate
    from sssjax import basis as basis_lib
    from sssjax import dotfit
    from sssjax.io.session import RawPipeline
    from sssjax.jobs.decode import decode_session
    from sssjax.jobs.extract import extract_session
    from sssjax.jobs.relight import view_inputs

    base = common.get_base_config(smoke=size == "smoke")
    root = Path(__file__).resolve().parent.parent / "runs" / "ablate_sensor"
    sensors = {"rggb": dict(cfa="RGGB"), "rgb": dict(cfa=None), "noiseless": dict(cfa="RGGB", noise=False)}
    for row in only:  # a table edit, caught before any work
        donor, seqs, light_demosaic = ROWS[row]
        if light_demosaic and not sensors[donor or "rggb"]["cfa"] and {"psp", "calib"} & set(seqs):
            raise SystemExit(
                f"row {row!r}: an RGB sensor's light frames cannot be demosaiced again by {light_demosaic}"
            )
    paths = {}
    tag = "" if rim == "soft" else "-cut"
    for sensor, kw in sensors.items():
        paths[sensor] = root / "sessions" / f"{obj}-{side}-{size}{tag}-{sensor}"
        cfg = dataclasses.replace(sim_config(base.sim.size, cfa=kw["cfa"])[0], silhouette=rim == "cut")
        simulate(
            paths[sensor], preset=obj, view=side, seed=base.sim.seed, size=base.sim.size,
            relight=list(base.sim.relight), progress=False, config=cfg, **kw,
        )  # fmt: skip
    pipeline = RawPipeline(median_size=base.data.median_size, demosaic=base.data.demosaic)
    own = Session(paths["rggb"], pipeline=pipeline)
    dec = decode_session(own)
    part = extract_session(own, k=base.data.k, decoded=dec)
    basis = basis_lib.fit_basis(part["targets"], 8, deltas=9)
    view = view_inputs(own)
    rows, ref = {}, None
    for row in only:
        donor, seqs, light_demosaic = ROWS[row]
        fit = dotfit.TargetFitConfig(**dict(base.data.target_fit, light_demosaic=light_demosaic))
        s = (
            own
            if donor is None
            else BorrowedFrames(paths["rggb"], Session(paths[donor], pipeline=pipeline), seqs, pipeline=pipeline)
        )
        res, secs = _fit_row(s, own, part, basis, dec, view, fit, base.data.k)
        ref = ref or res
        rows[row] = {p: m["noiseless"]["psnr"] for p, m in res["consistent"].items()}
        print(f"{row}: {' '.join(f'{v:.2f}' for v in rows[row].values())} ({secs:.0f} s)", flush=True)
    pats = list(next(iter(rows.values())))
    extra = {m: {p: ref[m][p]["noiseless"]["psnr"] for p in pats} for m in ("truth_decoded_geometry", "noise_floor")}
    lines = [
        f"# Consistent targets of {name} ({size}, rim {rim}) by capture; relit PSNR (dB) vs the noiseless image",
        "",
        "| targets fitted with | " + " | ".join(pats) + " |",
        "|---|" + "---|" * len(pats),
    ]
    for row, vals in rows.items():
        lines.append(f"| {LABELS[row]} | " + " | ".join(f"{vals[p]:.2f}" for p in pats) + " |")
    for m, label in (
        ("truth_decoded_geometry", "true footprints, decoded geometry"),
        ("noise_floor", "noise floor (the capture)"),
    ):
        lines.append(f"| {label} | " + " | ".join(f"{extra[m][p]:.2f}" for p in pats) + " |")
    text = "\n".join(lines) + "\n"
    stem = f"table_{size}_{obj}-{side}{tag}"
    (root / f"{stem}.md").write_text(text)
    (root / f"{stem}.json").write_text(json.dumps({"rows": rows, **extra}, indent=1))
    print(text)
    return rows, extra


if __name__ == "__main__":
    main(sys.argv[1:])
