"""Attention U-Net footprint model: shapes, gates, conv implementations, training."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sssjax.models import AttentionGate, get_model
from sssjax.models import UNet, resolve_ops
from sssjax.models.layers import Conv3x3, GroupNorm, UpConv2x2, group_count
from sssjax.kernels import ops as native_ops

# compile-bound: built with most XLA optimizations off (tests/conftest.py, _xla_optimizations)
XLA_UNOPTIMIZED = True

FEATURES = (8, 16)
CIN = 18


def _tiles(k: int, *, b: int = 2, seed: int = 0) -> jax.Array:
    return jax.random.uniform(jax.random.key(seed), (b, k, k, CIN))


@pytest.fixture(scope="module")
def attn() -> tuple[nn.Module, dict]:
    model = get_model("attention_unet", features=FEATURES)
    params = model.init(jax.random.key(1), _tiles(16))["params"]
    return model, params


@pytest.fixture(scope="module")
def apply_jit(attn):
    model, _ = attn
    return jax.jit(lambda p, x: model.apply({"params": p}, x))


@pytest.mark.slow
@pytest.mark.parametrize("k", [16, 32])
def test_output_shape_and_nonnegative(attn, apply_jit, k: int) -> None:
    """The model maps (B, K, K, 18) tiles to (B, K, K, 3) finite, non-negative footprints
    for K = 16 and 32 (same parameters: the net is fully convolutional)."""
    _, params = attn
    y = np.asarray(apply_jit(params, _tiles(k, seed=k)))
    assert y.shape == (2, k, k, 3)
    assert np.all(np.isfinite(y)) and np.all(y >= 0)


@pytest.mark.slow
@pytest.mark.parametrize("activation", ["relu", "exp"])
def test_other_output_activations_nonnegative(activation: str) -> None:
    """relu and exp outputs are non-negative too; 'none' can go negative (it is linear)."""
    x = _tiles(16)
    model = UNet(features=FEATURES, output_activation=activation)
    variables = model.init(jax.random.key(2), x)
    y = model.apply(variables, x)
    assert np.all(np.asarray(y) >= 0)
    if activation == "exp":
        linear = UNet(features=FEATURES, output_activation="none")
        np.testing.assert_allclose(
            np.log(np.asarray(y)),
            np.asarray(linear.apply(variables, x)),
            rtol=1e-4,
            atol=1e-5,
        )


def test_attention_gates_are_not_identity(attn) -> None:
    """Every gate's alpha (sown as intermediates) has the skip's resolution, lies in (0, 1),
    varies over the image and is not all 1; zeroing a gate's psi kernel makes its alpha the
    constant sigmoid(b_psi) and changes the model's output."""
    model, params = attn
    x = _tiles(16)
    y, state = model.apply({"params": params}, x, mutable=["intermediates"])
    alphas = state["intermediates"]
    assert set(alphas) == {"gate_0"}
    (alpha,) = alphas["gate_0"]["attention"]
    alpha = np.asarray(alpha)
    assert alpha.shape == (2, 16, 16, 1)
    assert np.all((alpha > 0) & (alpha < 1))
    assert alpha.std() > 1e-3 and np.abs(alpha - 1).max() > 0.1

    zeroed = jax.tree_util.tree_map(lambda a: a, params)
    zeroed["gate_0"]["psi"]["kernel"] = jnp.zeros_like(params["gate_0"]["psi"]["kernel"])
    y0, state0 = model.apply({"params": zeroed}, x, mutable=["intermediates"])
    (alpha0,) = state0["intermediates"]["gate_0"]["attention"]
    b_psi = float(params["gate_0"]["psi"]["bias"][0])
    np.testing.assert_allclose(np.asarray(alpha0), 1 / (1 + np.exp(-b_psi)), rtol=1e-6)
    assert np.abs(np.asarray(y0) - np.asarray(y)).max() > 1e-4


@pytest.mark.slow
def test_attention_gate_matches_oktay_equations() -> None:
    """AttentionGate equals x * sigmoid(psi^T relu(W_x^T x + W_g^T g + b_g) + b_psi)
    (Oktay et al. 2018, eq. 1-2) in NumPy float64 when g has x's resolution, and with a
    coarser g equals the same formula on g resized to x's size (bilinearly as
    jax.image.resize, or by repetition for resample='nearest')."""
    kx, kg, kp = jax.random.split(jax.random.key(3), 3)
    x = jax.random.normal(kx, (2, 8, 8, 6))
    g = jax.random.normal(kg, (2, 8, 8, 10))
    gate = AttentionGate(4)
    p = gate.init(kp, x, g)["params"]
    apply = gate.apply
    got = np.asarray(apply({"params": p}, x, g))

    def ref(x, g):
        x, g = np.asarray(x, np.float64), np.asarray(g, np.float64)
        f = np.maximum(
            x @ np.asarray(p["W_x"]["kernel"]) + g @ np.asarray(p["W_g"]["kernel"]) + np.asarray(p["W_g"]["bias"]), 0.0
        )
        q = f @ np.asarray(p["psi"]["kernel"]) + np.asarray(p["psi"]["bias"])
        return x / (1 + np.exp(-q))

    np.testing.assert_allclose(got, ref(x, g), rtol=1e-5, atol=1e-6)
    g_coarse = jax.random.normal(kg, (2, 4, 4, 10))
    got = np.asarray(apply({"params": p}, x, g_coarse))
    g_up = jax.image.resize(g_coarse, (2, 8, 8, 10), method="bilinear")
    np.testing.assert_allclose(got, ref(x, g_up), rtol=1e-5, atol=1e-5)
    nearest = AttentionGate(4, resample="nearest")
    got = np.asarray(nearest.apply({"params": p}, x, g_coarse))
    g_rep = jnp.repeat(jnp.repeat(g_coarse, 2, axis=1), 2, axis=2)
    np.testing.assert_allclose(got, ref(x, g_rep), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="resample"):
        AttentionGate(4, resample="cubic").init(kp, x, g_coarse)


def test_vanilla_and_attention_param_trees(attn) -> None:
    """The vanilla U-Net has the attention net's parameters minus the gates."""
    _, params = attn
    vanilla = get_model("unet", features=FEATURES)
    vparams = vanilla.init(jax.random.key(1), _tiles(16))["params"]
    gates = {k for k in params if k.startswith("gate_")}
    assert gates == {"gate_0"}
    assert set(vparams) == set(params) - gates
    shapes = lambda t: jax.tree_util.tree_map(jnp.shape, t)  # noqa: E731
    assert shapes(vparams) == shapes({k: v for k, v in params.items() if k not in gates})
    y = vanilla.apply({"params": vparams}, _tiles(16))
    assert y.shape == (2, 16, 16, 3)


_IMPLS = ("im2col", "xla", "cpu") + (("native",) if native_ops.available() else ())


@pytest.mark.slow
@pytest.mark.parametrize("size", [2, 4, 9])
def test_im2col_conv_equals_nn_conv(size: int) -> None:
    """Conv3x3 with the 'im2col', 'xla', 'cpu' and 'native' ops has nn.Conv's parameter tree and,
    with the same parameters, equal nn.Conv(3x3, 'SAME') within 1e-5 (borders included)."""
    x = jax.random.normal(jax.random.key(4), (3, size, size + 1, 5))
    ref = nn.Conv(7, (3, 3), padding="SAME")
    p = ref.init(jax.random.key(5), x)
    want = np.asarray(ref.apply(p, x))
    for impl in _IMPLS:
        mine = Conv3x3(7, ops=resolve_ops(impl))
        assert jax.tree_util.tree_map(jnp.shape, mine.init(jax.random.key(5), x)) == (
            jax.tree_util.tree_map(jnp.shape, p)
        )
        np.testing.assert_allclose(np.asarray(mine.apply(p, x)), want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_matmul_upconv_equals_nn_conv_transpose() -> None:
    """UpConv2x2's matmul + depth-to-space form equals nn.ConvTranspose((2, 2), strides 2)
    with the same parameters within 1e-5."""
    x = jax.random.normal(jax.random.key(6), (2, 3, 4, 6))
    ref = nn.ConvTranspose(5, (2, 2), strides=(2, 2), padding="SAME")
    p = ref.init(jax.random.key(7), x)
    want = np.asarray(ref.apply(p, x))
    for impl in _IMPLS:
        mine = UpConv2x2(5, ops=resolve_ops(impl))
        p_mine = {"params": {"ConvTranspose_0": p["params"]}}
        assert jax.tree_util.tree_map(jnp.shape, mine.init(jax.random.key(7), x)) == (
            jax.tree_util.tree_map(jnp.shape, p_mine)
        )
        np.testing.assert_allclose(np.asarray(mine.apply(p_mine, x)), want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_conv_impls_share_checkpoints(attn, apply_jit) -> None:
    """The whole net has one parameter tree for conv_impl 'xla', 'im2col', 'cpu', 'native' and 'auto',
    and the same parameters give the same footprints (checkpoints are interchangeable)."""
    _, params = attn
    x = _tiles(16, seed=8)
    want = np.asarray(apply_jit(params, x))
    for impl in _IMPLS:
        model = get_model("attention_unet", features=FEATURES, conv_impl=impl)
        p = jax.eval_shape(model.init, jax.random.key(9), x)["params"]
        assert jax.tree_util.tree_map(jnp.shape, p) == jax.tree_util.tree_map(jnp.shape, params)
        got = np.asarray(model.apply({"params": params}, x))
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


@pytest.mark.skipif(not native_ops.available(), reason="native kernels unavailable")
def test_native_conv_rejects_float64() -> None:
    """conv_impl='native' on float64 input is a clear error naming the dtype and the choices that
    handle it, and 'auto' quietly uses XLA's conv for it (the relit loss's float64 checks)."""
    with jax.enable_x64(True):
        x = jnp.ones((1, 4, 4, 2), jnp.float64)
        mine = Conv3x3(16, ops=resolve_ops("native"), param_dtype=jnp.float64)
        with pytest.raises(ValueError, match="float32, got float64.*'auto' or 'xla'"):
            mine.init(jax.random.key(0), x)
        auto = Conv3x3(16, ops=resolve_ops("auto"), param_dtype=jnp.float64)
        y = auto.apply(auto.init(jax.random.key(0), x), x)
        assert y.dtype == jnp.float64


def test_jit_equals_eager(attn, apply_jit) -> None:
    """The jitted forward pass equals the eager one."""
    model, params = attn
    x = _tiles(16, seed=10)
    np.testing.assert_allclose(
        np.asarray(apply_jit(params, x)),
        np.asarray(model.apply({"params": params}, x)),
        rtol=1e-5,
        atol=1e-6,
    )


@pytest.mark.slow
def test_adam_overfits_fixed_batch(attn) -> None:
    """Thirty Adam steps on one fixed batch cut the MSE to under 60% of its initial value
    (the net can fit its data; about 37% is reached)."""
    model, params = attn
    x = _tiles(16, b=4, seed=11)
    # A learnable target: a blurred, positive function of the input.
    target = jax.nn.softplus(jnp.mean(x, axis=-1, keepdims=True) * 2 - 1) * jnp.ones((1, 1, 1, 3))
    tx = optax.adam(3e-2)

    @jax.jit
    def step(p, s):
        loss, g = jax.value_and_grad(lambda p: jnp.mean(jnp.square(model.apply({"params": p}, x) - target)))(p)
        u, s = tx.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    p, s = params, tx.init(params)
    first = None
    for _ in range(30):
        p, s, loss = step(p, s)
        first = float(loss) if first is None else first
    final = float(jnp.mean(jnp.square(model.apply({"params": p}, x) - target)))
    assert np.isfinite(final) and final < 0.6 * first, (first, final)


@pytest.mark.slow
def test_batch_norm_train_and_eval() -> None:
    """norm='batch': train=True updates batch_stats (mutable) with momentum 0.9 towards the
    batch mean of the first conv's output; train=False uses them without mutation."""
    x = _tiles(16, b=3, seed=12)
    model = UNet(features=FEATURES, norm="batch")
    variables = model.init(jax.random.key(13), x)
    assert "batch_stats" in variables
    y, updates = model.apply(variables, x, train=True, mutable=["batch_stats"])
    assert y.shape == (3, 16, 16, 3)
    kernel = variables["params"]["down_0"]["Conv3x3_0"]["kernel"]
    conv = jax.lax.conv_general_dilated(x, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    got = updates["batch_stats"]["down_0"]["BatchNorm_0"]["mean"]
    np.testing.assert_allclose(np.asarray(got), 0.1 * np.asarray(conv.mean(axis=(0, 1, 2))), rtol=1e-4, atol=1e-6)
    y_eval = model.apply({**variables, **updates}, x, train=False)
    assert y_eval.shape == (3, 16, 16, 3) and np.all(np.isfinite(np.asarray(y_eval)))


@pytest.mark.parametrize("norm", ["layer", "none"])
def test_other_norms(norm: str) -> None:
    """'layer' and 'none' norms build and run; 'none' gives the 3x3 convs a bias, the
    normalised variants do not (a bias before a norm is cancelled by it)."""
    x = _tiles(16)
    model = UNet(features=FEATURES, norm=norm)
    p = model.init(jax.random.key(14), x)["params"]
    assert ("bias" in p["down_0"]["Conv3x3_0"]) == (norm == "none")
    y = model.apply({"params": p}, x)
    assert y.shape == (2, 16, 16, 3) and np.all(np.isfinite(np.asarray(y)))


@pytest.mark.slow
def test_bfloat16_dtype_keeps_float32_params() -> None:
    """dtype=bfloat16 computes in bfloat16 while the parameters stay float32."""
    x = _tiles(16)
    model = UNet(features=FEATURES, dtype=jnp.bfloat16)
    p = model.init(jax.random.key(15), x)["params"]
    assert all(a.dtype == jnp.float32 for a in jax.tree_util.tree_leaves(p))
    assert model.apply({"params": p}, x).dtype == jnp.bfloat16


def test_group_count() -> None:
    """GroupNorm uses the largest divisor of the channel count that is <= 8."""
    assert [group_count(c) for c in (1, 3, 6, 8, 12, 16, 128)] == [1, 3, 6, 8, 6, 8, 8]


@pytest.mark.slow
@pytest.mark.parametrize("groups", [1, 4, 16])
def test_group_norm_equals_flax_group_norm(groups: int) -> None:
    """sssjax's GroupNorm (statistics from per-channel sums) has nn.GroupNorm's parameter
    tree, values (to 2e-6) and gradients wrt input and parameters (to 1e-5 relative), for
    1, 4 and 16 groups of a 16-channel input with a non-zero mean."""
    x = 3.0 * jax.random.normal(jax.random.key(0), (3, 8, 8, 16)) + 1.0
    ours, ref = GroupNorm(num_groups=groups), nn.GroupNorm(num_groups=groups)
    p = ref.init(jax.random.key(1), x)
    assert jax.tree.map(jnp.shape, ours.init(jax.random.key(1), x)) == jax.tree.map(jnp.shape, p)
    p = {"params": {"scale": jnp.linspace(0.5, 2.0, 16), "bias": jnp.linspace(-1.0, 1.0, 16)}}
    np.testing.assert_allclose(ours.apply(p, x), ref.apply(p, x), atol=2e-6)
    loss = lambda m: jax.grad(lambda p, x: jnp.sum(jnp.sin(m.apply(p, x))), argnums=(0, 1))(p, x)
    for a, b in zip(jax.tree_util.tree_leaves(loss(ours)), jax.tree_util.tree_leaves(loss(ref))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(b))))
    with pytest.raises(ValueError, match="not divisible"):
        GroupNorm(num_groups=3).init(jax.random.key(1), x)


@pytest.mark.slow
@pytest.mark.parametrize("impl", ["xla"] + (["native"] if native_ops.available() else []))
def test_group_norm_relu_equals_relu_of_flax_group_norm(impl: str) -> None:
    """GroupNorm(relu=True) (the conv block's fused norm + ReLU; one native kernel with
    conv_impl='native') equals relu(nn.GroupNorm) in values and in gradients wrt input and
    parameters."""
    x = 3.0 * jax.random.normal(jax.random.key(2), (3, 8, 8, 16)) + 1.0
    ours, ref = GroupNorm(num_groups=4, relu=True, ops=resolve_ops(impl)), nn.GroupNorm(num_groups=4)
    p = {"params": {"scale": jnp.linspace(0.5, 2.0, 16), "bias": jnp.linspace(-1.0, 1.0, 16)}}
    np.testing.assert_allclose(ours.apply(p, x), jax.nn.relu(ref.apply(p, x)), atol=2e-6)
    w = jax.random.normal(jax.random.key(3), x.shape)
    got = jax.grad(lambda p, x: jnp.sum(ours.apply(p, x) * w), argnums=(0, 1))(p, x)
    want = jax.grad(lambda p, x: jnp.sum(jax.nn.relu(ref.apply(p, x)) * w), argnums=(0, 1))(p, x)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(b))))


def test_bad_input_errors() -> None:
    """Bad model options and inputs raise ValueError naming the argument: unknown norm,
    output_activation, conv_impl, model name (listing valid names), an 'attention' kwarg to
    get_model, a non-4D x, and a K not divisible by 2**(depth-1)."""
    x = _tiles(16)
    key = jax.random.key(0)
    for field, value in [("norm", "instance"), ("output_activation", "tanh")]:
        with pytest.raises(ValueError, match=field):
            UNet(features=FEATURES, **{field: value}).init(key, x)
    with pytest.raises(ValueError, match="conv_impl"):
        get_model("attention_unet", features=FEATURES, conv_impl="fft")
    with pytest.raises(ValueError, match="attention_unet"):
        get_model("resnet")
    with pytest.raises(ValueError, match="attention"):
        get_model("unet", attention=True)
    with pytest.raises(ValueError, match="x must be"):
        UNet(features=FEATURES).init(key, x[0])
    with pytest.raises(ValueError, match="divisible"):
        UNet(features=(4, 8, 16)).init(key, jnp.zeros((1, 6, 6, CIN)))


def test_reshape_max_pool_gradient_shares_ties_like_jnp_max():
    """layers.reshape_max_pool_2x2 (a custom VJP whose share of each window's maxima comes from
    the forward pass) equals jnp.max of the 2x2 windows in value and in gradient, ties (ReLU
    zeros) included: the gradient is split equally between a window's equal maxima."""
    from sssjax.models.layers import reshape_max_pool_2x2

    rng = np.random.default_rng(0)
    x = jnp.asarray(np.maximum(rng.standard_normal((2, 6, 8, 3)), 0.0).astype(np.float32))  # many ties at 0
    weights = jnp.asarray(rng.standard_normal((2, 3, 4, 3)).astype(np.float32))

    def ref(v):
        return jnp.max(v.reshape(2, 3, 2, 4, 2, 3), axis=(2, 4))

    np.testing.assert_array_equal(np.asarray(reshape_max_pool_2x2(x)), np.asarray(ref(x)))
    got = jax.grad(lambda v: jnp.sum(reshape_max_pool_2x2(v) * weights))(x)
    want = jax.grad(lambda v: jnp.sum(ref(v) * weights))(x)
    assert np.any(np.asarray(ref(x)) == 0)  # windows of ties exist
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-7)
