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

import jax
import jax.numpy as jnp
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
    return (x.dtype == jnp.float32 and w.dtype == jnp.float32 and x.ndim == 4 and w.ndim == 4
            and w.shape[:2] == (3, 3) and w.shape[2] == x.shape[-1])


def _require() -> None:
    """Register the FFI targets (built on first use); a clear error if that is impossible."""
    if not build.load():
        raise RuntimeError("sssjax native kernels are unavailable (switched off by "
                           f"{build.ENV_SWITCH}=0, or no C++ compiler / failed build: see the warning); "
                           "use conv_impl='xla'")


def _pad_channels(a: Array, multiple: int) -> Array:
    extra = -a.shape[-1] % multiple
    return a if extra == 0 else jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, extra)])


# --- the two FFI calls, on whatever (local) shapes they are given -------------------------------

def _fwd_call(x: Array, w: Array) -> Array:
    _require()
    o = w.shape[-1]
    wp = _pad_channels(w, _LANES)
    y = jax.ffi.ffi_call("sssjax_conv3x3_fwd", jax.ShapeDtypeStruct(x.shape[:3] + (wp.shape[-1],), x.dtype))(x, wp)
    return y if wp.shape[-1] == o else y[..., :o]


def _wgrad_call(x: Array, dy: Array) -> Array:
    _require()
    o = dy.shape[-1]
    dyp = _pad_channels(dy, _LANES)
    dw = jax.ffi.ffi_call("sssjax_conv3x3_wgrad",
                          jax.ShapeDtypeStruct((3, 3, x.shape[-1], dyp.shape[-1]), x.dtype))(x, dyp)
    return dw if dyp.shape[-1] == o else dw[..., :o]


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


@custom_partitioning
def _fwd(x: Array, w: Array) -> Array:
    return _fwd_call(x, w)


def _fwd_infer(mesh, arg_shapes, result_shape):
    return NamedSharding(mesh, _spec(_batch_axes(arg_shapes[0].sharding), 4))


def _fwd_partition(mesh, arg_shapes, result_shape):
    axes = _batch_axes(arg_shapes[0].sharding)
    act = NamedSharding(mesh, _spec(axes, 4))
    return mesh, _fwd_call, act, (act, NamedSharding(mesh, P()))


_fwd.def_partition(
    infer_sharding_from_operands=_fwd_infer,
    partition=_fwd_partition,
    sharding_rule="b h w c, u v c o -> b h w o",
    need_replication_factors=("h", "w", "c", "u", "v", "o"),
)


@custom_partitioning
def _wgrad(x: Array, dy: Array) -> Array:
    return _wgrad_call(x, dy)


def _wgrad_infer(mesh, arg_shapes, result_shape):
    return NamedSharding(mesh, P())


def _wgrad_partition(mesh, arg_shapes, result_shape):
    axes = _batch_axes(arg_shapes[0].sharding)
    act = NamedSharding(mesh, _spec(axes, 4))

    def lower(x, dy):
        dw = _wgrad_call(x, dy)
        return jax.lax.psum(dw, axes) if axes else dw

    return mesh, lower, NamedSharding(mesh, P()), (act, act)


_wgrad.def_partition(
    infer_sharding_from_operands=_wgrad_infer,
    partition=_wgrad_partition,
    sharding_rule="b h w c, b h w o -> u v c o",
    reduction_factors=("b",),
    need_replication_factors=("h", "w", "c", "o", "u", "v"),
)


def _tn_call(x: Array, dy: Array) -> Array:
    """``x (N, K)^T dy (N, M) -> (K, M)``; the narrower side is padded to 16 lanes (or swapped)."""
    _require()
    k, m = x.shape[1], dy.shape[1]
    if m % _LANES and k % _LANES == 0:  # e.g. the head (M = 3): compute (dy^T x)^T instead
        return _tn_call(dy, x).T
    dyp = _pad_channels(dy, _LANES)
    out = jax.ffi.ffi_call("sssjax_matmul_tn", jax.ShapeDtypeStruct((k, dyp.shape[1]), x.dtype))(x, dyp)
    return out if dyp.shape[1] == m else out[:, :m]


@custom_partitioning
def _tn(x: Array, dy: Array) -> Array:
    return _tn_call(x, dy)


def _tn_partition(mesh, arg_shapes, result_shape):
    axes = _batch_axes(arg_shapes[0].sharding)
    rows = NamedSharding(mesh, _spec(axes, 2))

    def lower(x, dy):
        out = _tn_call(x, dy)
        return jax.lax.psum(out, axes) if axes else out

    return mesh, lower, NamedSharding(mesh, P()), (rows, rows)


_tn.def_partition(
    infer_sharding_from_operands=_wgrad_infer,
    partition=_tn_partition,
    sharding_rule="n k, n m -> k m",
    reduction_factors=("n",),
    need_replication_factors=("k", "m"),
)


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


def dense_dot_general(lhs: Array, rhs: Array, dimension_numbers, precision=None,
                      preferred_element_type=None) -> Array:
    """Drop-in ``lax.dot_general`` for ``nn.Dense(dot_general=...)``: :func:`dense` for float32
    ``(..., K) x (K, M)`` contractions when the native kernels are available, else
    ``lax.dot_general`` unchanged."""
    (lc, rc), (lb, rb) = dimension_numbers
    if (tuple(lc) == (lhs.ndim - 1,) and tuple(rc) == (0,) and not lb and not rb and rhs.ndim == 2
            and lhs.dtype == rhs.dtype == jnp.float32 and precision is None
            and preferred_element_type in (None, jnp.float32) and available()):
        return dense(lhs, rhs)
    return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=precision,
                               preferred_element_type=preferred_element_type)
