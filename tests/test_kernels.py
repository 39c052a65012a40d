"""Native CPU kernels (sssjax.kernels): values and gradients against XLA, sharding, build errors."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from sssjax.kernels import build, ops
from conftest import CHILD_TIMEOUT

pytestmark = pytest.mark.skipif(not ops.available(), reason="native kernels unavailable (no C++ compiler)")


def _xla_conv(x, w):
    return lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _rel(a, b) -> float:
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


@pytest.mark.slow
@pytest.mark.parametrize(
    "shape",
    [
        (2, 5, 10, 18, 16),  # odd height, width not a multiple of the pixel block, Cin 18
        (3, 4, 3, 5, 7),  # Cout padded to 16 lanes, tiny width
        (2, 8, 8, 16, 32),
        (1, 2, 2, 24, 64),  # bottleneck-like
        (2, 6, 12, 33, 48),  # Cin remainder in the kernel gradient, Cout 3 x 16
    ],
)
def test_conv3x3_matches_xla_values_and_vjp(shape) -> None:
    """conv3x3 equals lax.conv_general_dilated (NHWC/HWIO, 'SAME') and its VJP (dx, dw) equals
    XLA's within 1e-5 relative, for odd sizes, padded channel counts and every block width."""
    b, h, w, cin, cout = shape
    kx, kw, kd = jax.random.split(jax.random.key(sum(shape)), 3)
    x = jax.random.normal(kx, (b, h, w, cin))
    k = jax.random.normal(kw, (3, 3, cin, cout)) * 0.2
    dy = jax.random.normal(kd, (b, h, w, cout))
    y_ref, vjp_ref = jax.vjp(_xla_conv, x, k)
    y, vjp = jax.vjp(ops.conv3x3, x, k)
    assert y.shape == y_ref.shape and y.dtype == jnp.float32
    assert _rel(y, y_ref) < 1e-5
    for got, want in zip(vjp(dy), vjp_ref(dy)):
        assert got.shape == want.shape
        assert _rel(got, want) < 1e-5


def test_conv3x3_brute_force_border() -> None:
    """At the image border conv3x3 sums only the taps inside the image (zero padding): checked
    against an explicit loop over taps on a 3 x 4 image."""
    x = np.arange(1 * 3 * 4 * 2, dtype=np.float32).reshape(1, 3, 4, 2) / 10
    w = np.linspace(-1, 1, 3 * 3 * 2 * 16, dtype=np.float32).reshape(3, 3, 2, 16)
    want = np.zeros((1, 3, 4, 16), np.float32)
    for i in range(3):
        for j in range(4):
            for u in range(3):
                for v in range(3):
                    ii, jj = i + u - 1, j + v - 1
                    if 0 <= ii < 3 and 0 <= jj < 4:
                        want[0, i, j] += x[0, ii, jj] @ w[u, v]
    np.testing.assert_allclose(np.asarray(ops.conv3x3(jnp.asarray(x), jnp.asarray(w))), want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_conv3x3_cat_equals_conv_of_concatenation() -> None:
    """conv3x3_cat(x1, x2, w) equals XLA's conv of concatenate([x1, x2], -1), and its VJP gives
    the concatenation's gradient split back into (dx1, dx2) and the same dw, within 1e-5."""
    k1, k2, kw, kd = jax.random.split(jax.random.key(7), 4)
    x1 = jax.random.normal(k1, (2, 6, 10, 16))
    x2 = jax.random.normal(k2, (2, 6, 10, 5))
    w = jax.random.normal(kw, (3, 3, 21, 32)) * 0.2
    dy = jax.random.normal(kd, (2, 6, 10, 32))
    y_ref, vjp_ref = jax.vjp(lambda a, b, w: _xla_conv(jnp.concatenate([a, b], -1), w), x1, x2, w)
    y, vjp = jax.vjp(ops.conv3x3_cat, x1, x2, w)
    assert _rel(y, y_ref) < 1e-5
    for got, want in zip(vjp(dy), vjp_ref(dy)):
        assert got.shape == want.shape and _rel(got, want) < 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("shape", [(2, 4, 6, 16), (3, 2, 8, 5)])
def test_max_pool_matches_jnp_max_with_ties(shape) -> None:
    """max_pool_2x2 equals the 2x2 max of a reshape, and its gradient equals jnp.max's exactly,
    ties (ReLU zeros) sharing the gradient equally; checked on rectified data full of ties."""
    b, h, w, c = shape
    x = jnp.maximum(jax.random.normal(jax.random.key(3), shape), 0.0)
    # A tie between non-zero values too: window (0, 0) holds 0.5, 0, 0, 0.5.
    x = x.at[0, 0, 0, :].set(0.5).at[0, 1, 1, :].set(0.5).at[0, 0, 1, :].set(0.0).at[0, 1, 0, :].set(0.0)

    def ref(x):
        return jnp.max(x.reshape(b, h // 2, 2, w // 2, 2, c), axis=(2, 4))

    weights = jnp.arange(1.0, c + 1.0)
    np.testing.assert_array_equal(np.asarray(ops.max_pool_2x2(x)), np.asarray(ref(x)))
    got = jax.grad(lambda x: jnp.sum(ops.max_pool_2x2(x) * weights))(x)
    want = jax.grad(lambda x: jnp.sum(ref(x) * weights))(x)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)
    assert float(got[0, 0, 0, 0]) == pytest.approx(0.5)  # the tie split in two


@pytest.mark.slow
@pytest.mark.parametrize("shape", [(2, 3, 5, 8), (3, 1, 2, 17), (2, 16, 16, 32)])
def test_upsample_matches_jax_image_resize(shape) -> None:
    """upsample_2x_bilinear equals jax.image.resize(..., 'bilinear') at exactly twice the size
    (half-pixel centres, clamped edges; a 1-pixel-high image included), and its gradient equals
    resize's (the adjoint kernel)."""
    x = jax.random.normal(jax.random.key(shape[1]), shape)
    b, h, w, c = shape

    def ref(x):
        return jax.image.resize(x, (b, 2 * h, 2 * w, c), "bilinear")

    weights = jax.random.normal(jax.random.key(9), (b, 2 * h, 2 * w, c))
    assert _rel(ops.upsample_2x_bilinear(x), ref(x)) < 1e-6
    got = jax.grad(lambda x: jnp.sum(ops.upsample_2x_bilinear(x) * weights))(x)
    want = jax.grad(lambda x: jnp.sum(ref(x) * weights))(x)
    assert _rel(got, want) < 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("c", [32, 20])  # vector path (C a multiple of 16) and scalar path
def test_scale_shift_relu_matches_xla_and_grads(c: int) -> None:
    """scale_shift_relu(x, a, s) equals max(x a + s, 0) with per-sample, per-channel a and s,
    and its gradients in x, a and s equal XLA's (a and s: sums over the masked pixels)."""
    k1, k2, k3, k4 = jax.random.split(jax.random.key(c), 4)
    x = jax.random.normal(k1, (3, 5, 6, c))
    a = jax.random.normal(k2, (3, c))
    s = jax.random.normal(k3, (3, c))
    w = jax.random.normal(k4, (3, 5, 6, c))

    def ref(x, a, s):
        return jnp.maximum(x * a[:, None, None] + s[:, None, None], 0)

    np.testing.assert_allclose(np.asarray(ops.scale_shift_relu(x, a, s)), np.asarray(ref(x, a, s)), atol=1e-6)
    got = jax.grad(lambda *z: jnp.sum(ops.scale_shift_relu(*z) * w), (0, 1, 2))(x, a, s)
    want = jax.grad(lambda *z: jnp.sum(ref(*z) * w), (0, 1, 2))(x, a, s)
    for g, r in zip(got, want):
        assert _rel(g, r) < 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("k,m", [(8, 1), (16, 3), (18, 16), (32, 40)])
def test_dense_matches_dot_and_grads(k: int, m: int) -> None:
    """dense(x, w) equals x @ w, and its gradients equal jnp.dot's (the kernel gradient in the
    native X^T DY kernel, with M padded or the operands swapped when M is not 16-aligned)."""
    kx, kw = jax.random.split(jax.random.key(k * 100 + m))
    x = jax.random.normal(kx, (3, 5, 7, k))
    w = jax.random.normal(kw, (k, m))

    def loss(f):
        return lambda x, w: jnp.sum(jnp.sin(f(x, w)))

    np.testing.assert_allclose(np.asarray(ops.dense(x, w)), np.asarray(jnp.dot(x, w)), rtol=1e-6)
    got = jax.grad(loss(ops.dense), argnums=(0, 1))(x, w)
    want = jax.grad(loss(jnp.dot), argnums=(0, 1))(x, w)
    for g, r in zip(got, want):
        assert _rel(g, r) < 1e-5


@pytest.mark.slow
def test_ops_under_vmap() -> None:
    """Under jax.vmap the native ops equal XLA's: a mapped input with a shared kernel (folded
    into the batch axis), mapped kernels and per-example kernel gradients (one call per mapped
    element), and the max-pool's gradient."""
    x = jax.random.normal(jax.random.key(0), (3, 2, 8, 8, 16))
    w = jax.random.normal(jax.random.key(1), (3, 3, 16, 16)) * 0.2
    ws = jnp.stack([w, 2 * w, -w])
    assert _rel(jax.vmap(ops.conv3x3, (0, None))(x, w), jax.vmap(_xla_conv, (0, None))(x, w)) < 1e-5
    assert _rel(jax.vmap(ops.conv3x3)(x, ws), jax.vmap(_xla_conv)(x, ws)) < 1e-5

    def per_example(conv):
        return jax.vmap(jax.grad(lambda x, w: jnp.sum(jnp.sin(conv(x, w))), 1), (0, None))(x, w)

    assert _rel(per_example(ops.conv3x3), per_example(_xla_conv)) < 1e-5

    def pool_grad(pool):
        return jax.vmap(jax.grad(lambda x: jnp.sum(jnp.sin(pool(x)))))(x)

    ref_pool = lambda x: jnp.max(x.reshape(2, 4, 2, 4, 2, 16), axis=(2, 4))
    np.testing.assert_allclose(
        np.asarray(jax.jit(lambda x: pool_grad(ops.max_pool_2x2))(x)), np.asarray(pool_grad(ref_pool)), rtol=1e-6
    )


def test_dense_dot_general_falls_back() -> None:
    """dense_dot_general uses lax.dot_general unchanged for contractions it does not handle
    (batch dimensions, float64), so nn.Dense stays correct for any input."""
    x = jnp.ones((2, 3, 4))
    w = jnp.ones((2, 4, 5))
    y = ops.dense_dot_general(x, w, (((2,), (1,)), ((0,), (0,))))
    np.testing.assert_allclose(np.asarray(y), 4.0)
    with jax.enable_x64(True):
        y64 = ops.dense_dot_general(
            jnp.ones((3, 4), jnp.float64), jnp.ones((4, 2), jnp.float64), (((1,), (0,)), ((), ()))
        )
        assert y64.dtype == jnp.float64


_SHARDED = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    from jax import lax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
    from sssjax.kernels import ops
    assert len(jax.devices()) == 4
    x = jax.random.normal(jax.random.key(0), (8, 8, 8, 5))
    w = jax.random.normal(jax.random.key(1), (3, 3, 5, 16)) * 0.3
    v = jax.random.normal(jax.random.key(2), (16, 3)) * 0.3
    w2 = jax.random.normal(jax.random.key(3), (3, 3, 21, 16)) * 0.1
    xla_conv = lambda x, w: lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    xla_cat = lambda a, b, w: xla_conv(jnp.concatenate([a, b], -1), w)
    xla_pool = lambda x: jnp.max(x.reshape(8, 4, 2, 4, 2, 16), axis=(2, 4))
    xla_ssr = lambda x, a, s: jnp.maximum(x * a[:, None, None] + s[:, None, None], 0)
    def loss(conv, cat, pool, dot, ssr):
        def f(x, w, v):
            h = ssr(conv(x, w), 1.0 + 0.1 * x[:, 0, 0, :1] * jnp.ones(16), jnp.full((8, 16), 0.1))
            h = cat(h, x, w2)
            return jnp.sum(jnp.sin(dot(pool(h), v)))
        return f
    ref = jax.jit(jax.grad(loss(xla_conv, xla_cat, xla_pool, jnp.dot, xla_ssr), argnums=(0, 1, 2)))(x, w, v)
    mesh = Mesh(np.array(jax.devices()), ("batch",))
    xs = jax.device_put(x, NamedSharding(mesh, P("batch")))
    f = jax.jit(jax.grad(loss(ops.conv3x3, ops.conv3x3_cat, ops.max_pool_2x2, ops.dense, ops.scale_shift_relu),
                         argnums=(0, 1, 2)))
    got = f(xs, w, v)
    one = f(x, w, v)  # the same native ops, unsharded
    for g, r, o in zip(got, ref, one):
        assert float(jnp.max(jnp.abs(g - o)) / jnp.max(jnp.abs(o))) < 1e-5, (g, o)
        assert float(jnp.max(jnp.abs(g - r)) / jnp.max(jnp.abs(r))) < 1e-4, (g, r)
    assert got[0].sharding.spec == P("batch"), got[0].sharding
    hlo = f.lower(xs, w, v).compile().as_text()
    assert "all-gather" not in hlo, "an operand was gathered: the op ran unpartitioned"
    assert hlo.count("sssjax_conv3x3") >= 3 and "all-reduce" in hlo
    print("OK")
""")


@pytest.mark.slow
def test_sharded_over_four_host_devices() -> None:
    """Under jit with the batch sharded over 4 XLA host devices, the native conv, concatenating
    conv, max-pool, scale-shift-ReLU and dense ops give their unsharded gradients (1e-5) and XLA's
    (1e-4), keep the batch sharding, gather no operand (each device convolves its
    own shard) and all-reduce the kernel gradients."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    res = subprocess.run(
        [sys.executable, "-c", _SHARDED], env=env, capture_output=True, text=True, timeout=CHILD_TIMEOUT
    )
    assert res.returncode == 0 and "OK" in res.stdout, res.stderr[-3000:]


@pytest.mark.parametrize("shapes", [False, True])
def test_packed_solve_matches_the_xla_solve(shapes) -> None:
    """The native per-pixel solve (gains, then the damped Cholesky solve of the packed normal
    equations) gives sssjax.gather's XLA / LAPACK solve to float rounding, on a row of pixels that
    is not a multiple of the 16-pixel vector, the prior kept off the mask; and on pixels whose
    equations are 0 (no light) it keeps the prior's shape scaled by a finite gain."""
    from sssjax import gather

    rng = np.random.default_rng(0)
    h, w, r1, c = 3, 37, 7, 3
    ii, jj = gather._pair_index(r1)
    f = rng.standard_normal((c, r1, 12, h, w)).astype(np.float32)
    normal = np.einsum("crehw,crehw->crhw", f[:, ii], f[:, jj])
    normal[:, :, 0, :5] = 0.0  # five pixels without light
    rhs = f.sum(2) * 0.7
    rhs[:, :, 0, :5] = 0.0
    a = rng.standard_normal((h, w, r1, c)).astype(np.float32)
    mask = rng.random((h, w)) > 0.2
    mask[0, :5] = True
    args = [jnp.asarray(x) for x in (a, normal, rhs, mask)]
    kw = dict(gain_damping=0.01, shape_damping=0.1, shapes=shapes)
    want = np.asarray(gather._solve_rows(*args, **kw))
    got = np.asarray(jax.jit(lambda *x: ops.packed_solve(*x, **kw))(*args))
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5 * np.abs(want).max())
    np.testing.assert_array_equal(got[~mask], a[~mask])
    assert np.isfinite(got).all() and np.abs(got - a).max() > 0.1


def test_switch_values() -> None:
    """SSSJAX_NATIVE_KERNELS accepts on/off spellings and names itself when it gets anything else."""
    assert build.enabled({}) and build.enabled({"SSSJAX_NATIVE_KERNELS": "1"})
    assert not build.enabled({"SSSJAX_NATIVE_KERNELS": "0"}) and not build.enabled({"SSSJAX_NATIVE_KERNELS": "off"})
    with pytest.raises(ValueError, match="SSSJAX_NATIVE_KERNELS='maybe'"):
        build.enabled({"SSSJAX_NATIVE_KERNELS": "maybe"})


def test_missing_compiler_is_a_clear_error(tmp_path) -> None:
    """CXX naming no executable is a KernelBuildError that names CXX; nothing is written to the cache."""
    env = {"CXX": "no-such-compiler-xyz", "SSSJAX_KERNEL_CACHE": str(tmp_path / "cache")}
    with pytest.raises(build.KernelBuildError, match="CXX='no-such-compiler-xyz'"):
        build.build(env)
    assert not (tmp_path / "cache").exists()


def test_failed_compile_keeps_cache_clean(tmp_path) -> None:
    """A compiler that fails ('false') gives a KernelBuildError naming the source file, and
    leaves no partial library in the cache (builds are written to a temp file and renamed)."""
    cache = tmp_path / "cache"
    with pytest.raises(build.KernelBuildError, match="cpu_kernels.cc failed"):
        build.build({"CXX": "false", "SSSJAX_KERNEL_CACHE": str(cache)})
    assert list(cache.iterdir()) == []


def test_cache_key_changes_with_cpu_and_jaxlib(tmp_path, monkeypatch) -> None:
    """The cached library's name depends on the CPU's feature flags (a shared cache never hands
    one CPU another's -march=native build)."""
    env = {"SSSJAX_KERNEL_CACHE": str(tmp_path)}
    cxx = build.find_compiler({})
    a = build.library_path(cxx, env)
    monkeypatch.setattr(build, "_cpu_flags", lambda: "sse2")
    assert build.library_path(cxx, env) != a
    assert a.parent == tmp_path


def test_load_never_compiles(tmp_path, monkeypatch) -> None:
    """Loading the kernels (what resolving conv_impl='auto' does when a model is built) never runs
    the compiler: with an empty kernel cache it returns False with a warning naming
    `python -m sssjax.kernels`, and the cache stays empty."""
    monkeypatch.setenv("SSSJAX_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setenv("SSSJAX_NATIVE_KERNELS", "1")
    with pytest.warns(UserWarning, match="python -m sssjax.kernels"):
        assert build.load.__wrapped__() is False
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_auto_ops_are_resolved_at_construction() -> None:
    """get_model resolves conv_impl once: with the kernels built, 'auto' on the CPU gives the
    native ops (falling back to the 'cpu' XLA ops for float64), 'xla' gives XLA's, and off the
    CPU backend 'auto' is XLA's; the model carries the resolved ops, not a string."""
    from sssjax.models import get_model, resolve_ops

    assert get_model("attention_unet", features=(8, 16)).ops.name == "native"
    assert resolve_ops("auto").fallback.name == "cpu"
    assert get_model("attention_unet", features=(8, 16), conv_impl="xla").ops.name == "xla"
    assert resolve_ops("auto", backend="gpu").name == "xla"


@pytest.mark.slow
def test_switched_off_models_use_xla() -> None:
    """With SSSJAX_NATIVE_KERNELS=0 (or no compiler) conv_impl='auto' resolves to the XLA 'cpu' ops,
    the net still trains a step with finite gradients, and a direct native op says why
    it cannot run."""
    script = textwrap.dedent("""
        import jax, jax.numpy as jnp
        from sssjax.models import get_model
        from sssjax.models import resolve_ops
        from sssjax.kernels import ops
        assert not ops.available()
        assert resolve_ops("auto").name == "cpu"
        m = get_model("attention_unet", features=(8, 16))
        assert m.ops.name == "cpu"
        x = jnp.ones((2, 8, 8, 18))
        p = jax.jit(m.init)(jax.random.key(0), x)["params"]  # jitted: op by op it takes 20 s
        g = jax.jit(jax.grad(lambda p: jnp.mean(m.apply({"params": p}, x) ** 2)))(p)
        assert all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(g))
        try:
            ops.conv3x3(x, jnp.ones((3, 3, 18, 16)))
        except RuntimeError as e:
            assert "SSSJAX_NATIVE_KERNELS" in str(e), e
        else:
            raise AssertionError("native op ran while switched off")
        print("OK")
    """)
    env = dict(os.environ, SSSJAX_NATIVE_KERNELS="0", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=CHILD_TIMEOUT)
    assert res.returncode == 0 and "OK" in res.stdout, res.stderr[-3000:]
