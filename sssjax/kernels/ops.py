"""The U-Net's convolutions on XLA CPU through the native kernels, differentiable and batch-shardable.

:func:`conv3x3` computes exactly what ``lax.conv_general_dilated(x, w, (1, 1), "SAME",
dimension_numbers=("NHWC", "HWIO", "NHWC"))`` computes (``nn.Conv``'s cross-correlation),

    y[b, i, j, o] = sum_{u, v, c} xpad[b, i + u, j + v, c] * w[u, v, c, o],

with a custom VJP built from the same two kernels:

    dx = conv3x3(dy, w[::-1, ::-1].swapaxes(2, 3))                  (input gradient)
    dw[u, v, c, o] = sum_{b, i, j} xpad[b, i + u, j + v, c] dy[b, i, j, o]   (kernel gradient)

Why: XLA CPU lowers the kernel gradient of a 3x3 conv as a convolution over the batch axis with
layout transposes around it; at the U-Net's 32 x 32 and 16 x 16 layers that ran at 25-50
GFLOP/s against 90-120 for these kernels on one core (``bench_unet.py``, issue 5), and XLA's
forward conv is slow for 16 input channels (60 GFLOP/s) and at 2 x 2 (5 GFLOP/s).

:func:`conv3x3_cat` is the same conv of the channel concatenation of two inputs, which the kernels
build while zero-padding (the decoder's ``[gated skip, upsampled]``: no concatenation pass).
:func:`max_pool_2x2` is the 2x2 max-pool with ``jnp.max``'s gradient (ties share it): XLA fused
the pool's reshape into the GroupNorm + ReLU before it as a 6-D loop (8 ms per step at 32 x 32).

:func:`dense_dot_general` is ``lax.dot_general`` for a dense layer (``x (..., K) @ w (K, M)``,
the U-Net's 1x1 convs, attention gates, transposed convs and head) whose kernel gradient
``x^T dy`` runs in the native kernel: XLA CPU transposes both operands before that matmul
(contracting the long batch x pixels axis), which cost 15-20 ms of a ~200 ms training step.

Each FFI op is a ``custom_partitioning`` over the batch axis: under ``jit`` with a batch-sharded
input (data parallel over XLA host devices) every device convolves its own shard, and the
kernel gradient is summed over the devices (``psum``), as XLA's conv would be partitioned.
float32 only; callers fall back to XLA for other dtypes and off CPU (``supported``).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap
from jax.experimental.custom_partitioning import custom_partitioning
from jax.sharding import NamedSharding, PartitionSpec as P

from sssjax.kernels import build

Array = jax.Array

_LANES = 16  # output channels per vector in the C++ kernels


def available() -> bool:
    """The native kernels are built and registered and JAX's default backend is the CPU."""
    return jax.default_backend() == "cpu" and build.load()


def supported(x: Array, w: Array) -> bool:
    """:func:`conv3x3` handles these operands: float32, NHWC input, (3, 3, Cin, Cout) kernel."""
    return (
        x.dtype == jnp.float32
        and w.dtype == jnp.float32
        and x.ndim == 4
        and w.ndim == 4
        and w.shape[:2] == (3, 3)
        and w.shape[2] == x.shape[-1]
    )


def _require() -> None:
    """Register the FFI targets (built on first use); a clear error if that is impossible."""
    if not build.load():
        raise RuntimeError(
            "sssjax native kernels are unavailable (switched off by "
            f"{build.ENV_SWITCH}=0, or no C++ compiler / failed build: see the warning); "
            "use conv_impl='xla'"
        )


def _pad_channels(a: Array, multiple: int) -> Array:
    extra = -a.shape[-1] % multiple
    return a if extra == 0 else jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, extra)])


# --- the FFI calls, on whatever (local) shapes they are given ------------------------------------


def _ffi(target: str, shape: tuple | list[tuple], *args: Array, **attrs):
    """Call FFI ``target`` on ``args`` (and the handler's attributes ``attrs``, numpy scalars of
    the types it binds); ``shape`` of the result (a list: of each of several results), all in the
    dtype of the first argument."""
    _require()
    dtype = args[0].dtype
    out = (
        [jax.ShapeDtypeStruct(s, dtype) for s in shape]
        if isinstance(shape, list)
        else jax.ShapeDtypeStruct(shape, dtype)
    )
    return jax.ffi.ffi_call(target, out)(*args, **attrs)


def _fwd_call(*xs_and_w: Array) -> Array:
    """3x3 conv of one input, or of two concatenated on the channel axis (``_fwd2``)."""
    *xs, w = xs_and_w
    o = w.shape[-1]
    wp = _pad_channels(w, _LANES)
    target = "sssjax_conv3x3_fwd" if len(xs) == 1 else "sssjax_conv3x3_fwd2"
    y = _ffi(target, xs[0].shape[:3] + (wp.shape[-1],), *xs, wp)
    return y if wp.shape[-1] == o else y[..., :o]


def _wgrad_call(*xs_and_dy: Array) -> Array:
    *xs, dy = xs_and_dy
    o = dy.shape[-1]
    dyp = _pad_channels(dy, _LANES)
    target = "sssjax_conv3x3_wgrad" if len(xs) == 1 else "sssjax_conv3x3_wgrad2"
    dw = _ffi(target, (3, 3, sum(x.shape[-1] for x in xs), dyp.shape[-1]), *xs, dyp)
    return dw if dyp.shape[-1] == o else dw[..., :o]


def _tn_call(x: Array, dy: Array) -> Array:
    """``x (N, K)^T dy (N, M) -> (K, M)``; the narrower side is padded to 16 lanes (or swapped)."""
    k, m = x.shape[1], dy.shape[1]
    if m % _LANES and k % _LANES == 0:  # e.g. the head (M = 3): compute (dy^T x)^T instead
        return _tn_call(dy, x).T
    dyp = _pad_channels(dy, _LANES)
    out = _ffi("sssjax_matmul_tn", (k, dyp.shape[1]), x, dyp)
    return out if dyp.shape[1] == m else out[:, :m]


def _pool_call(x: Array) -> Array:
    b, h, w, c = x.shape
    return _ffi("sssjax_maxpool2", (b, h // 2, w // 2, c), x)


def _pool_bwd_call(x: Array, y: Array, dy: Array) -> Array:
    return _ffi("sssjax_maxpool2_bwd", x.shape, x, y, dy)


def _up_call(x: Array) -> Array:
    b, h, w, c = x.shape
    return _ffi("sssjax_upsample2", (b, 2 * h, 2 * w, c), x)


def _up_bwd_call(dy: Array) -> Array:
    b, h, w, c = dy.shape
    return _ffi("sssjax_upsample2_bwd", (b, h // 2, w // 2, c), dy)


def _ssr_call(x: Array, a: Array, s: Array) -> Array:
    return _ffi("sssjax_scale_shift_relu", x.shape, x, a, s)


def _ssr_bwd_call(x: Array, y: Array, dy: Array, a: Array) -> tuple[Array, Array, Array]:
    return tuple(_ffi("sssjax_scale_shift_relu_bwd", [x.shape, a.shape, a.shape], x, y, dy, a))


# --- batch partitioning ----------------------------------------------------------------------------


def _batch_axes(sharding) -> tuple:
    """Mesh axes that shard dimension 0 of an operand (``()`` when it is not sharded)."""
    if not isinstance(sharding, NamedSharding) or not len(sharding.spec):
        return ()
    first = sharding.spec[0]
    if first is None:
        return ()
    return tuple(first) if isinstance(first, tuple) else (first,)


def _spec(axes: tuple, rank: int) -> P:
    lead = None if not axes else (axes[0] if len(axes) == 1 else axes)
    return P(lead, *([None] * (rank - 1)))


def _batch_partitioned(call: Callable, rule: str) -> Callable:
    """``call`` as a ``custom_partitioning`` that shards only the batch factor (the first factor of
    the first operand in the einsum-like ``rule``): operands and results that carry it are split
    over the batch's mesh axes, the others replicated, and every device runs ``call`` on its
    shard. A result without the batch factor (a kernel gradient: a sum over the batch) is summed
    over the devices with ``psum``."""
    operands, results = (part.strip() for part in rule.split("->"))
    operand_factors = [op.split() for op in operands.split(",")]
    result_factors = [r.split() for r in results.split(",")]
    batch = operand_factors[0][0]
    batched = [f[0] == batch for f in operand_factors]
    reduced = [batch not in r for r in result_factors]
    order = [f for op in operand_factors + result_factors for f in op]
    others = tuple(dict.fromkeys(f for f in order if f != batch))  # in order of appearance (Shardy)
    multi = len(result_factors) > 1
    op = custom_partitioning(call)

    def result_shardings(mesh, axes, result_shape):
        shapes = result_shape if multi else (result_shape,)
        out = tuple(NamedSharding(mesh, P() if red else _spec(axes, len(r.shape))) for r, red in zip(shapes, reduced))
        return out if multi else out[0]

    def infer(mesh, arg_shapes, result_shape):
        return result_shardings(mesh, _batch_axes(arg_shapes[0].sharding), result_shape)

    def partition(mesh, arg_shapes, result_shape):
        axes = _batch_axes(arg_shapes[0].sharding)
        args = tuple(
            NamedSharding(mesh, _spec(axes, len(a.shape)) if on else P()) for a, on in zip(arg_shapes, batched)
        )

        def lower(*xs):
            ys = call(*xs)
            ys = ys if multi else (ys,)
            ys = tuple(jax.lax.psum(y, axes) if red and axes else y for y, red in zip(ys, reduced))
            return ys if multi else ys[0]

        return mesh, lower, result_shardings(mesh, axes, result_shape), args

    reduction = {"reduction_factors": (batch,)} if any(reduced) else {}
    op.def_partition(
        infer_sharding_from_operands=infer,
        partition=partition,
        sharding_rule=rule,
        need_replication_factors=others,
        **reduction,
    )
    return _vmappable(op, batched, reduced, multi)


def _vmappable(op: Callable, batched: list[bool], reduced: list[bool], multi: bool) -> Callable:
    """``op`` under ``jax.vmap``: the mapped axis is folded into the batch axis (one call) when
    only batch-major operands are mapped and no result sums over the batch; otherwise (mapped
    kernels, kernel gradients) one call per mapped element (``lax.map``)."""

    @custom_vmap
    def f(*xs):
        return op(*xs)

    @f.def_vmap
    def rule(axis_size, in_batched, *xs):
        out_batched = (True,) * len(reduced) if multi else True
        if all(on or not mapped for on, mapped in zip(batched, in_batched)) and not any(reduced):
            full = [
                x if mapped else jnp.broadcast_to(x, (axis_size,) + x.shape) if on else x
                for x, on, mapped in zip(xs, batched, in_batched)
            ]
            merged = [x.reshape((-1,) + x.shape[2:]) if on else x for x, on in zip(full, batched)]
            ys = op(*merged)
            ys = ys if multi else (ys,)
            ys = tuple(y.reshape((axis_size, -1) + y.shape[1:]) for y in ys)
            return (ys if multi else ys[0]), out_batched
        mapped_args = tuple(x for x, m in zip(xs, in_batched) if m)

        def one(args):
            it = iter(args)
            return op(*[next(it) if m else x for x, m in zip(xs, in_batched)])

        return jax.lax.map(one, mapped_args), out_batched

    return f


_fwd = _batch_partitioned(_fwd_call, "b h w c, u v c o -> b h w o")
_fwd2 = _batch_partitioned(_fwd_call, "b h w c, b h w d, u v e o -> b h w o")
_wgrad = _batch_partitioned(_wgrad_call, "b h w c, b h w o -> u v c o")
_wgrad2 = _batch_partitioned(_wgrad_call, "b h w c, b h w d, b h w o -> u v e o")
_tn = _batch_partitioned(_tn_call, "n k, n m -> k m")
_ssr = _batch_partitioned(_ssr_call, "b h w c, b c, b c -> b h w c")
_ssr_bwd_p = _batch_partitioned(_ssr_bwd_call, "b h w c, b h w c, b h w c, b c -> b h w c, b c, b c")
_up = _batch_partitioned(_up_call, "b h w c -> b i j c")
_up_bwd = _batch_partitioned(_up_bwd_call, "b i j c -> b h w c")
_pool = _batch_partitioned(_pool_call, "b h w c -> b i j c")
_pool_bwd = _batch_partitioned(_pool_bwd_call, "b h w c, b i j c, b i j c -> b h w c")


# --- the differentiable ops ---------------------------------------------------------------------------


@jax.custom_vjp
def conv3x3(x: Array, w: Array) -> Array:
    """3x3 'SAME' cross-correlation, ``(B, H, W, Cin) x (3, 3, Cin, Cout) -> (B, H, W, Cout)``.

    Equal (to float32 rounding) to ``lax.conv_general_dilated`` with NHWC/HWIO/NHWC dimension
    numbers; float32 on the CPU backend only (check :func:`available` and :func:`supported`).
    """
    return _fwd(x, w)


def _conv3x3_fwd(x, w):
    return _fwd(x, w), (x, w)


def _conv3x3_bwd(res, dy):
    x, w = res
    w_t = jnp.swapaxes(w[::-1, ::-1], 2, 3)  # (3, 3, Cout, Cin), flipped
    return _fwd(dy, w_t), _wgrad(x, dy)


conv3x3.defvjp(_conv3x3_fwd, _conv3x3_bwd)


@jax.custom_vjp
def conv3x3_cat(x1: Array, x2: Array, w: Array) -> Array:
    """``conv3x3(concatenate([x1, x2], -1), w)`` without materialising the concatenation (the
    decoder's ``[gated skip, upsampled]`` input): the kernels concatenate while zero-padding."""
    return _fwd2(x1, x2, w)


def _conv3x3_cat_fwd(x1, x2, w):
    return _fwd2(x1, x2, w), (x1, x2, w)


def _conv3x3_cat_bwd(res, dy):
    x1, x2, w = res
    c1 = x1.shape[-1]
    w_t = jnp.swapaxes(w[::-1, ::-1], 2, 3)  # (3, 3, Cout, C1 + C2)
    dx = _fwd(dy, w_t)  # one conv to C1 + C2 channels: wider output blocks than two halves
    return dx[..., :c1], dx[..., c1:], _wgrad2(x1, x2, dy)


conv3x3_cat.defvjp(_conv3x3_cat_fwd, _conv3x3_cat_bwd)


@jax.custom_vjp
def dense(x: Array, w: Array) -> Array:
    """``x (..., K) @ w (K, M) -> (..., M)`` (XLA's matmul) with the kernel gradient in the native kernel."""
    return jnp.dot(x, w)


def _dense_fwd(x, w):
    return jnp.dot(x, w), (x, w)


def _dense_bwd(res, dy):
    x, w = res
    k, m = w.shape
    return jnp.dot(dy, w.T), _tn(x.reshape(-1, k), dy.reshape(-1, m))


dense.defvjp(_dense_fwd, _dense_bwd)


def dense_dot_general(lhs: Array, rhs: Array, dimension_numbers, precision=None, preferred_element_type=None) -> Array:
    """Drop-in ``lax.dot_general`` for ``nn.Dense(dot_general=...)``: :func:`dense` for float32
    ``(..., K) x (K, M)`` contractions, else ``lax.dot_general`` unchanged."""
    (lc, rc), (lb, rb) = dimension_numbers
    if (
        tuple(lc) == (lhs.ndim - 1,)
        and tuple(rc) == (0,)
        and not lb
        and not rb
        and rhs.ndim == 2
        and lhs.dtype == rhs.dtype == jnp.float32
        and precision is None
        and preferred_element_type in (None, jnp.float32)
    ):
        return dense(lhs, rhs)
    return jax.lax.dot_general(
        lhs, rhs, dimension_numbers, precision=precision, preferred_element_type=preferred_element_type
    )


@jax.custom_vjp
def max_pool_2x2(x: Array) -> Array:
    """2x2 stride-2 max-pool of ``(B, H, W, C)`` (``H``, ``W`` even) to ``(B, H/2, W/2, C)``;
    the gradient is ``jnp.max``'s (ties share it equally)."""
    return _pool(x)


def _max_pool_fwd(x):
    y = _pool(x)
    return y, (x, y)


def _max_pool_bwd(res, dy):
    x, y = res
    return (_pool_bwd(x, y, dy),)


max_pool_2x2.defvjp(_max_pool_fwd, _max_pool_bwd)


@jax.custom_vjp
def scale_shift_relu(x: Array, a: Array, s: Array) -> Array:
    """``max(x * a[:, None, None] + s[:, None, None], 0)`` for ``x (B, H, W, C)``, ``a, s (B, C)``:
    GroupNorm's per-sample affine map fused with the ReLU after it. XLA fused the statistics'
    ``rsqrt`` and the coefficient algebra into every element of that loop (1.4-2.3 ms per
    32 x 32 x 16 layer, batch 64) and re-ran it for each consumer."""
    return _ssr(x, a, s)


def _ssr_fwd(x, a, s):
    y = _ssr(x, a, s)
    return y, (x, a, y)


def _ssr_bwd(res, dy):
    x, a, y = res
    return _ssr_bwd_p(x, y, dy, a)


scale_shift_relu.defvjp(_ssr_fwd, _ssr_bwd)


@jax.custom_vjp
def upsample_2x_bilinear(x: Array) -> Array:
    """``(B, h, w, C) -> (B, 2h, 2w, C)`` bilinear with half-pixel centres and clamped edges
    (``jax.image.resize(..., "bilinear")`` for an exact factor 2: the attention gates'
    resampling of ``W_g g``); linear, so its VJP is the adjoint kernel. XLA ran the gradient of
    the slice-and-stack form as a dozen small pads (~14 ms of a 210 ms training step)."""
    return _up(x)


upsample_2x_bilinear.defvjp(lambda x: (_up(x), None), lambda _, dy: (_up_bwd(dy),))


def packed_solve(
    coeffs: Array,
    normal: Array,
    rhs: Array,
    mask: Array,
    *,
    gain_damping: float,
    shape_damping: float,
    shapes: bool,
) -> Array:
    """The local refinement's per-pixel gains and shapes (:func:`sssjax.gather.solve_rows`'
    equations: the gains' closed form, then ``(N + lam I)^-1 (q - g N a)`` by Cholesky) in the
    native kernel, 16 pixels per vector operation, on the calling thread (no LAPACK batch, so no
    lock between threads). ``coeffs (H, W, R', C)``, ``normal (C, R'(R'+1)/2, H, W)``,
    ``rhs (C, R', H, W)``, ``mask (H, W)``; ``R' <= 32``. Returns ``(H, W, R', C)``. Not
    differentiable (the refinement solves, it is not trained through)."""
    h, w, r1, c = coeffs.shape
    return _ffi(
        "sssjax_packed_solve",
        coeffs.shape,
        jnp.reshape(normal, (c, -1, h * w)).astype(jnp.float32),
        jnp.reshape(rhs, (c, r1, h * w)).astype(jnp.float32),
        coeffs.astype(jnp.float32),
        jnp.reshape(mask, (h * w,)).astype(jnp.float32),
        gain_damping=np.float32(gain_damping),
        shape_damping=np.float32(shape_damping),
        shapes=np.int32(shapes),
    )
