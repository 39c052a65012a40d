"""experiments/ablate_sensor.py: a session that reads some sequences from a donor session."""

import json

import numpy as np
import pytest
from conftest import filtered_session, load_experiment

from sssjax.io.session import Session, SessionError


@pytest.fixture(scope="module")
def ablate_sensor():
    return load_experiment("ablate_sensor")


def test_borrowed_sequences_read_the_donor_and_the_rest_stay_own(ablate_sensor, full_dots_session, rgb_session):
    """The raw session with its PSP and flat frames lent by the RGB session of the same plan:
    those frames equal the donor's (RGB, no demosaic) exactly, its dot and black frames equal its
    own, and the donor is really different from it (so the test can fail)."""
    own = Session(full_dots_session)
    donor = Session(rgb_session)
    mixed = ablate_sensor.BorrowedFrames(full_dots_session, donor, ("psp", "calib"))
    for seq in ("psp", "calib"):
        for r_own, r_donor in zip(own.select(seq), donor.select(seq)):
            np.testing.assert_array_equal(mixed.read(r_own), donor.read(r_donor))
    hf = own.high_frequency_records()[0]
    assert np.abs(own.read(hf) - mixed.read(hf)).max() > 1e-3
    for seq in ("dots", "black"):
        r = own.select(seq)[0]
        np.testing.assert_array_equal(mixed.read(r), own.read(r))


def test_a_donor_of_another_plan_or_size_is_refused(ablate_sensor, full_dots_session, rgb_session, tmp_path):
    """A donor without one of the borrowed frames (the RGB session has 4 dot shifts, the raw one
    the full grid), with a frame of the same name captured otherwise, or with another camera size
    is an error naming the donor and what was expected."""
    donor = Session(rgb_session)
    with pytest.raises(SessionError, match=r"soap-front-rgb: no frame .* of sequence 'dots'.*same capture plan"):
        ablate_sensor.BorrowedFrames(full_dots_session, donor, ("dots",))
    forged = filtered_session(full_dots_session, tmp_path / "forged", drop=())
    lines = (forged / "frames.jsonl").read_text().splitlines()
    first_psp = next(i for i, line in enumerate(lines) if json.loads(line)["sequence"] == "psp")
    rec = json.loads(lines[first_psp])
    rec["exposure"] = 0.5  # the same file name, captured otherwise
    lines[first_psp] = json.dumps(rec)
    (forged / "frames.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError, match=r"forged: frame .* was captured as .*same capture plan"):
        ablate_sensor.BorrowedFrames(full_dots_session, Session(forged), ("psp",))
    other = filtered_session(rgb_session, tmp_path / "other", drop=())
    meta = json.loads((other / "session.json").read_text())
    meta["camera"]["height"] += 2
    (other / "session.json").write_text(json.dumps(meta))
    with pytest.raises(SessionError, match=r"other: camera_shape .* differs .*expected the same view"):
        ablate_sensor.BorrowedFrames(full_dots_session, Session(other), ("psp",))


def test_unknown_rows_and_views_are_refused_before_any_work(ablate_sensor):
    """`only=` with an unknown row, a `view=` without OBJECT/VIEW and an unknown `rim=` stop with
    the argument named."""
    with pytest.raises(SystemExit, match=r"only='rgb_bogus': unknown row\(s\) \['rgb_bogus'\]"):
        ablate_sensor.main(["only=rgb_bogus"])
    with pytest.raises(SystemExit, match=r"view='soap': expected OBJECT/VIEW"):
        ablate_sensor.main(["view=soap"])
    with pytest.raises(SystemExit, match=r"rim='hard': expected 'soft'.*'cut'"):
        ablate_sensor.main(["rim=hard"])
