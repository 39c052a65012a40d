"""The dot-consistent target fit on the rig's transport and on its reciprocal twin: which of its
inputs and options lose the dB (docs/fidelity.md, "The gap is the virtual rig's transport").

For each demo folder of ``demos`` (default the demo's and the reciprocal rig's, ``sssjax demo
--config paper:transport=reciprocal --out runs/demo-reciprocal``), it fits one view's targets as
``sssjax extract`` does (:func:`sssjax.jobs.extract.fit_consistent`, the dataset's basis and fit
options) with each variant below changed, relights the fitted coefficient map and scores it as
``sssjax evaluate`` scores its ``consistent`` baseline (against the noiseless image,
colour-corrected, inside the object mask; mean over the test patterns):

- ``default``: the dataset's fit;
- ``dots only``: no light frames (``extra_weight = 0``);
- ``dots only, background free``: and the pixels outside the mask with the whole basis;
- ``every PSP frame``: ``light_frames = "psp"``;
- ``dots only, 120 iterations``, ``smoothness 0.25`` / ``4``, ``damping 0.1``: the CGLS steps
  (40), the neighbour smoothness (1) and the damping (0.01) changed;
- ``noiseless dots``: the default fit of the simulator's noiseless dot and PSP frames
  (``gt/noiseless_frames.npy``) in place of the captures, where the view has them.

    python experiments/ablate_fit_transport.py [demos=runs/demo,runs/demo-reciprocal] [view=soap/back] [cut=1]

``cut=1``: the view simulated again (the demo's seed, size and transport) with the subsurface
light cut at the object's silhouette (``SimConfig.silhouette``), into
``runs/fit_transport/DEMO-cut``, and fitted with the demo's dataset. Prints a table (and writes
``runs/fit_transport.md``, or ``fit_transport_cut.md``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import common

VARIANTS = {
    "default": {},
    "dots only": {"extra_weight": 0.0},
    "dots only, background free": {"extra_weight": 0.0, "background": "free"},
    "every PSP frame": {"light_frames": "psp"},
    "dots only, 120 iterations": {"extra_weight": 0.0, "iterations": 120},
    "smoothness 0.25": {"smoothness": 0.25},
    "smoothness 4": {"smoothness": 4.0},
    "damping 0.1": {"damping": 0.1},
}


def noiseless_session(session):
    """``session`` reading the simulator's noiseless frames (and expected black) where it has them,
    or None without them."""
    import numpy as np

    from sssjax.io.ground_truth import read_ground_truth, read_noiseless_frames

    frames = read_noiseless_frames(session.root)
    if frames is None:
        return None
    black = np.asarray(read_ground_truth(session.root)["expected"]["black"])
    read = session.read
    session.read = lambda r: np.asarray(frames[r["file"]]) if r["file"] in frames else read(r)
    session.black_frame = lambda: black
    return session


def cut_session(session, root: Path, name: str) -> Path:
    """``session``'s view simulated again into ``root/OBJECT-VIEW`` (resumable) with the same seed,
    size, sensor, transport and relight patterns, the subsurface light cut at the silhouette."""
    import dataclasses

    from hw.simulate import sim_config, simulate

    rig = session.meta["rig"]
    obj, view = name.split("/")
    cfg = sim_config(rig["size"], cfa=session.cfa, reciprocal=rig.get("transport") == "reciprocal")[0]
    out = root / f"{obj}-{view}"
    relight = [Path(r["pattern"]).stem for r in session.select("relight")]
    simulate(out, preset=obj, view=view, seed=rig["seed"], size=rig["size"], cfa=session.cfa, relight=relight,
             config=dataclasses.replace(cfg, silhouette=True), noiseless_frames=True, progress=False)  # fmt: skip
    return out


def main(argv: list[str]) -> str:
    import numpy as np

    from sssjax import dotfit
    from sssjax.io.dataset import FootprintDataset
    from sssjax.io.session import RawPipeline, Session
    from sssjax.jobs import relight as rl
    from sssjax.jobs.decode import decode_session
    from sssjax.jobs.extract import extract_session, fit_consistent

    args = dict(a.split("=", 1) for a in argv if "=" in a)
    root = Path(__file__).resolve().parents[1]
    demos = [Path(d) if Path(d).is_absolute() else root / d for d in
             args.get("demos", "runs/demo,runs/demo-reciprocal").split(",")]  # fmt: skip
    name = args.get("view", "soap/back")
    cut = args.get("cut", "0")
    if cut not in ("0", "1"):
        raise SystemExit(f"cut={cut!r}: expected 0 (the demo's sessions) or 1 (the view again, cut at its silhouette)")
    for d in demos:
        if not (d / "dataset" / "dataset.json").is_file():
            raise SystemExit(f"demos: {d} has no dataset/dataset.json (a folder `sssjax demo --out` wrote)")
    cols = [*VARIANTS, "noiseless dots"]
    lines = [f"# The target fit of {name} by transport", "", "| demo | " + " | ".join(cols) + " |",
             "|---" + "|---" * len(cols) + "|"]  # fmt: skip
    for d in demos:
        ds = FootprintDataset(str(d / "dataset"))
        basis = np.load(d / "dataset" / "basis.npy")
        pipeline = RawPipeline.from_meta(ds.meta, f"{ds.root}/dataset.json")
        fields = set(dotfit.TargetFitConfig._fields)
        base = {k: v for k, v in ds.meta["target_fit"].items() if k in fields}
        folder = d / "sessions" / name.replace("/", "-")
        if cut == "1":
            folder = cut_session(Session(folder), root / "runs" / "fit_transport" / f"{d.name}-cut", name)
        session = Session(folder, pipeline=pipeline)
        dec = decode_session(session)
        part = extract_session(session, k=ds.k, decoded=dec)
        view = rl.view_inputs(session)
        methods = {}
        for label, change in VARIANTS.items():
            cfg = dotfit.TargetFitConfig(**{**base, **change})
            _, _, cmap = fit_consistent(session, part, basis, k=ds.k, decoded=dec, config=cfg)
            methods[label] = rl.lowrank_relighter(np.asarray(cmap, np.float32), basis, view, scale=1.0)
        quiet = noiseless_session(Session(folder, pipeline=pipeline))
        if quiet is not None:
            cfg = dotfit.TargetFitConfig(**base)
            _, _, cmap = fit_consistent(quiet, part, basis, k=ds.k, decoded=dec, config=cfg)
            methods["noiseless dots"] = rl.lowrank_relighter(np.asarray(cmap, np.float32), basis, view, scale=1.0)
        psnr = common.relit_psnr(name, session, view, ds, 1.0, methods)
        cells = [f"{np.mean(list(psnr[c].values())):.2f}" if c in psnr else "-" for c in cols]
        lines.append(f"| {d.name} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    return common.write_table(root / "runs" / ("fit_transport_cut.md" if cut == "1" else "fit_transport.md"), lines)


if __name__ == "__main__":
    main(sys.argv[1:])
