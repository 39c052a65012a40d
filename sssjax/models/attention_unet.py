"""Attention U-Net that maps a tile of high-frequency PSP frames to a footprint.

Paper, Method "Learning Footprint Prediction": an Attention U-Net (Ronneberger et al. 2015;
Oktay et al. 2018, "Attention U-Net: Learning Where to Look for the Pancreas") maps the
``K x K`` crop of the six highest-frequency PSP frames around camera pixel ``x``
(``Cin = 18`` for RGB: 2 directions x 3 steps x RGB) to that pixel's ``K x K x 3`` footprint
``F_x`` (docs/design.md, "Light transport and footprints"). ``K`` is a power of two (16, 32, 64).

Architecture (depth ``D = len(features)``):

- encoder level ``l < D - 1``: double 3x3 conv block with ``features[l]`` channels, then a
  2x2 max-pool; the bottleneck (level ``D - 1``) is a double conv block without pooling;
- decoder level ``l = D - 2 .. 0``: the coarser decoder feature ``g`` gates the skip ``x_l``
  through an :class:`AttentionGate` (``attention=True``; identity for the vanilla U-Net
  ablation), ``g`` is upsampled by a 2x2 stride-2 transposed conv to ``features[l]``
  channels, concatenated with the gated skip, and passed through a double conv block;
- a 1x1 conv to ``out_channels`` and a non-negative output activation (footprints are light
  energies).

A conv block is ``conv3x3 -> norm -> relu`` twice. The 3x3 conv has a bias only when
``norm == "none"`` (a bias before a normalisation is cancelled by it).

``conv_impl`` picks how the 3x3 conv and the 2x2 transposed conv are computed; every choice
has the same parameter tree (``kernel (3, 3, Cin, Cout)`` as ``nn.Conv``, ``(2, 2, Cin, Cout)``
as ``nn.ConvTranspose``), so checkpoints move freely between them:

- ``"xla"``: ``lax.conv_general_dilated`` and ``nn.ConvTranspose`` (for GPU);
- ``"im2col"``: the 3x3 conv as the nine shifted copies of the zero-padded input concatenated
  on the channel axis and one matmul with the kernel reshaped to ``(9 Cin, Cout)``; the
  transposed conv as one matmul to ``(2, 2, Cout)`` and a depth-to-space reshape;
- ``"native"``: sssjax's C++ CPU kernels through the XLA FFI (:mod:`sssjax.kernels.ops`,
  float32, CPU backend): the 3x3 conv with its input and kernel gradients (the decoder's
  ``[gated skip, upsampled]`` concatenation built inside the conv's padded copy), the kernel
  gradients of every dense layer (1x1 convs of the gates, head, transposed convs, which are
  matmuls as in ``"im2col"``), the 2x2 max-pool, GroupNorm's affine map + ReLU and the gates'
  2x bilinear upsampling;
- ``"auto"`` (default): ``"xla"`` off CPU. On CPU, ``"native"`` for float32 when the kernels
  are built (``SSSJAX_NATIVE_KERNELS=0`` turns them off); otherwise, per layer, whichever XLA
  formulation was faster in training (jaxlib 0.10, 2 cores; bench_unet.py): im2col for 3x3
  convs of at most 4 x 4 pixels (XLA's conv at 2x2x128, batch 64: 16 ms forward against
  0.6 ms, as docs/measurements.md reports), XLA's conv from 8 x 8 up, and the matmul transposed conv
  (XLA's dilated-conv kernel gradient was 3-5x slower). On XLA CPU the kernel gradients of
  XLA's 3x3 conv run at 25-50 GFLOP/s at 16-32 channels against 90-120 for the native kernels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from sssjax.kernels import ops as native_ops

Array = jax.Array
Dtype = Any

NORMS = ("batch", "group", "layer", "none")
OUTPUT_ACTIVATIONS = ("softplus", "relu", "exp", "none")
CONV_IMPLS = ("auto", "xla", "im2col", "native")

_default_kernel_init = nn.initializers.lecun_normal()


def _check_choice(value: str, choices: Sequence[str], what: str) -> None:
    if value not in choices:
        raise ValueError(f"{what} must be one of {tuple(choices)}, got {value!r}")


# On XLA CPU the 3x3 conv is faster than im2col from 8x8 up and far slower below
# (bench_unet.py / docs/measurements.md: 16 ms vs 0.6 ms at 2x2x128, batch 64).
_IM2COL_MAX_PIXELS = 16


def resolve_conv_impl(conv_impl: str, *, pixels: int | None = None, dtype: Dtype = jnp.float32) -> str:
    """Resolve ``"auto"`` to a concrete implementation for one layer.

    ``"auto"`` is ``"xla"`` off CPU; on the CPU backend it is ``"native"`` for float32 3x3
    convs when the native kernels are available, else ``"im2col"`` for layers of at most
    ``4 x 4`` pixels and ``"xla"`` for larger ones; the 2x2 transposed conv (``pixels=None``)
    is ``"im2col"`` on CPU.

    Args:
      conv_impl: one of ``"auto"``, ``"xla"``, ``"im2col"``, ``"native"``.
      pixels: ``H * W`` of the layer's input; ``None`` for the transposed conv.
      dtype: the layer's computation dtype.

    Returns:
      ``"xla"``, ``"im2col"`` or ``"native"``.
    """
    _check_choice(conv_impl, CONV_IMPLS, "conv_impl")
    if conv_impl != "auto":
        return conv_impl
    if jax.default_backend() != "cpu":
        return "xla"
    if pixels is None:
        return "im2col"
    if use_native(conv_impl, dtype):
        return "native"
    return "im2col" if pixels <= _IM2COL_MAX_PIXELS else "xla"


def use_native(conv_impl: str, dtype: Dtype = jnp.float32) -> bool:
    """Whether a layer's ops run in the native CPU kernels: ``conv_impl="native"``, or ``"auto"``
    on the CPU backend for float32 with the kernels available. Decides the 3x3 convs (via
    :func:`resolve_conv_impl`), the dense layers, the max-pool, GroupNorm + ReLU and the gates'
    upsampling alike."""
    _check_choice(conv_impl, CONV_IMPLS, "conv_impl")
    if conv_impl != "auto":
        return conv_impl == "native"
    return jax.default_backend() == "cpu" and jnp.dtype(dtype) == jnp.float32 and native_ops.available()


def dense_dot_general(conv_impl: str, dtype: Dtype = jnp.float32) -> Callable | None:
    """The ``dot_general`` for the net's dense layers (1x1 convs, gates, head, transposed convs):
    the native kernel gradient where :func:`use_native`, else ``None`` (``lax.dot_general``)."""
    return native_ops.dense_dot_general if use_native(conv_impl, dtype) else None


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


class Conv3x3(nn.Module):
    """3x3 'SAME' convolution with ``nn.Conv``'s parameter tree and two implementations.

    Attributes:
      features: output channels ``Cout``.
      use_bias: add a learned bias.
      conv_impl: ``"xla"``, ``"im2col"`` or ``"auto"`` (module docstring).
      dtype: computation dtype (``None``: from the inputs and parameters).
      param_dtype: parameter dtype.
    """

    features: int
    use_bias: bool = True
    conv_impl: str = "auto"
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array | tuple[Array, Array]) -> Array:
        """Convolve ``(B, H, W, Cin)`` to ``(B, H, W, features)``; a pair ``(x1, x2)`` is their
        channel concatenation (``"native"`` never materialises it)."""
        pair = x if isinstance(x, tuple) else None
        if pair is not None:
            x = pair[0]
        cin = x.shape[-1] + (pair[1].shape[-1] if pair is not None else 0)
        kernel = self.param("kernel", _default_kernel_init, (3, 3, cin, self.features), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype) if self.use_bias else None
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        impl = resolve_conv_impl(self.conv_impl, pixels=x.shape[-3] * x.shape[-2], dtype=x.dtype)
        if pair is not None:
            x2 = pair[1].astype(x.dtype)
            if impl == "native":
                self._check_native(x, kernel[:, :, : x.shape[-1]])
                y = native_ops.conv3x3_cat(x, x2, kernel)
                return y if bias is None else y + bias
            x = jnp.concatenate([x, x2], axis=-1)
        if impl == "native":
            self._check_native(x, kernel)
            y = native_ops.conv3x3(x, kernel)
        elif impl == "im2col":
            y = im2col_conv3x3(x, kernel)
        else:
            y = lax.conv_general_dilated(x, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        if bias is not None:
            y = y + bias
        return y

    @staticmethod
    def _check_native(x: Array, kernel: Array) -> None:
        if not native_ops.available():
            raise ValueError(
                "conv_impl='native' needs the CPU backend and the native kernels "
                "(python -m sssjax.kernels builds them; SSSJAX_NATIVE_KERNELS=0 turns them off)"
            )
        if not native_ops.supported(x, kernel):
            raise ValueError(
                f"conv_impl='native' computes in float32, got {x.dtype} "
                f"(use conv_impl='auto' or 'xla' for other dtypes)"
            )


class UpConv2x2(nn.Module):
    """2x2 stride-2 transposed convolution with ``nn.ConvTranspose``'s parameter tree.

    ``nn.ConvTranspose(features, (2, 2), strides=(2, 2))`` writes
    ``y[b, 2i + a, 2j + c] = x[b, i, j] @ kernel[1 - a, 1 - c] + bias`` (no overlap between
    input pixels), so ``"im2col"`` computes it as one matmul and a depth-to-space reshape.

    Attributes:
      features: output channels ``Cout``.
      conv_impl: ``"xla"``, ``"im2col"`` or ``"auto"``.
      dtype: computation dtype.
      param_dtype: parameter dtype.
    """

    features: int
    conv_impl: str = "auto"
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """Upsample ``(B, h, w, Cin)`` to ``(B, 2h, 2w, features)``."""
        impl = resolve_conv_impl(self.conv_impl)
        if impl == "xla":
            return nn.ConvTranspose(
                self.features,
                (2, 2),
                strides=(2, 2),
                padding="SAME",
                dtype=self.dtype,
                param_dtype=self.param_dtype,
                name="ConvTranspose_0",
            )(x)
        # Same submodule name and param shapes as the "xla" branch: checkpoints interchange.
        return _UpConvMatmul(
            self.features,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            dot_general=dense_dot_general(self.conv_impl, jnp.result_type(x, self.param_dtype)),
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
        kernel = self.param("kernel", _default_kernel_init, (2, 2, cin, self.features), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        # Flip: ConvTranspose without transpose_kernel applies kernel[1 - a, 1 - c] at (a, c).
        # One matmul per output row parity a: (B, h, w, Cin) @ (Cin, 2 Cout) gives the
        # (2j + c, o) entries of output row 2i + a contiguously, so the depth-to-space is a
        # stack of two row-sized blocks (and its gradient two slices) instead of XLA CPU's slow
        # 6-D transpose (7 ms of a training step at 32 x 32 x 16, batch 64).
        kf = kernel[::-1, ::-1]
        dot = self.dot_general or lax.dot_general
        rows = [
            dot(x, jnp.transpose(kf[a], (1, 0, 2)).reshape(cin, 2 * self.features), (((x.ndim - 1,), (0,)), ((), ())))
            for a in range(2)
        ]
        y = jnp.concatenate([r.reshape(b, h, 1, 2 * w * self.features) for r in rows], axis=2)
        return y.reshape(b, 2 * h, 2 * w, self.features) + bias


def _group_count(channels: int, *, max_groups: int = 8) -> int:
    """Largest divisor of ``channels`` that is at most ``max_groups`` (Wu & He 2018 use 32
    groups for wide nets; footprint nets start at 8-16 channels)."""
    return max(g for g in range(1, min(max_groups, channels) + 1) if channels % g == 0)


def _max_pool_2x2(x: Array, conv_impl: str = "auto") -> Array:
    # A reshape + max instead of nn.max_pool: same values, and its gradient avoids XLA CPU's
    # slow select-and-scatter. Ties share the gradient (they are ReLU zeros, whose gradient
    # is zero anyway). With the native kernels, the same op in C++: XLA fused the reshape into
    # the GroupNorm + ReLU before it as a 6-D loop that took 8 ms per step at 32 x 32 x 16.
    if use_native(conv_impl, x.dtype):
        return native_ops.max_pool_2x2(x)
    b, h, w, c = x.shape
    return jnp.max(x.reshape(b, h // 2, 2, w // 2, 2, c), axis=(2, 4))


class ConvBlock(nn.Module):
    """Two ``conv3x3 -> norm -> relu`` layers (Ronneberger et al. 2015, Fig. 1).

    Attributes:
      features: output channels.
      norm: ``"batch"``, ``"group"`` (``_group_count`` groups), ``"layer"`` (over the channel
        axis at each pixel) or ``"none"``.
      conv_impl: ``"xla"``, ``"im2col"``, ``"native"`` or ``"auto"``.
      dtype: computation dtype.
    """

    features: int
    norm: str = "group"
    conv_impl: str = "auto"
    dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: Array | tuple[Array, Array], *, train: bool = False) -> Array:
        """Map ``(B, H, W, Cin)`` (or a pair, concatenated on the channel axis) to
        ``(B, H, W, features)``."""
        for _ in range(2):
            x = Conv3x3(
                self.features,
                use_bias=self.norm == "none",
                conv_impl=self.conv_impl,
                dtype=self.dtype,
            )(x)
            x = _normalize_relu(x, self.norm, train=train, dtype=self.dtype, conv_impl=self.conv_impl)
        return x


class GroupNorm(nn.Module):
    """Group normalisation (Wu & He 2018) with ``nn.GroupNorm``'s parameters and numerics.

    For ``x (B, H, W, C)`` in ``G`` groups of ``C / G`` channels:
    ``mu[b, g] = mean over (h, w, c in g) of x``, ``var = mean(x^2) - mu^2`` (clamped at 0,
    as ``nn.GroupNorm``'s fast variance), ``y = (x - mu) / sqrt(var + eps) * scale + bias``.

    Same values and parameter tree (``scale (C,)``, ``bias (C,)``) as ``nn.GroupNorm``, but the
    statistics are computed as per-channel sums over ``(H, W)`` first and then summed within
    each group on the tiny ``(B, C)`` array: XLA CPU runs that reduction about 10x faster than
    ``nn.GroupNorm``'s single reduction over ``(H, W, C / G)`` of a reshaped array, and so do
    the gradient's reductions (bench_unet.py: GroupNorm was 15% of a training step).

    Attributes:
      num_groups: ``G``, a divisor of ``C``.
      epsilon: added to the variance.
      dtype: output dtype (statistics and normalisation in at least float32).
      relu: apply a ReLU to the output (the conv block's; fused into one native kernel with the
        affine map where ``conv_impl`` resolves to ``"native"``).
      conv_impl: as :class:`UNet`'s.
    """

    num_groups: int
    epsilon: float = 1e-6
    dtype: Dtype | None = None
    relu: bool = False
    conv_impl: str = "auto"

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
        if (
            self.relu
            and x.ndim == 4
            and xf.dtype == jnp.float32
            and jnp.dtype(dtype) == jnp.float32
            and use_native(self.conv_impl, xf.dtype)
        ):
            return native_ops.scale_shift_relu(xf, a, b)
        shape = (x.shape[0],) + (1,) * len(axes) + (c,)
        y = xf * a.reshape(shape) + b.reshape(shape)
        return (nn.relu(y) if self.relu else y).astype(dtype)


def _normalize_relu(x: Array, norm: str, *, train: bool, dtype: Dtype | None, conv_impl: str) -> Array:
    """``relu(norm(x))``; GroupNorm fuses the two (:class:`GroupNorm`'s ``relu``)."""
    if norm == "group":
        return GroupNorm(num_groups=_group_count(x.shape[-1]), dtype=dtype, relu=True, conv_impl=conv_impl)(x)
    if norm == "layer":
        x = nn.LayerNorm(dtype=dtype)(x)
    elif norm == "batch":
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, dtype=dtype)(x)
    return nn.relu(x)


def _upsample2x_bilinear(x: Array, axis: int) -> Array:
    # Half-pixel bilinear 2x upsampling with clamped edges, equal to jax.image.resize's
    # "bilinear" for an exact factor of 2: out[2i] = 3/4 x[i] + 1/4 x[i-1],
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


def _resample_to(x: Array, size: tuple[int, int], *, method: str, native: bool = False) -> Array:
    """Resize ``(B, h, w, C)`` to ``(B, *size, C)``: ``"bilinear"`` (half-pixel centres, as
    ``jax.image.resize``) or ``"nearest"``; ``native``: the exact-2x bilinear case in the native
    CPU kernel."""
    _check_choice(method, ("bilinear", "nearest"), "resample")
    b, h, w, c = x.shape
    if size == (2 * h, 2 * w):
        if method == "nearest":
            return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
        if native and x.dtype == jnp.float32:
            return native_ops.upsample_2x_bilinear(x)
        return _upsample2x_bilinear(_upsample2x_bilinear(x, 1), 2)
    return jax.image.resize(x, (b, *size, c), method=method)


class AttentionGate(nn.Module):
    """Additive attention gate on a skip connection (Oktay et al. 2018, eq. 1-2).

    ``q = psi^T relu(W_x^T x + W_g^T g + b_g) + b_psi``, ``alpha = sigmoid(q)``, output
    ``x * alpha``: one coefficient per pixel, shared by the skip's channels. ``W_x``, ``W_g``
    and ``psi`` are 1x1 convolutions (``nn.Dense`` on the channel axis).

    Alignment: Oktay et al. downsample ``x`` to ``g``'s grid with a strided ``W_x`` and
    upsample ``alpha``; here ``g`` is resampled to ``x``'s size instead, so ``alpha`` has the
    skip's full resolution. ``W_g g + b_g`` is computed on ``g``'s coarse grid and then
    resized (``resample="bilinear"``: half-pixel centres, clamped edges, as
    ``jax.image.resize``; ``"nearest"``: pixel repetition). A 1x1 conv commutes with either
    resize (the interpolation weights sum to one), so this equals ``W_g resize(g) + b_g`` at
    a quarter of the cost.

    The coefficients ``alpha (B, H, W, 1)`` are sown as ``('intermediates', 'attention')``;
    read them with ``apply(..., mutable=['intermediates'])``.

    Attributes:
      inter_channels: channels of the intermediate ``relu(...)`` map (``F_int``).
      resample: how ``g`` is brought to ``x``'s size, ``"bilinear"`` or ``"nearest"``.
      dtype: computation dtype.
      conv_impl: as :class:`UNet`'s; ``"native"`` (or ``"auto"`` on CPU) computes the 1x1 convs'
        kernel gradients in the native kernel (:func:`dense_dot_general`).
    """

    inter_channels: int
    resample: str = "bilinear"
    dtype: Dtype | None = None
    conv_impl: str = "auto"

    @nn.compact
    def __call__(self, x: Array, g: Array) -> Array:
        """Gate the skip ``x (B, H, W, Cx)`` with the gating signal ``g (B, h, w, Cg)``.

        Returns:
          ``x * alpha``, ``(B, H, W, Cx)``.
        """
        if x.ndim != 4 or g.ndim != 4 or x.shape[0] != g.shape[0]:
            raise ValueError(f"x and g must be (B, H, W, C) with the same B, got {x.shape} and {g.shape}")
        native = use_native(self.conv_impl, jnp.result_type(x, jnp.float32) if self.dtype is None else self.dtype)
        dot = native_ops.dense_dot_general if native else None
        theta_x = nn.Dense(self.inter_channels, use_bias=False, dtype=self.dtype, dot_general=dot, name="W_x")(x)
        phi_g = nn.Dense(self.inter_channels, use_bias=True, dtype=self.dtype, dot_general=dot, name="W_g")(g)
        if phi_g.shape[1:3] != x.shape[1:3]:
            phi_g = _resample_to(phi_g, x.shape[1:3], method=self.resample, native=native)
        f = nn.relu(theta_x + phi_g)
        q = nn.Dense(1, use_bias=True, dtype=self.dtype, dot_general=dot, name="psi")(f)
        alpha = nn.sigmoid(q)
        self.sow("intermediates", "attention", alpha)
        return x * alpha


_OUTPUT_FNS: dict[str, Callable[[Array], Array]] = {
    "softplus": nn.softplus,
    "relu": nn.relu,
    "exp": jnp.exp,
    "none": lambda y: y,
}

# Initial head bias per output activation: footprints are mostly dark (targets near 0 with a few
# bright pixels), so softplus/exp start near exp(-5) ~ 0.007 instead of softplus(0) = 0.69, which
# would put every tile's energy ~100x too high and cost the first hundreds of steps.
_HEAD_BIAS = {"softplus": -5.0, "exp": -5.0, "relu": 0.0, "none": 0.0}


class UNet(nn.Module):
    """(Attention) U-Net from an input tile to a footprint tile (paper, "Learning Footprint
    Prediction"; Oktay et al. 2018).

    Attributes:
      out_channels: footprint channels (3 for RGB).
      features: channels per level, finest first; the depth is ``len(features)`` and the
        tile size ``K`` must be divisible by ``2 ** (len(features) - 1)``.
      attention: gate every skip connection (``False``: the vanilla U-Net ablation).
      norm: ``"group"`` (default; no mutable state keeps ``train_step`` pure and simple),
        ``"batch"`` (needs ``train`` and ``mutable=['batch_stats']`` when training),
        ``"layer"`` or ``"none"``.
      output_activation: ``"softplus"`` (default), ``"relu"``, ``"exp"`` or ``"none"``;
        the first three make footprints non-negative.
      conv_impl: ``"auto"`` (default), ``"xla"`` or ``"im2col"`` (module docstring).
      dtype: computation dtype (parameters stay float32).
    """

    out_channels: int = 3
    features: Sequence[int] = (16, 32, 64, 128)
    attention: bool = True
    norm: str = "group"
    output_activation: str = "softplus"
    conv_impl: str = "auto"
    dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: Array, *, train: bool = False) -> Array:
        """Predict footprints.

        Args:
          x: input tiles ``(B, K, K, Cin)`` (``Cin = 18`` for six RGB PSP frames).
          train: use batch statistics (only ``norm="batch"`` depends on it).

        Returns:
          footprints ``(B, K, K, out_channels)``.
        """
        _check_choice(self.norm, NORMS, "norm")
        _check_choice(self.output_activation, OUTPUT_ACTIVATIONS, "output_activation")
        _check_choice(self.conv_impl, CONV_IMPLS, "conv_impl")
        features = tuple(self.features)
        if not features or any(int(f) < 1 for f in features):
            raise ValueError(f"features must be a non-empty sequence of positive ints, got {features}")
        if self.out_channels < 1:
            raise ValueError(f"out_channels must be positive, got {self.out_channels}")
        if x.ndim != 4:
            raise ValueError(f"x must be (B, K, K, Cin), got shape {x.shape}")
        factor = 2 ** (len(features) - 1)
        if x.shape[1] % factor or x.shape[2] % factor:
            raise ValueError(f"x's spatial size {x.shape[1:3]} must be divisible by 2**(len(features)-1) = {factor}")

        skips = []
        h = x
        for level, f in enumerate(features):
            h = ConvBlock(f, self.norm, self.conv_impl, self.dtype, name=f"down_{level}")(h, train=train)
            if level < len(features) - 1:
                skips.append(h)
                h = _max_pool_2x2(h, self.conv_impl)

        for level in range(len(features) - 2, -1, -1):
            f = features[level]
            skip = skips[level]
            if self.attention:
                skip = AttentionGate(max(f // 2, 1), dtype=self.dtype, conv_impl=self.conv_impl, name=f"gate_{level}")(
                    skip, h
                )
            up = UpConv2x2(f, self.conv_impl, self.dtype, name=f"up_{level}")(h)
            h = ConvBlock(f, self.norm, self.conv_impl, self.dtype, name=f"dec_{level}")((skip, up), train=train)

        dot = dense_dot_general(self.conv_impl, h.dtype)
        y = nn.Dense(
            self.out_channels,
            dtype=self.dtype,
            name="head",
            dot_general=dot,
            bias_init=nn.initializers.constant(_HEAD_BIAS[self.output_activation]),
        )(h)
        return _OUTPUT_FNS[self.output_activation](y)
