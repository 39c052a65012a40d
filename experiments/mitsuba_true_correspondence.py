"""The Mitsuba runs' evaluation through the renderer's own correspondence instead of the decoded one.

    python experiments/mitsuba_true_correspondence.py RUN OUT VIEW [VIEW ...]

Every decode the evaluation reads (its views, the oracle's fit, the refinement) has its
correspondence replaced by ``gt/correspondence`` (each pixel centre's first hit projected into the
projector) where the decode is valid and the truth finite; the oracle is fitted afresh, not read
from the dataset's cache. The run (its targets, basis and network) is the decoded one's. Used for
docs/fidelity.md ("The decoded correspondence"): does the decode's scattering bias cost the fine
patterns their dB?
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sssjax.io.ground_truth import read_ground_truth  # noqa: E402
from sssjax.jobs import adapt, decode, evaluate, extract, relight, relit_views  # noqa: E402


def through_true_correspondence(decode_session):
    """``decode_session`` with the result's correspondence, valid mask and object mask restricted
    to (and taken from) the session's ``gt/correspondence``."""

    def patched(session, config=decode.DecodeConfig(), *, cache=True):
        r = decode_session(session, config, cache=cache)
        truth = read_ground_truth(session.root)["correspondence"]
        ok = r.mask & np.isfinite(truth).all(-1)
        corr = np.where(ok[..., None], truth, np.nan).astype(np.float32)
        return dataclasses.replace(r, correspondence=corr, mask=ok, object_mask=r.object_mask & ok)

    return patched


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 3:
        raise SystemExit(__doc__)
    run, out, views = argv[0], argv[1], argv[2:]
    patched = through_true_correspondence(decode.decode_session)
    for mod in (decode, evaluate, extract, relit_views, relight, adapt):
        mod.decode_session = patched
    fit = evaluate.oracle_coefficients
    evaluate.cached_oracle_coefficients = lambda session, basis, fit_meta, *, k, light_frames, **_: fit(
        session, basis, fit_meta, k=k, light_frames=light_frames
    )
    evaluate.run_evaluate(run, out, progress=True, views=views)
    print(f"report: {Path(out) / 'report.md'}")


if __name__ == "__main__":
    main()
