"""What the evaluation's scores may see (docs/fidelity.md, "What the scores may see"): the span
baseline, the training-only basis and target scale, the oracle's noiseless frames."""

import json
import shutil

import numpy as np
import pytest

from sssjax import baselines, patterns


def test_span_relight_is_exact_for_patterns_in_the_span_of_a_linear_transport():
    """With captures made by any linear light transport T (camera = T @ projector, per channel), a
    pattern that is a combination of the captured frames' patterns is relit exactly as T applied to
    it; a pattern outside the span is not (its error is what the span baseline cannot explain)."""
    rng = np.random.default_rng(1)
    hp, wp, h, w = 8, 10, 6, 7
    t = rng.random((3, h * w, hp * wp)).astype(np.float64)

    def render(pat):
        return np.stack([(t[c] @ pat[..., c].reshape(-1)).reshape(h, w) for c in range(3)], -1)

    frame_pats = np.stack(
        [np.repeat(patterns.psp_fringe(hp, wp, period=4.0, step=n, steps=3)[..., None], 3, -1) for n in range(3)]
        + [np.ones((hp, wp, 3), np.float32)]
    )
    captures = np.stack([render(p) for p in frame_pats]).astype(np.float32)
    inside = 0.3 * frame_pats[0] - 0.2 * frame_pats[2] + 0.5 * frame_pats[3] * np.array([1.0, 0.2, 0.7])
    outside = patterns.checker(hp, wp, period=4)
    out = baselines.span_relight(captures, frame_pats, np.stack([inside, outside]))
    np.testing.assert_allclose(out[0], render(inside), rtol=1e-4, atol=1e-4)
    assert np.abs(out[1] - render(outside)).max() > 0.1 * np.abs(render(outside)).max()


def test_projector_coverage_counts_the_bilinear_taps_of_masked_pixels():
    """Each masked pixel with a finite correspondence adds 1 to each of the four projector pixels
    around it (inside the projector); unmasked and invalid pixels add nothing."""
    corr = np.array([[[1.5, 2.5], [0.2, 0.0]], [[np.nan, 1.0], [3.0, 3.0]]], np.float32)
    mask = np.array([[True, False], [True, True]])
    cov = baselines.projector_coverage(corr, mask, (4, 4))
    ref = np.zeros((4, 4), np.float32)
    for y, x in ((2, 1), (2, 2), (3, 1), (3, 2), (3, 3)):
        ref[y, x] += 1
    np.testing.assert_array_equal(cov, ref)


def _scaled_dots(src, dst, factor):
    """A copy of a session whose dot frames (raw samples above the black level) are scaled."""
    from sssjax.io import images

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("gt"))
    meta = json.loads((dst / "session.json").read_text())
    black = float(meta["camera"]["black_level"])
    for line in (dst / "frames.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if rec["sequence"] == "dots":
            path = dst / rec["file"]
            im = images.read_image(path)
            scaled = black + (im.astype(np.float64) - black) * factor
            images.write_image(path, np.clip(np.round(scaled), 0, np.iinfo(im.dtype).max).astype(im.dtype))
    return dst


@pytest.mark.slow
def test_changing_a_heldout_views_dots_changes_no_training_array(tmp_path, full_dots_session):
    """With soap/back held out, the basis, the target scale and every array of the training view
    (its targets, its dense coefficient map) are the same whatever soap/back's dot frames hold,
    while soap/back's own targets follow its dots; holding out an unknown name is an error."""
    from conftest import SMOKE_SHIFTS
    from hw.simulate import simulate
    from sssjax.dotfit import TargetFitConfig
    from sssjax.io.dataset import FootprintDataset
    from sssjax.jobs.extract import run_extract

    back = simulate(
        tmp_path / "soap-back", preset="soap", view="back", size="smoke", dot_shifts=SMOKE_SHIFTS, progress=False
    )
    changed = _scaled_dots(back, tmp_path / "soap-back-changed", 0.6)
    dsets = []
    for i, test_view in enumerate((back, changed)):
        out = run_extract(
            [str(full_dots_session), str(test_view)],
            str(tmp_path / f"ds{i}"),
            k=16,
            dtype="float32",
            progress=False,
            heldout=["soap/back"],
            fit=TargetFitConfig(iterations=3, gain_iterations=3),  # a short fit: the property is exact
        )
        dsets.append(FootprintDataset(out))
    a, b = dsets
    assert a.meta["basis_views"] == ["soap/front"]
    assert a.meta["target_scale"] == b.meta["target_scale"]
    np.testing.assert_array_equal(np.load(a.root / "basis.npy"), np.load(b.root / "basis.npy"))
    va, vb = np.asarray(a.arrays["view_id"]), np.asarray(b.arrays["view_id"])
    ta, tb = np.asarray(a.arrays["targets"]), np.asarray(b.arrays["targets"])
    np.testing.assert_array_equal(ta[va == 0], tb[vb == 0])
    np.testing.assert_array_equal(a.dense()["dense_coeffs"][0], b.dense()["dense_coeffs"][0])
    assert not np.allclose(ta[va == 1], tb[vb == 1])
    with pytest.raises(ValueError, match=r"held-out \['soap/side'\] match no session"):
        run_extract([str(full_dots_session)], str(tmp_path / "bad"), k=16, progress=False, heldout=["soap/side"])
    assert not (tmp_path / "bad").exists()


def test_fitted_views_leave_out_heldout_views_and_objects_and_explain_bad_names():
    """The basis is fitted on the views neither named nor of a named object; a name that matches no
    view, or holding out every view, is an error naming the problem."""
    from sssjax.jobs.extract import fitted_views

    views = [{"name": n, "object": n.split("/")[0]} for n in ("soap/front", "soap/back", "orange/front", "leaf/front")]
    assert fitted_views(views, ["soap/back", "leaf"]) == [0, 2]
    assert fitted_views(views, []) == [0, 1, 2, 3]
    with pytest.raises(ValueError, match=r"held-out \['lemon'\] match no session"):
        fitted_views(views, ["lemon"])
    with pytest.raises(ValueError, match="every session is held out"):
        fitted_views(views, ["soap", "orange", "leaf"])


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("refinement", "fast", r"config relight.refinement='fast': expected 'auto', 'image' or 'local'"),
        ("image_max_pixels", 0, r"config relight.image_max_pixels=0: expected a whole number of pixels >= 1"),
        ("image_max_pixels", 2.5, r"config relight.image_max_pixels=2.5: expected a whole number"),
        ("local_damping", 0.0, r"config relight.local_damping=0.0: expected a positive number"),
        ("local_damping", "0.1", r"config relight.local_damping='0.1': expected a positive number"),
        ("local_damping", float("nan"), r"config relight.local_damping=nan"),
    ],
)
def test_bad_refinement_choice_is_an_error_naming_the_key(key, value, match):
    """relight.refinement is 'auto', 'image' or 'local', relight.local_damping a positive finite
    number and relight.image_max_pixels a whole number >= 1 (a run's config.json can hold any
    type); anything else is an error naming the config key. The defaults are 'auto' (the image-wide
    refinement up to a 512 x 512 box), 0.1."""
    import ml_collections

    from sssjax.config import load_config
    from sssjax.jobs.relight import local_options

    c = load_config("experiments/paper.py:smoke")
    assert local_options(c) == {"refinement": "auto", "local_damping": 0.1, "image_max_pixels": 512 * 512}
    bad = ml_collections.ConfigDict(dict(c.to_dict(), relight=dict(c.relight.to_dict(), **{key: value})))
    with pytest.raises(ValueError, match=match):
        local_options(bad)


def test_auto_refinement_is_image_wide_up_to_its_box_size_then_local():
    """relight.refinement = 'auto' picks the image-wide solver while the object mask's bounding box
    (the solver's domain, inference.support_box) holds at most image_max_pixels pixels and the local
    one above; 'image' and 'local' are kept whatever the size; a run config stored without
    image_max_pixels (made before it) reads the base config's 512 x 512 (complete_config, as
    load_run does)."""
    from sssjax.base_config import complete_config
    from sssjax.config import load_config
    from sssjax.jobs.relight import choose_refinement, local_options

    mask = np.zeros((100, 120), bool)
    mask[10:40, 20:60] = True  # a 32 x 48 box (sides rounded up to 16)
    auto = {"refinement": "auto", "image_max_pixels": 32 * 48}
    assert choose_refinement(auto, mask) == "image"
    assert choose_refinement(dict(auto, image_max_pixels=32 * 48 - 1), mask) == "local"
    for fixed in ("image", "local"):
        assert choose_refinement(dict(auto, refinement=fixed, image_max_pixels=1), mask) == fixed
    stored = load_config("experiments/paper.py:smoke").to_dict()
    del stored["relight"]["image_max_pixels"]
    assert local_options(complete_config(stored))["image_max_pixels"] == 512 * 512


@pytest.mark.parametrize("key", ["gain_damping", "refine_damping"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_relight_damping_is_an_error_naming_the_key(key, value):
    """relight.gain_damping / relight.refine_damping must be positive finite numbers; anything else
    is an error naming the config key."""
    from sssjax.config import load_config
    from sssjax.jobs.relight import gain_options

    c = load_config("experiments/paper.py:smoke")
    assert gain_options(c)[key] > 0
    c.relight[key] = value
    with pytest.raises(ValueError, match=f"config relight.{key}="):
        gain_options(c)


@pytest.mark.parametrize("value", [0, -3, 2.5, "8", True])
def test_bad_relight_iterations_is_an_error_naming_the_key(value):
    """relight.iterations (the inference solves' PCG steps, 8 by default) must be a whole number
    >= 1; anything else is an error naming the config key. A run config stored before the key
    existed reads the base config's 8 (complete_config, as load_run does)."""
    import ml_collections

    from sssjax.base_config import complete_config
    from sssjax.config import load_config
    from sssjax.jobs.relight import gain_options

    c = load_config("experiments/paper.py:smoke")
    assert gain_options(c)["iterations"] == 8
    old = c.relight.to_dict()
    del old["iterations"]
    assert gain_options(complete_config(dict(c.to_dict(), relight=old)))["iterations"] == 8
    bad = ml_collections.ConfigDict(dict(c.to_dict(), relight=dict(old, iterations=value)))  # config.json: any type
    with pytest.raises(ValueError, match=r"config relight.iterations=.*expected a whole number of steps >= 1"):
        gain_options(bad)
