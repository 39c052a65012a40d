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

The layers (:mod:`sssjax.models.layers`) have the parameter trees of ``nn.Conv``,
``nn.ConvTranspose`` and ``nn.GroupNorm``; how they are computed (XLA's convolutions, im2col
matmuls, or sssjax's native CPU kernels) is a :class:`~sssjax.models.layers.UNetOps` handed to
the model at construction (``UNet(ops=...)``; :func:`sssjax.models.get_model` resolves the
config's ``conv_impl`` string once). Every choice gives the same footprints from the same
parameters, so checkpoints move freely between them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from sssjax.models.layers import (
    XLA_OPS,
    Conv3x3,
    GroupNorm,
    UNetOps,
    UpConv2x2,
    check_choice,
    group_count,
    max_pool_2x2,
    resample_to,
)

Array = jax.Array
Dtype = Any

NORMS = ("batch", "group", "layer", "none")
OUTPUT_ACTIVATIONS = ("softplus", "relu", "exp", "none")


class ConvBlock(nn.Module):
    """Two ``conv3x3 -> norm -> relu`` layers (Ronneberger et al. 2015, Fig. 1).

    Attributes:
      features: output channels.
      norm: ``"batch"``, ``"group"`` (:func:`~sssjax.models.layers.group_count` groups),
        ``"layer"`` (over the channel axis at each pixel) or ``"none"``.
      ops: the op implementations.
      dtype: computation dtype.
    """

    features: int
    norm: str = "group"
    ops: UNetOps = XLA_OPS
    dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: Array | tuple[Array, Array], *, train: bool = False) -> Array:
        """Map ``(B, H, W, Cin)`` (or a pair, concatenated on the channel axis) to
        ``(B, H, W, features)``."""
        for _ in range(2):
            x = Conv3x3(self.features, use_bias=self.norm == "none", ops=self.ops, dtype=self.dtype)(x)
            x = _normalize_relu(x, self.norm, train=train, dtype=self.dtype, ops=self.ops)
        return x


def _normalize_relu(x: Array, norm: str, *, train: bool, dtype: Dtype | None, ops: UNetOps) -> Array:
    """``relu(norm(x))``; GroupNorm fuses the two (:class:`GroupNorm`'s ``relu``)."""
    if norm == "group":
        return GroupNorm(num_groups=group_count(x.shape[-1]), dtype=dtype, relu=True, ops=ops)(x)
    if norm == "layer":
        x = nn.LayerNorm(dtype=dtype)(x)
    elif norm == "batch":
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, dtype=dtype)(x)
    return nn.relu(x)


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
      ops: the op implementations (the 1x1 convs' ``dot_general``, the 2x upsampling).
    """

    inter_channels: int
    resample: str = "bilinear"
    dtype: Dtype | None = None
    ops: UNetOps = XLA_OPS

    @nn.compact
    def __call__(self, x: Array, g: Array) -> Array:
        """Gate the skip ``x (B, H, W, Cx)`` with the gating signal ``g (B, h, w, Cg)``.

        Returns:
          ``x * alpha``, ``(B, H, W, Cx)``.
        """
        if x.ndim != 4 or g.ndim != 4 or x.shape[0] != g.shape[0]:
            raise ValueError(f"x and g must be (B, H, W, C) with the same B, got {x.shape} and {g.shape}")
        ops = self.ops.for_dtype(jnp.result_type(x, jnp.float32) if self.dtype is None else self.dtype)
        dot = ops.dot_general
        theta_x = nn.Dense(self.inter_channels, use_bias=False, dtype=self.dtype, dot_general=dot, name="W_x")(x)
        phi_g = nn.Dense(self.inter_channels, use_bias=True, dtype=self.dtype, dot_general=dot, name="W_g")(g)
        if phi_g.shape[1:3] != x.shape[1:3]:
            phi_g = resample_to(phi_g, x.shape[1:3], method=self.resample, ops=ops)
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
      ops: how the layers are computed (:func:`sssjax.models.layers.resolve_ops`; the
        portable XLA ops by default).
      dtype: computation dtype (parameters stay float32).
    """

    out_channels: int = 3
    features: Sequence[int] = (16, 32, 64, 128)
    attention: bool = True
    norm: str = "group"
    output_activation: str = "softplus"
    ops: UNetOps = XLA_OPS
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
        check_choice(self.norm, NORMS, "norm")
        check_choice(self.output_activation, OUTPUT_ACTIVATIONS, "output_activation")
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
            h = ConvBlock(f, self.norm, self.ops, self.dtype, name=f"down_{level}")(h, train=train)
            if level < len(features) - 1:
                skips.append(h)
                h = max_pool_2x2(h, self.ops)

        for level in range(len(features) - 2, -1, -1):
            f = features[level]
            skip = skips[level]
            if self.attention:
                skip = AttentionGate(max(f // 2, 1), dtype=self.dtype, ops=self.ops, name=f"gate_{level}")(skip, h)
            up = UpConv2x2(f, self.ops, self.dtype, name=f"up_{level}")(h)
            h = ConvBlock(f, self.norm, self.ops, self.dtype, name=f"dec_{level}")((skip, up), train=train)

        dot = self.ops.for_dtype(h.dtype).dot_general
        y = nn.Dense(
            self.out_channels,
            dtype=self.dtype,
            name="head",
            dot_general=dot,
            bias_init=nn.initializers.constant(_HEAD_BIAS[self.output_activation]),
        )(h)
        return _OUTPUT_FNS[self.output_activation](y)
