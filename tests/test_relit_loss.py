"""The relit-image loss (sssjax.relit_loss); adaptation through it is tests/test_adapt.py."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import CHILD_TIMEOUT, filtered_session, smoke_train_config
from sssjax import relit_loss as rl
from sssjax.jobs import relit_views
from sssjax.tiles import crop_tiles
from sssjax.splat import splat
from sssjax.train import build_model, make_predict

K, H, W, P, CIN, CROP = 8, 24, 24, 3, 18, 8


def cheap_params(model, k: int, cin: int, seed: int = 0):
    """Parameters shaped like ``model.init``'s (kernels N(0, 1/fan_in), norm scales 1, biases
    small): tracing the shapes with eval_shape avoids compiling the initialisers (seconds each
    on XLA CPU)."""
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, k, k, cin)))["params"]
    rng = np.random.default_rng(seed)

    def init(path, leaf):
        name = str(path[-1].key)
        if name == "kernel":
            fan_in = int(np.prod(leaf.shape[:-1]))
            return jnp.asarray(rng.normal(0, 1 / math.sqrt(fan_in), leaf.shape), jnp.float32)
        if name == "scale":
            return jnp.ones(leaf.shape, jnp.float32)
        return jnp.asarray(rng.normal(0, 0.05, leaf.shape), jnp.float32)

    return jax.tree_util.tree_map_with_path(init, shapes)


def synthetic_view(seed: int = 0) -> rl.RelitView:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    mask = (yy - 11) ** 2 + (xx - 14) ** 2 < 9.5**2  # touches the top, left and right borders
    return rl.RelitView(
        inputs=jnp.asarray(rng.random((H, W, CIN), np.float32)),
        energy=jnp.asarray(rng.random((H, W, 3), np.float32)),
        mask=jnp.asarray(mask),
        weights=jnp.asarray(rng.random((P, H, W, 3), np.float32)),
        captured=jnp.asarray(rng.random((P, H, W, 3), np.float32)),
    )


@pytest.fixture(scope="module")
def tiny():
    model, parameterisation = build_model({"name": "attention_unet", "features": (4, 8), "parameterisation": "raw"})
    return make_predict(model, parameterisation), cheap_params(model, K, CIN), model


@pytest.fixture(scope="module")
def view():
    return synthetic_view()


def brute_force_loss(params, predict, view, origin, crop):
    """Predict every pixel (tiles cut with NumPy), splat the whole image, crop, and sum the
    squared errors of the crop's object pixels over crop^2 x patterns x channels."""
    coords = np.argwhere(np.ones((H, W), bool))
    tiles = crop_tiles(np.asarray(view.inputs), coords, K)
    fp = np.asarray(jax.jit(predict)(params, jnp.asarray(tiles), view.energy.reshape(-1, 3))).reshape(H, W, K, K, 3)
    fp = fp * np.asarray(view.mask)[..., None, None, None]
    full = np.asarray(splat(jnp.asarray(fp), view.weights), np.float64)
    y0, x0 = origin
    m = np.asarray(view.mask)[y0 : y0 + crop, x0 : x0 + crop]
    captured = np.asarray(view.captured, np.float64)
    d = (full[:, y0 : y0 + crop, x0 : x0 + crop] - captured[:, y0 : y0 + crop, x0 : x0 + crop]) ** 2
    return (d * m[None, :, :, None]).sum() / (crop * crop * d.shape[0] * 3), full


@pytest.mark.slow
def test_crop_loss_equals_brute_force(tiny, view):
    """For fixed crops (inside the image and at each border, where the region is zero padded),
    the crop loss equals predicting all pixels, splatting the full image with the public splat,
    cropping and taking the object-masked squared error; relight_full equals that full splat; a pattern subset
    gives the brute-force loss of those patterns."""
    predict, params, _ = tiny
    f = jax.jit(lambda p, o: rl.crop_relit_loss(p, predict, view, o, k=K, crop=CROP))
    for origin in [(0, 0), (16, 16), (5, 9), (16, 0), (0, 16)]:
        want, full = brute_force_loss(params, predict, view, origin, CROP)
        np.testing.assert_allclose(float(f(params, jnp.array(origin))), want, rtol=2e-5)
    np.testing.assert_allclose(
        np.asarray(rl.relight_full(params, predict, view, k=K, chunk=100)), full, rtol=1e-5, atol=1e-6
    )
    sub = rl.take_patterns(view, [2, 0])
    want, _ = brute_force_loss(params, predict, sub, (5, 9), CROP)
    got = jax.jit(
        lambda p: rl.crop_relit_loss(p, predict, view, jnp.array([5, 9]), k=K, crop=CROP, patterns=jnp.array([2, 0]))
    )(params)
    np.testing.assert_allclose(float(got), want, rtol=2e-5)


@pytest.mark.slow
def test_sampled_crops_overlap_the_object(view):
    """Sampled crops always lie inside the image and contain object pixels, and they vary."""
    keys = jax.random.split(jax.random.key(0), 200)
    origins = np.asarray(jax.vmap(lambda kk: rl.sample_crop(kk, view.mask, crop=CROP))(keys))
    assert origins.min() >= 0 and origins[:, 0].max() <= H - CROP and origins[:, 1].max() <= W - CROP
    mask = np.asarray(view.mask)
    assert all(mask[y : y + CROP, x : x + CROP].any() for y, x in origins)
    assert len({tuple(o) for o in origins}) > 50


@pytest.mark.slow
def test_ground_truth_footprints_give_zero_loss(view):
    """With a predict that returns the true footprint of each pixel (identified by its input
    tile's centre), captures rendered from those footprints give a relit loss ~0 on any crop and
    pattern subset, and a perturbed footprint field gives a clearly positive one."""
    rng = np.random.default_rng(1)
    gt = jnp.asarray(rng.random((H, W, K, K, 3), np.float32))
    yy, xx = np.mgrid[0:H, 0:W]
    ids = np.zeros((H, W, CIN), np.float32)
    ids[..., 0], ids[..., 1] = yy, xx

    def predict_gt(table):
        def predict(params, tiles, energy):
            yx = jnp.round(tiles[:, K // 2, K // 2, :2]).astype(jnp.int32)
            return table[yx[:, 0], yx[:, 1]]

        return predict

    captured = splat(gt * view.mask[..., None, None, None], view.weights)
    v = view._replace(inputs=jnp.asarray(ids), captured=captured)
    scale = float(jnp.mean(captured**2))
    loss = jax.jit(
        lambda table, kk, n: rl.relit_loss(None, predict_gt(table), v, kk, k=K, crop=CROP, patterns_per_step=n),
        static_argnums=2,
    )
    for i in range(6):
        assert float(loss(gt, jax.random.key(i), 2 if i % 2 else None)) < 1e-10 * scale
    wrong = gt * (1 + 0.1 * jnp.asarray(rng.standard_normal(gt.shape), jnp.float32))
    assert float(loss(wrong, jax.random.key(0), None)) > 1e-5 * scale


@pytest.mark.slow
def test_gradient_matches_finite_differences(tiny, view, tmp_path):
    """In float64, the relit loss's gradient (through the U-Net and splat's custom VJP) matches
    central finite differences for a random direction in parameter space and for single
    parameters of the first and last layers (relative error < 1e-4)."""
    import flax.serialization

    _, params, _ = tiny
    (tmp_path / "params.msgpack").write_bytes(flax.serialization.to_bytes(params))
    np.savez(tmp_path / "view.npz", **view._asdict())
    script = textwrap.dedent(f"""
        import json, sys
        import jax
        jax.config.update("jax_enable_x64", True)
        import flax.serialization, jax.numpy as jnp, numpy as np
        from sssjax import relit_loss as rl
        from sssjax.train import build_model, make_predict
        spec = {{"name": "attention_unet", "features": (4, 8), "parameterisation": "raw"}}
        model, parameterisation = build_model(spec)
        predict = make_predict(model, parameterisation)
        params = flax.serialization.msgpack_restore(open(sys.argv[1] + "/params.msgpack", "rb").read())
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)
        z = np.load(sys.argv[1] + "/view.npz")
        view = rl.RelitView(**{{k: jnp.asarray(z[k], jnp.float64 if z[k].dtype != bool else bool) for k in z.files}})
        loss = jax.jit(lambda p: rl.relit_loss(p, predict, view, jax.random.key(3), k={K}, crop={CROP},
                                               patterns_per_step=2))
        grad = jax.grad(loss)(params)
        leaves, tree = jax.tree.flatten(params)
        rng = np.random.default_rng(0)
        dirs = [[rng.standard_normal(l.shape) for l in leaves]]
        for name in ("down_0", "head"):
            i = [j for j, (path, _) in enumerate(jax.tree_util.tree_flatten_with_path(params)[0])
                 if path[0].key == name and path[-1].key == "kernel"][0]
            d = [np.zeros(l.shape) for l in leaves]
            d[i].reshape(-1)[3] = 1.0
            dirs.append(d)
        out, eps = [], 1e-6
        for d in dirs:
            n = np.sqrt(sum((x ** 2).sum() for x in d))
            v = jax.tree.unflatten(tree, [jnp.asarray(x / n) for x in d])
            analytic = sum(float(jnp.sum(g * x)) for g, x in zip(jax.tree.leaves(grad), jax.tree.leaves(v)))
            lp = float(loss(jax.tree.map(lambda a, b: a + eps * b, params, v)))
            lm = float(loss(jax.tree.map(lambda a, b: a - eps * b, params, v)))
            out.append([analytic, (lp - lm) / (2 * eps)])
        print(json.dumps(out))
    """)
    r = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    pairs = json.loads(r.stdout.strip().splitlines()[-1])
    for analytic, numeric in pairs:
        assert abs(analytic) > 1e-8
        assert abs(analytic - numeric) <= 1e-4 * abs(analytic), pairs


@pytest.mark.slow
def test_relit_term_over_views(tiny, view):
    """make_relit_term picks one view per call: with two identical views it equals relit_loss
    on the view; with views of different shapes (lax.switch) it equals relit_loss on the view
    it picked, and both views get picked."""
    predict, params, _ = tiny
    small = rl.RelitView(
        *(a[..., :20, :20, :] if a.ndim >= 3 and a.shape[-1] in (3, CIN) else a[:20, :20] for a in view)
    )
    assert small.weights.shape == (P, 20, 20, 3) and small.mask.shape == (20, 20)
    same = jax.jit(lambda p, kk: rl.make_relit_term([view, view], k=K, crop=CROP)(p, predict, None, kk))
    mixed = jax.jit(lambda p, kk: rl.make_relit_term([view, small], k=K, crop=CROP)(p, predict, None, kk))
    ref = jax.jit(lambda p, v, kk: rl.relit_loss(p, predict, v, kk, k=K, crop=CROP))
    picked = set()
    for i in range(4):
        key = jax.random.key(i)
        k_view, k_loss = jax.random.split(key)
        np.testing.assert_allclose(float(same(params, key)), float(ref(params, view, k_loss)), rtol=1e-5)
        j = int(jax.random.randint(k_view, (), 0, 2))
        picked.add(j)
        want = ref(params, [view, small][j], k_loss)
        np.testing.assert_allclose(float(mixed(params, key)), float(want), rtol=1e-5)
    assert picked == {0, 1}


def test_loaded_view_units(full_dots_session, smoke_dataset):
    """A loaded view's captures are (frame - mean black) * target_scale, its weights the session's
    patterns at the decoded correspondence, its inputs the six HF frames; relight patterns named
    in exclude are left out."""
    from sssjax.io.session import Session

    scale = json.loads((Path(smoke_dataset) / "dataset.json").read_text())["target_scale"]
    s = Session(full_dots_session)
    v = relit_views.load_relit_view(s, target_scale=scale, exclude=("gradient",))
    names = [n for n, _ in relit_views.relit_records(s, exclude=("gradient",))]
    assert names[:6] == [f"psp_{d}_p4_s{i}" for d in "xy" for i in range(3)]
    assert names[6:] == ["red_white", "green_white"]
    assert v.weights.shape == (8, 64, 64, 3) and v.inputs.shape == (64, 64, 18)
    black = np.mean([s.read(r) for r in s.select("black")], axis=0)
    rec = s.select("relight")[1]
    np.testing.assert_allclose(np.asarray(v.captured[7]), (s.read(rec) - black) * scale, rtol=1e-5, atol=1e-6)
    hf = s.high_frequency_frames()
    np.testing.assert_allclose(np.asarray(v.inputs[..., 3:6]), hf[1], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(v.energy), (2 * hf.mean(0) - black) * scale, rtol=1e-4, atol=1e-5)
    # Weights: the pattern bilinearly sampled at the decoded correspondence (OpenCV's remap as peer).
    import cv2
    from sssjax.jobs.decode import decode_session

    corr = decode_session(s).correspondence
    pat = s.projected_pattern(s.select("relight")[0])
    want = cv2.remap(pat, corr[..., 0], corr[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    m = np.asarray(v.mask)
    np.testing.assert_allclose(np.asarray(v.weights[6])[m], want[m], atol=0.02)


@pytest.mark.slow
def test_dense_relit_loss_renders_what_the_tile_path_splats(view):
    """With a dense predictor (one pass over the region's window, FFT rendering in the basis) the
    crop loss and its gradient equal those of the tile path (each pixel's footprint reconstructed
    from the same coefficients and splatted), for coefficients absolute and per unit of light;
    the per-pixel model makes both paths see the same coefficients."""
    import flax.linen as nn

    from sssjax.models.dense import tile_predict

    class PixelHead(nn.Module):
        features: tuple = (4,)  # depth factor 1: any window size
        out: int = 9

        @nn.compact
        def __call__(self, x):
            return nn.softplus(nn.Dense(self.out)(x))

    model = PixelHead()
    params = model.init(jax.random.key(0), jnp.zeros((1, 2, 2, CIN)))["params"]
    basis = jax.random.uniform(jax.random.key(1), (3, K, K, 3)) / K  # positive: no clipping on the tile path
    origin = jnp.array([3, 5])
    for relative in (False, True):
        dense = rl.DenseRelit(model, basis, relative=relative, halo=2)
        f_dense = jax.jit(
            jax.value_and_grad(lambda p: rl.crop_relit_loss(p, None, view, origin, k=K, crop=CROP, dense=dense))
        )
        predict = tile_predict(model, basis, relative=relative)
        f_tile = jax.jit(jax.value_and_grad(lambda p: rl.crop_relit_loss(p, predict, view, origin, k=K, crop=CROP)))
        (l_d, g_d), (l_t, g_t) = f_dense(params), f_tile(params)
        np.testing.assert_allclose(float(l_d), float(l_t), rtol=1e-5)
        for a, b in zip(jax.tree.leaves(g_d), jax.tree.leaves(g_t)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-6 * float(np.abs(b).max()))
    with pytest.raises(ValueError, match="dense.basis"):
        rl.make_relit_term([view], k=K + 1, crop=CROP, dense=rl.DenseRelit(model, basis))


@pytest.mark.slow
def test_config_terms_build_the_dense_relit_term(smoke_dataset, full_dots_session):
    """For a dense config (the default model) with ``loss.weights.relit > 0``, config_terms builds
    the relit term on coefficient maps (no tile predictor needed): on the session's view it is
    finite, positive and has a non-zero gradient in the net's parameters; a negative
    ``loss.relit.halo`` is an error naming the key."""
    from sssjax.config import load_config
    from sssjax.io.dataset import FootprintDataset
    from sssjax.jobs.train import config_terms
    from sssjax.predictors import for_dataset

    config = load_config("paper:smoke")
    config.data.dataset = str(smoke_dataset)
    config.loss.weights.relit = 0.5
    config.loss.relit.update({"crop": 8, "patterns_per_step": 2})
    meta = json.loads((Path(smoke_dataset) / "dataset.json").read_text())
    view = relit_views.load_relit_view(full_dots_session, target_scale=meta["target_scale"])
    predictor = for_dataset(config, FootprintDataset(smoke_dataset))
    term = config_terms(config, meta, predictor, relit_views=[view])["relit"]
    params = cheap_params(predictor.model, 16, CIN)
    value, grads = jax.jit(jax.value_and_grad(lambda p: term(p, None, {}, jax.random.key(1))))(params)
    assert math.isfinite(float(value)) and float(value) > 0
    assert float(optax_norm(grads)) > 0
    config.loss.relit.halo = -1
    with pytest.raises(ValueError, match=r"loss\.relit\.halo=-1"):
        config_terms(config, meta, predictor, relit_views=[view])


def optax_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


@pytest.mark.slow
def test_training_with_relit_term_lowers_relit_loss(tmp_path, full_dots_session, smoke_dataset):
    """train_and_evaluate with extra_terms={"relit": make_relit_term(...)} and only the relit
    weight > 0 trains through splat: it logs loss/relit, and the relit loss on fixed crops of
    the session (mean of 8) ends below 0.7x its value for the initial parameters."""
    from sssjax.train import create_state, make_optimizer
    from sssjax.io.run import read_metrics
    from sssjax.jobs.train import train_and_evaluate
    from sssjax.io.run import restore_run as restore

    scale = json.loads((Path(smoke_dataset) / "dataset.json").read_text())["target_scale"]
    view = relit_views.load_relit_view(full_dots_session, target_scale=scale)
    config = smoke_train_config(smoke_dataset, train__steps=25, train__eval_every=1000, train__ckpt_every=25)
    config.loss.weights.footprint = 0.0
    config.loss.weights.relit = 1.0
    train_and_evaluate(
        config,
        tmp_path / "run",
        progress=False,
        extra_terms={"relit": rl.make_relit_term([view], k=16, crop=8, patterns_per_step=4)},
    )
    logged = [m for m in read_metrics(tmp_path / "run") if m["split"] == "train"]
    assert "loss/relit" in logged[0] and "loss/footprint" not in logged[0]
    params, predict, _ = restore(tmp_path / "run", config, {"k": 16, "in_channels": 18})
    model = predict.model
    init_key = jax.random.split(jax.random.key(int(config.train.seed)))[0]
    init = create_state(init_key, model, make_optimizer(config.optim), k=16, in_channels=18).params
    origins = jnp.stack([rl.sample_crop(jax.random.key(i), view.mask, crop=8) for i in range(8)])
    crops = jax.jit(
        lambda p: jnp.mean(jax.vmap(lambda o: rl.crop_relit_loss(p, predict, view, o, k=16, crop=8))(origins))
    )
    before, after = float(crops(init)), float(crops(params))
    print("relit loss on fixed crops: init", before, "trained", after)
    assert after < 0.7 * before


@pytest.mark.slow
def test_adaptation_step_lowers_the_relit_loss(tiny, view):
    """Adaptation's training pieces are the trainer's: the relit term that config_terms builds from
    relit_views and config.loss.relit (crop, patterns_per_step) equals make_relit_term's, and
    TrainState from given params (create_state) + make_optimizer + the donated make_train_step
    with footprint weight 0 and an empty batch lower the relit loss on fixed crops (mean of 8)
    below 0.9x its start in 30 steps, logging loss/relit and no loss/footprint."""
    import ml_collections

    from sssjax.jobs.train import config_terms
    from sssjax.train import create_state, make_optimizer, make_train_step

    predict, params, model = tiny
    from sssjax.predictors import get_predictor

    config = ml_collections.ConfigDict(
        {
            "model": {"name": "attention_unet", "features": (4, 8), "parameterisation": "raw", "max_log2": 1.0},
            "loss": {
                "name": "mse",
                "kwargs": {},
                "weights": {"footprint": 0.0, "relit": 1.0},
                "relit": {"crop": CROP, "patterns_per_step": 2, "halo": 8},
            },
            "optim": {"name": "adam", "lr": 3e-3, "clip_norm": 0.0},
        }
    )
    terms = config_terms(config, {"k": K}, get_predictor(config, None), relit_views=[view])
    assert set(terms) == {"relit"}
    ref = rl.make_relit_term([view], k=K, crop=CROP, patterns_per_step=2)
    key = jax.random.key(5)
    np.testing.assert_allclose(
        float(jax.jit(lambda p: terms["relit"](p, predict, {}, key))(params)),
        float(jax.jit(lambda p: ref(p, predict, {}, key))(params)),
        rtol=1e-6,
    )
    params = jax.tree.map(jnp.array, params)  # a copy: the step donates the state, not the fixture's params
    state = create_state(None, model, make_optimizer(config.optim), k=K, in_channels=CIN, params=params)
    assert int(state.step) == 0
    origins = jnp.stack([rl.sample_crop(jax.random.key(100 + i), view.mask, crop=CROP) for i in range(8)])
    crops = jax.jit(
        lambda p: jnp.mean(jax.vmap(lambda o: rl.crop_relit_loss(p, predict, view, o, k=K, crop=CROP))(origins))
    )
    start = float(crops(params))
    step = jax.jit(make_train_step(predict, config.loss, terms), donate_argnums=0)
    for _ in range(30):
        state, m = step(state, {}, jax.random.key(1))
    assert "loss/relit" in m and "loss/footprint" not in m and int(state.step) == 30
    end = float(crops(state.params))
    print("relit loss on fixed crops:", start, "->", end)
    assert end < 0.9 * start


def test_bad_input(tiny, view, tmp_path, full_dots_session):
    """Clear ValueErrors: a crop larger than the image (loss and term), a pattern subset larger
    than the view's patterns, inconsistent view arrays, relight captures asked of a session that
    has none (naming the session), and excluding a pattern the session does not have."""
    predict, params, _ = tiny
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="crop: a 25 x 25 crop is larger than view's 24 x 24"):
        rl.relit_loss(params, predict, view, key, k=K, crop=25)
    with pytest.raises(ValueError, match=r"crop: a 30 x 30 crop is larger than views\[0\]'s 24 x 24"):
        rl.make_relit_term([view], k=K, crop=30)
    with pytest.raises(ValueError, match="patterns_per_step: expected 1..3"):
        rl.relit_loss(params, predict, view, key, k=K, crop=CROP, patterns_per_step=4)
    with pytest.raises(ValueError, match="view.captured: expected shape"):
        rl.relit_loss(params, predict, view._replace(captured=view.captured[:2]), key, k=K, crop=CROP)
    with pytest.raises(ValueError, match="views: expected at least one"):
        rl.make_relit_term([], k=K, crop=CROP)
    norelight = filtered_session(Path(full_dots_session), tmp_path / "norelight", drop=("relight",))
    with pytest.raises(ValueError, match="norelight: no relight captures"):
        relit_views.load_relit_view(norelight, target_scale=1.0)
    with pytest.raises(ValueError, match="exclude names \\['checker'\\]"):
        relit_views.relit_records(full_dots_session, exclude=("checker",))
    with pytest.raises(ValueError, match="sequences: unknown \\['frames'\\]"):
        relit_views.relit_records(full_dots_session, sequences=("frames",))
    dots = relit_views.relit_records(full_dots_session, sequences=("dots",))  # the dot frames as relit images
    from sssjax.io.session import Session

    assert len(dots) == len(Session(full_dots_session).select("dots")) and dots[0][0].startswith("dots_")
    nodots = filtered_session(Path(full_dots_session), tmp_path / "nodots", drop=("dots",))
    with pytest.raises(ValueError, match="no dot captures"):
        relit_views.relit_records(nodots, sequences=("dots",))
    with pytest.raises(ValueError, match="target_scale"):
        relit_views.load_relit_view(full_dots_session, target_scale=0.0)


def test_experiment_configs():
    """experiments/relit_loss.py's arg picks the loss weights of each variant (footprint only,
    relit only, both) at a size; experiments/adapt.py builds on its footprint variant; an unknown
    variant is an error."""
    from sssjax.config import load_config

    want = {"footprint": (1.0, 0.0), "relit": (0.0, 1.0), "both": (1.0, 1e-3)}
    for variant, (wf, wr) in want.items():
        c = load_config(f"experiments/relit_loss.py:weights={variant},size=smoke")
        assert (c.loss.weights.footprint, c.loss.weights.relit) == (wf, wr)
        assert c.sim.size == "smoke" and c.data.split.heldout_views == ["soap/back"]
    c = load_config("experiments/adapt.py:size=smoke,holdout=gradient+oblique_5,steps=7")
    assert c.loss.weights.relit == 0.0 and list(c.adapt.holdout) == ["gradient", "oblique_5"] and c.adapt.steps == 7
    with pytest.raises(ValueError, match="weights must be one of"):
        load_config("experiments/relit_loss.py:weights=bogus")
