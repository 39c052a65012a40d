"""Self-supervised adaptation through the relit-image loss (sssjax.jobs.adapt).

One adaptation (6 steps at lr 1e-3, logged every 3, checkpointed every 3) is shared by the tests
of this module: it is the report the first test reads and the uninterrupted curve the resume
test compares with, so the suite pays for three adaptations instead of four.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import filtered_session, smoke_train_config
from sssjax import relit_loss as rl
from sssjax.jobs import relit_views

pytestmark = pytest.mark.slow  # each adaptation compiles the tile model's relit term

ADAPT = dict(lr=1e-3, crop=8, log_every=3, ckpt_every=3, progress=False)
STEPS = 6


@pytest.fixture(scope="module")
def adapt_source(tmp_path_factory, full_dots_session, smoke_dataset):
    """A 5-step training run of the smoke dataset (tile model) and a copy of its session without
    the dot captures: ``(run folder, no-dots session)``."""
    from sssjax.jobs.train import train_and_evaluate

    root = tmp_path_factory.mktemp("adapt")
    config = smoke_train_config(smoke_dataset, train__steps=5, train__eval_every=1000, train__ckpt_every=5)
    train_and_evaluate(config, root / "run", progress=False)
    return root / "run", filtered_session(Path(full_dots_session), root / "nodots", drop=("dots",))


@pytest.fixture(scope="module")
def adapted(tmp_path_factory, adapt_source):
    """The source run adapted uninterrupted for :data:`STEPS` steps: ``(folder, returned report)``."""
    from sssjax.jobs.adapt import run_adapt

    run, nodots = adapt_source
    out = tmp_path_factory.mktemp("adapted") / "a"
    return out, run_adapt(run, nodots, out, steps=STEPS, **ADAPT)


def _run_config(run):
    """A run folder's config with its dataset found (as relight/evaluate read it)."""
    from sssjax.io.run import load_run_meta as load_run_config

    return load_run_config(run)[0]


def test_adaptation_writes_a_complete_report(tmp_path, adapt_source, adapted):
    """run_adapt restores a trained run, fine-tunes it on a session without dot captures using
    the relit loss (PSP HF frames and the non-held-out relight captures), and writes adapt.json
    (equal to what it returns) with finite before/after relit PSNR for every relight pattern (the
    held-out one marked) and the logged relit loss of steps 1, 3 and 6. The output folder is a run
    folder: its config trains the relit term alone (footprint weight 0) with Adam at the given lr
    and names the source; io.run.restore_run reads its step-6 checkpoint, whose params differ from the
    source run's (same tree), and relight's load_run reads the same params; no params.msgpack. An
    unknown held-out pattern is an error naming the session, before anything is written."""
    from sssjax.jobs.adapt import run_adapt
    from sssjax.io.run import read_metrics
    from sssjax.io.run import load_run, restore_run as restore

    run, nodots = adapt_source
    with pytest.raises(ValueError, match="nodots.*holdout names \\['checker'\\]"):
        run_adapt(run, nodots, tmp_path / "bad", steps=1, lr=1e-4, holdout=("checker",))
    assert not (tmp_path / "bad").exists()
    out, rep = adapted
    saved = json.loads((out / "adapt.json").read_text())
    assert saved["heldout_psnr_before"] == rep["heldout_psnr_before"]
    assert saved["heldout_psnr_after"] == rep["heldout_psnr_after"]
    assert not saved["session_has_dots"] and saved["holdout"] == ["gradient"]
    assert "gradient" not in saved["train_patterns"] and len(saved["train_patterns"]) == 8
    assert saved["adapted_step"] == STEPS and saved["resumed_from"] is None
    for when in ("before", "after"):
        assert set(saved[when]["patterns"]) == {"red_white", "green_white", "gradient"}
        for m in saved[when]["patterns"].values():
            assert math.isfinite(m["psnr"]) and math.isfinite(m["mse"]) and m["mse"] > 0
    for key in ("heldout_psnr_before", "heldout_psnr_after", "seen_psnr_before", "seen_psnr_after"):
        assert math.isfinite(saved[key])
    assert [e["step"] for e in saved["loss"]] == [1, 3, 6] and all(math.isfinite(e["loss"]) for e in saved["loss"])
    assert not (out / "params.msgpack").exists()

    config = _run_config(out)
    assert (config.loss.weights.footprint, config.loss.weights.relit) == (0.0, 1.0)
    assert config.loss.relit.crop == 8 and config.optim.lr == 1e-3 and config.train.steps == STEPS
    assert config.adapt.run == str(run.resolve()) and config.adapt.checkpoint_step == 5
    assert config.data.dataset == _run_config(run).data.dataset
    logged = [m for m in read_metrics(out) if m["split"] == "train"]
    assert "loss/relit" in logged[0] and "loss/footprint" not in logged[0]
    meta = {"k": 16, "in_channels": 18}
    params, _, step = restore(out, config, meta)
    src, _, src_step = restore(run, _run_config(run), meta)
    assert (step, src_step) == (STEPS, 5)
    assert jax.tree.structure(params) == jax.tree.structure(src)
    diffs = [float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(src))]
    assert max(diffs) > 0
    _, _, loaded, _, load_step = load_run(out)  # what `sssjax relight/evaluate --run OUT` read
    assert load_step == STEPS
    for x, y in zip(jax.tree.leaves(loaded), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_adaptation_resumes_and_refuses_other_settings(tmp_path, adapt_source, adapted):
    """Rerunning into an adapted folder is safe: with more steps it resumes from the newest
    checkpoint and continues the same loss curve as the uninterrupted adaptation (logged losses
    and final params within float tolerance); other settings (lr) or the source run folder as the
    output are clear errors that leave the folder as it was; and the adaptation's steps lower the
    relit loss of the training patterns on fixed crops."""
    from sssjax.jobs.adapt import run_adapt
    from sssjax.io.run import load_run

    run, nodots = adapt_source
    a, _ = adapted
    half = run_adapt(run, nodots, tmp_path / "b", steps=STEPS // 2, **ADAPT)
    full = run_adapt(run, nodots, tmp_path / "b", steps=STEPS, **ADAPT)
    assert half["adapted_step"] == STEPS // 2 and full["resumed_from"] == STEPS // 2 and full["adapted_step"] == STEPS
    uninterrupted = json.loads((a / "adapt.json").read_text())
    assert [e["step"] for e in full["loss"]] == [1, 3, 6] == [e["step"] for e in uninterrupted["loss"]]
    np.testing.assert_allclose([e["loss"] for e in full["loss"]], [e["loss"] for e in uninterrupted["loss"]], rtol=1e-4)
    pa, pb = load_run(a)[2], load_run(tmp_path / "b")[2]
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)

    keep = {p: p.read_bytes() for p in (tmp_path / "b").rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match="holds checkpoints trained with another config.*optim.lr"):
        run_adapt(run, nodots, tmp_path / "b", steps=STEPS, **dict(ADAPT, lr=3e-4))
    with pytest.raises(ValueError, match="--out .*: is the source run folder"):
        run_adapt(run, nodots, run, steps=1, lr=1e-4)
    assert {p: p.read_bytes() for p in (tmp_path / "b").rglob("*") if p.is_file()} == keep

    # The loss went down: the training patterns' relit loss on fixed crops, source vs adapted.
    config, meta, src, predict, _ = load_run(run)
    view = relit_views.load_relit_view(nodots, target_scale=float(meta["target_scale"]), exclude=("gradient",))
    origins = jnp.stack([rl.sample_crop(jax.random.key(i), view.mask, crop=8) for i in range(8)])
    crops = jax.jit(
        lambda p: jnp.mean(jax.vmap(lambda o: rl.crop_relit_loss(p, predict, view, o, k=16, crop=8))(origins))
    )
    before, after = float(crops(src)), float(crops(pa))
    print("relit loss of the training patterns on fixed crops: source", before, "adapted", after)
    assert after < before
