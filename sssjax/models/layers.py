"""The U-Net's layers and the op implementations they run on, chosen once at construction.

The network (:mod:`sssjax.models.attention_unet`) is written with these layers, each with the
parameter tree and numerics of its standard Flax counterpart, so checkpoints move freely between
implementations:

- :class:`Conv3x3`: ``nn.Conv(features, (3, 3), padding="SAME")``;
- :class:`UpConv2x2`: ``nn.ConvTranspose(features, (2, 2), strides=(2, 2))``;
- :class:`GroupNorm`: ``nn.GroupNorm`` (optionally fused with the ReLU after it);
- :func:`max_pool_2x2`: ``nn.max_pool(x, (2, 2), (2, 2))``;
- :func:`resample_to`: ``jax.image.resize`` (bilinear or nearest).

How each is computed is a :class:`UNetOps`, a frozen record of functions handed to the model at
construction (``UNet(ops=...)``); :func:`resolve_ops` maps the config's ``model.conv_impl``
string to one. Nothing here looks at the backend or loads a library while tracing:

- ``"xla"``: ``lax.conv_general_dilated``, ``nn.ConvTranspose``'s dilated conv, reshape + max
  pooling; the portable choice and the one for GPUs;
- ``"im2col"``: the 3x3 conv as the nine shifted copies of the zero-padded input concatenated
  on the channel axis and one matmul; the transposed conv as one matmul per output-row parity;
- ``"cpu"``: per layer, whichever XLA formulation trains faster on XLA CPU
  (``experiments/benchmarks/bench_unet.py``): im2col for 3x3 convs of at most 4 x 4 pixels, XLA's
  conv from 8 x 8 up, and the matmul transposed conv;
- ``"native"``: sssjax's C++ CPU kernels through the XLA FFI (:mod:`sssjax.kernels.ops`,
  float32): the 3x3 conv with its gradients (the decoder's ``[gated skip, upsampled]``
  concatenation built inside the conv's padded copy), the kernel gradient of every dense layer,
  the max-pool, GroupNorm's affine map + ReLU and the gates' 2x bilinear upsampling;
- ``"auto"`` (the config default): ``"xla"`` off the CPU backend; on it ``"native"`` when the
  kernels have been built (``make install`` / ``python -m sssjax.kernels``; ``SSSJAX_NATIVE_KERNELS=0``
  switches them off), with the ``"cpu"`` ops for anything but float32; else ``"cpu"``.

docs/measurements.md records why each CPU formulation was chosen.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

Array = jax.Array
Dtype = Any

CONV_IMPLS = ("auto", "xla", "im2col", "cpu", "native")

default_kernel_init = nn.initializers.lecun_normal()

# On XLA CPU the 3x3 conv is faster than im2col from 8x8 up and far slower below.
_IM2COL_MAX_PIXELS = 16


def check_choice(value: str, choices: Sequence[str], what: str) -> None:
    if value not in choices:
        raise ValueError(f"{what} must be one of {tuple(choices)}, got {value!r}")


# ----------------------------------------------------------------------------- XLA formulations


def xla_conv3x3(x: Array, kernel: Array) -> Array:
    """3x3 'SAME' cross-correlation ``(B, H, W, Cin) x (3, 3, Cin, Cout) -> (B, H, W, Cout)``."""
    return lax.conv_general_dilated(x, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))


def im2col_conv3x3(x: Array, kernel: Array) -> Array:
    """3x3 'SAME' cross-correlation (as ``nn.Conv``) computed as patch extraction + matmul.

    ``y[b, i, j] = sum_{u, v} xpad[b, i + u, j + v] @ kernel[u, v]`` with ``xpad`` the input
    zero-padded by one pixel: the nine shifted views are concatenated on the channel axis in
    ``(u, v)`` row-major order, which matches ``kernel.reshape(9 * Cin, Cout)``.

    Args:
      x: ``(B, H, W, Cin)``.
      kernel: ``(3, 3, Cin, Cout)``.

    Returns:
      ``(B, H, W, Cout)``, without bias.
    """
    if kernel.shape[:2] != (3, 3) or kernel.shape[2] != x.shape[-1]:
        raise ValueError(f"kernel must be (3, 3, {x.shape[-1]}, Cout) for x of shape {x.shape}, got {kernel.shape}")
    _, h, w, cin = x.shape
    xpad = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    patches = jnp.concatenate([xpad[:, u : u + h, v : v + w, :] for u in range(3) for v in range(3)], axis=-1)
    return jnp.dot(patches, kernel.reshape(9 * cin, kernel.shape[-1]))


def sized_conv3x3(x: Array, kernel: Array) -> Array:
    """The XLA-CPU choice per layer size: im2col up to 4 x 4 pixels, XLA's conv above."""
    if x.shape[-3] * x.shape[-2] <= _IM2COL_MAX_PIXELS:
        return im2col_conv3x3(x, kernel)
    return xla_conv3x3(x, kernel)


@jax.custom_vjp
def reshape_max_pool_2x2(x: Array) -> Array:
    """2x2 stride-2 max-pool ``(B, H, W, C) -> (B, H/2, W/2, C)`` as a reshape + max: the same
    values as ``nn.max_pool``, and a gradient without XLA CPU's slow select-and-scatter (ties
    share the gradient; they are ReLU zeros, whose gradient is zero anyway). Reverse mode only.

    The gradient's share of each window's maxima is taken from the forward pass's own values
    (:func:`_max_pool_fwd`). ``jnp.max``'s own gradient divides by the number of elements equal
    to the max, and with XLA's optimizations off (``JAX_DISABLE_MOST_OPTIMIZATIONS=1``) that
    count came out 0 in the first block: 0/0, NaN gradients."""
    b, h, w, c = x.shape
    return jnp.max(x.reshape(b, h // 2, 2, w // 2, 2, c), axis=(2, 4))


def _max_pool_fwd(x: Array) -> tuple[Array, Array]:
    b, h, w, c = x.shape
    windows = x.reshape(b, h // 2, 2, w // 2, 2, c)
    y = jnp.max(windows, axis=(2, 4))
    hit = (windows == y[:, :, None, :, None, :]).astype(x.dtype)
    return y, hit / jnp.maximum(jnp.sum(hit, axis=(2, 4), keepdims=True), 1)


def _max_pool_bwd(share: Array, g: Array) -> tuple[Array]:
    b, h2, _, w2, _, c = share.shape
    return ((share * g[:, :, None, :, None, :]).reshape(b, 2 * h2, 2 * w2, c),)


reshape_max_pool_2x2.defvjp(_max_pool_fwd, _max_pool_bwd)


def _upsample2x_axis(x: Array, axis: int) -> Array:
    # Half-pixel bilinear 2x upsampling with clamped edges: out[2i] = 3/4 x[i] + 1/4 x[i-1],
    # out[2i+1] = 3/4 x[i] + 1/4 x[i+1]. Slices instead of resize's dense interpolation
    # matrices, which XLA CPU runs as slow small dots.
    n = x.shape[axis]
    pad = [(0, 0)] * x.ndim
    pad[axis] = (1, 1)
    xp = jnp.pad(x, pad, mode="edge")
    prev = lax.slice_in_dim(xp, 0, n, axis=axis)
    cur = lax.slice_in_dim(xp, 1, n + 1, axis=axis)
    nxt = lax.slice_in_dim(xp, 2, n + 2, axis=axis)
    out = jnp.stack([0.75 * cur + 0.25 * prev, 0.75 * cur + 0.25 * nxt], axis=axis + 1)
    shape = list(x.shape)
    shape[axis] = 2 * n
    return out.reshape(shape)


def slice_upsample_2x_bilinear(x: Array) -> Array:
    """``(B, h, w, C) -> (B, 2h, 2w, C)``, equal to ``jax.image.resize(..., "bilinear")``."""
    return _upsample2x_axis(_upsample2x_axis(x, 1), 2)


# ----------------------------------------------------------------------------- op records


@dataclasses.dataclass(frozen=True)
class UNetOps:
    """How the U-Net's layers are computed; every field has the numerics of its XLA default.

    Attributes:
      name: the resolved ``conv_impl`` (``"xla"``, ``"im2col"``, ``"cpu"`` or ``"native"``).
      conv3x3: ``(x (B, H, W, Cin), kernel (3, 3, Cin, Cout)) -> (B, H, W, Cout)``.
      conv3x3_cat: ``(x1, x2, kernel) ->`` the conv of ``concat([x1, x2], -1)``; ``None``:
        concatenate, then :attr:`conv3x3`.
      upconv_matmul: compute the 2x2 transposed conv as matmuls (else ``nn.ConvTranspose``).
      dot_general: the dense layers' ``dot_general`` (``None``: ``lax.dot_general``).
      max_pool_2x2: ``(B, H, W, C) -> (B, H/2, W/2, C)``.
      scale_shift_relu: ``(x (B, H, W, C), a (B, C), b (B, C)) -> relu(x a + b)`` in float32,
        GroupNorm's fused affine map + ReLU; ``None``: computed with jnp.
      upsample_2x: ``(B, h, w, C) -> (B, 2h, 2w, C)`` bilinear, half-pixel centres.
      fallback: the ops for inputs these cannot take (native kernels: anything but float32);
        ``None``: such inputs are an error.
    """

    name: str
    conv3x3: Callable[[Array, Array], Array]
    conv3x3_cat: Callable[[Array, Array, Array], Array] | None = None
    upconv_matmul: bool = False
    dot_general: Callable | None = None
    max_pool_2x2: Callable[[Array], Array] = reshape_max_pool_2x2
    scale_shift_relu: Callable[[Array, Array, Array], Array] | None = None
    upsample_2x: Callable[[Array], Array] = slice_upsample_2x_bilinear
    fallback: UNetOps | None = None

    def for_dtype(self, dtype: Dtype) -> UNetOps:
        """The ops that handle ``dtype``: these, or :attr:`fallback` where these are float32-only."""
        if self.name != "native" or jnp.dtype(dtype) == jnp.float32:
            return self
        if self.fallback is None:
            raise ValueError(
                f"conv_impl='native' computes in float32, got {jnp.dtype(dtype)} "
                f"(use conv_impl='auto' or 'xla' for other dtypes)"
            )
        return self.fallback


XLA_OPS = UNetOps("xla", conv3x3=xla_conv3x3)
IM2COL_OPS = UNetOps("im2col", conv3x3=im2col_conv3x3, upconv_matmul=True)
CPU_OPS = UNetOps("cpu", conv3x3=sized_conv3x3, upconv_matmul=True)


def native_ops(*, fallback: UNetOps | None = None) -> UNetOps:
    """The native-kernel ops (:mod:`sssjax.kernels.ops`), which must already be loaded."""
    from sssjax.kernels import ops as k

    return UNetOps(
        "native",
        conv3x3=k.conv3x3,
        conv3x3_cat=k.conv3x3_cat,
        upconv_matmul=True,
        dot_general=k.dense_dot_general,
        max_pool_2x2=k.max_pool_2x2,
        scale_shift_relu=k.scale_shift_relu,
        upsample_2x=k.upsample_2x_bilinear,
        fallback=fallback,
    )


def resolve_ops(conv_impl: str = "auto", *, backend: str | None = None) -> UNetOps:
    """The :class:`UNetOps` for the config's ``model.conv_impl``; called once, when a model is built.

    Args:
      conv_impl: ``"auto"``, ``"xla"``, ``"im2col"``, ``"cpu"`` or ``"native"`` (module docstring).
      backend: the JAX backend the model will run on (default ``jax.default_backend()``).

    Raises:
      ValueError: an unknown name, or ``"native"`` where the kernels are not built or not on CPU.
    """
    check_choice(conv_impl, CONV_IMPLS, "conv_impl")
    if conv_impl == "xla":
        return XLA_OPS
    if conv_impl == "im2col":
        return IM2COL_OPS
    if conv_impl == "cpu":
        return CPU_OPS
    from sssjax.kernels import ops as k

    backend = backend or jax.default_backend()
    if conv_impl == "native":
        if not k.available():
            raise ValueError(
                "conv_impl='native' needs the CPU backend and the native kernels "
                "(python -m sssjax.kernels builds them; SSSJAX_NATIVE_KERNELS=0 turns them off)"
            )
        return native_ops()
    if backend != "cpu":
        return XLA_OPS
    return native_ops(fallback=CPU_OPS) if k.available() else CPU_OPS


# ----------------------------------------------------------------------------- layers


class Conv3x3(nn.Module):
    """3x3 'SAME' convolution with ``nn.Conv``'s parameter tree, computed by ``ops.conv3x3``.

    Attributes:
      features: output channels ``Cout``.
      use_bias: add a learned bias.
      ops: the op implementations (:func:`resolve_ops`).
      dtype: computation dtype (``None``: from the inputs and parameters).
      param_dtype: parameter dtype.
    """

    features: int
    use_bias: bool = True
    ops: UNetOps = XLA_OPS
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array | tuple[Array, Array]) -> Array:
        """Convolve ``(B, H, W, Cin)`` to ``(B, H, W, features)``; a pair ``(x1, x2)`` is their
        channel concatenation (``ops.conv3x3_cat`` may never materialise it)."""
        pair = x if isinstance(x, tuple) else None
        if pair is not None:
            x = pair[0]
        cin = x.shape[-1] + (pair[1].shape[-1] if pair is not None else 0)
        kernel = self.param("kernel", default_kernel_init, (3, 3, cin, self.features), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype) if self.use_bias else None
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        ops = self.ops.for_dtype(x.dtype)
        if pair is not None:
            x2 = pair[1].astype(x.dtype)
            if ops.conv3x3_cat is not None:
                y = ops.conv3x3_cat(x, x2, kernel)
                return y if bias is None else y + bias
            x = jnp.concatenate([x, x2], axis=-1)
        y = ops.conv3x3(x, kernel)
        return y if bias is None else y + bias


class UpConv2x2(nn.Module):
    """2x2 stride-2 transposed convolution with ``nn.ConvTranspose``'s parameter tree.

    ``nn.ConvTranspose(features, (2, 2), strides=(2, 2))`` writes
    ``y[b, 2i + a, 2j + c] = x[b, i, j] @ kernel[1 - a, 1 - c] + bias`` (no overlap between
    input pixels), so ``ops.upconv_matmul`` computes it as matmuls and a depth-to-space reshape.

    Attributes:
      features: output channels ``Cout``.
      ops: the op implementations.
      dtype: computation dtype.
      param_dtype: parameter dtype.
    """

    features: int
    ops: UNetOps = XLA_OPS
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """Upsample ``(B, h, w, Cin)`` to ``(B, 2h, 2w, features)``."""
        ops = self.ops.for_dtype(jnp.result_type(x, self.param_dtype))
        if not ops.upconv_matmul:
            return nn.ConvTranspose(
                self.features,
                (2, 2),
                strides=(2, 2),
                padding="SAME",
                dtype=self.dtype,
                param_dtype=self.param_dtype,
                name="ConvTranspose_0",
            )(x)
        # Same submodule name and param shapes as nn.ConvTranspose: checkpoints interchange.
        return _UpConvMatmul(
            self.features,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            dot_general=ops.dot_general,
            name="ConvTranspose_0",
        )(x)


class _UpConvMatmul(nn.Module):
    features: int
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32
    dot_general: Callable | None = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        b, h, w, cin = x.shape
        kernel = self.param("kernel", default_kernel_init, (2, 2, cin, self.features), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        # Flip: ConvTranspose without transpose_kernel applies kernel[1 - a, 1 - c] at (a, c).
        # One matmul per output row parity a: (B, h, w, Cin) @ (Cin, 2 Cout) gives the
        # (2j + c, o) entries of output row 2i + a contiguously, so the depth-to-space is a
        # stack of two row-sized blocks (and its gradient two slices) instead of XLA CPU's slow
        # 6-D transpose.
        kf = kernel[::-1, ::-1]
        dot = self.dot_general or lax.dot_general
        rows = [
            dot(x, jnp.transpose(kf[a], (1, 0, 2)).reshape(cin, 2 * self.features), (((x.ndim - 1,), (0,)), ((), ())))
            for a in range(2)
        ]
        y = jnp.concatenate([r.reshape(b, h, 1, 2 * w * self.features) for r in rows], axis=2)
        return y.reshape(b, 2 * h, 2 * w, self.features) + bias


def group_count(channels: int, *, max_groups: int = 8) -> int:
    """Largest divisor of ``channels`` that is at most ``max_groups`` (Wu & He 2018 use 32
    groups for wide nets; footprint nets start at 8-16 channels)."""
    return max(g for g in range(1, min(max_groups, channels) + 1) if channels % g == 0)


def max_pool_2x2(x: Array, ops: UNetOps = XLA_OPS) -> Array:
    """2x2 stride-2 max-pool ``(B, H, W, C) -> (B, H/2, W/2, C)`` by ``ops.max_pool_2x2``."""
    return ops.for_dtype(x.dtype).max_pool_2x2(x)


class GroupNorm(nn.Module):
    """Group normalisation (Wu & He 2018) with ``nn.GroupNorm``'s parameters and numerics.

    For ``x (B, H, W, C)`` in ``G`` groups of ``C / G`` channels:
    ``mu[b, g] = mean over (h, w, c in g) of x``, ``var = mean(x^2) - mu^2`` (clamped at 0,
    as ``nn.GroupNorm``'s fast variance), ``y = (x - mu) / sqrt(var + eps) * scale + bias``.

    The statistics are computed as per-channel sums over ``(H, W)`` first and then summed within
    each group on the tiny ``(B, C)`` array: XLA CPU runs that reduction about 10x faster than
    ``nn.GroupNorm``'s single reduction over ``(H, W, C / G)`` of a reshaped array.

    Attributes:
      num_groups: ``G``, a divisor of ``C``.
      epsilon: added to the variance.
      dtype: output dtype (statistics and normalisation in at least float32).
      relu: apply a ReLU to the output (the conv block's; ``ops.scale_shift_relu`` fuses it with
        the affine map).
      ops: the op implementations.
    """

    num_groups: int
    epsilon: float = 1e-6
    dtype: Dtype | None = None
    relu: bool = False
    ops: UNetOps = XLA_OPS

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """Normalise ``(B, H, W, C)`` (any ``(B, ..., C)``) to the same shape."""
        c = x.shape[-1]
        if c % self.num_groups:
            raise ValueError(f"GroupNorm: {c} channels are not divisible into {self.num_groups} groups")
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        axes = tuple(range(1, x.ndim - 1))
        xf = x.astype(jnp.promote_types(jnp.float32, x.dtype))  # float32 at least, as nn.GroupNorm
        n = math.prod(x.shape[1:-1]) * (c // self.num_groups)  # values per (sample, group)
        s1 = jnp.sum(xf, axis=axes)  # (B, C)
        s2 = jnp.sum(jnp.square(xf), axis=axes)
        g = (x.shape[0], self.num_groups, c // self.num_groups)
        mean = jnp.sum(s1.reshape(g), axis=-1, keepdims=True) / n  # (B, G, 1)
        mean2 = jnp.sum(s2.reshape(g), axis=-1, keepdims=True) / n
        var = jnp.maximum(mean2 - jnp.square(mean), 0.0)
        # y = x * a + b per (sample, channel): a = scale / sigma, b = bias - mu * a.
        a = (lax.rsqrt(var + self.epsilon) * scale.reshape(g[1:])).reshape(x.shape[0], c)
        b = bias - jnp.broadcast_to(mean, g).reshape(x.shape[0], c) * a
        dtype = self.dtype or x.dtype
        fused = self.ops.for_dtype(xf.dtype).scale_shift_relu
        if self.relu and fused is not None and x.ndim == 4 and jnp.dtype(dtype) == jnp.float32:
            return fused(xf, a, b)
        shape = (x.shape[0],) + (1,) * len(axes) + (c,)
        y = xf * a.reshape(shape) + b.reshape(shape)
        return (nn.relu(y) if self.relu else y).astype(dtype)


def resample_to(x: Array, size: tuple[int, int], *, method: str, ops: UNetOps = XLA_OPS) -> Array:
    """Resize ``(B, h, w, C)`` to ``(B, *size, C)``: ``"bilinear"`` (half-pixel centres, as
    ``jax.image.resize``) or ``"nearest"``; an exact 2x bilinear by ``ops.upsample_2x``."""
    check_choice(method, ("bilinear", "nearest"), "resample")
    b, h, w, c = x.shape
    if size == (2 * h, 2 * w):
        if method == "nearest":
            return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
        return ops.for_dtype(x.dtype).upsample_2x(x)
    return jax.image.resize(x, (b, *size, c), method=method)
