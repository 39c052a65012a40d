"""Dense footprint predictor: the whole high-frequency image to per-pixel basis coefficients.

The paper's U-Net (:mod:`sssjax.models.attention_unet`) predicts each pixel's footprint from its
own ``K x K`` tile, so neighbouring predictions recompute almost the same input. The dense
predictor (``config.model.name = "dense_attention_unet"``) is the same Attention U-Net applied
fully convolutionally to the view's HF input image ``(H, W, Cin)``: its ``R' C`` output channels
at pixel ``x`` are the coefficients ``a_x (R', C)`` of ``x``'s footprint in the dataset's
low-rank basis ``B (R', K, K, C)`` (docs/design.md, "Footprints may be held in a low-rank
basis"),

    F_x[.., c] = sum_r a_{x, r, c} B_r[.., c],

so one pass predicts every pixel, and relighting is ``R'`` FFT convolutions
(:func:`sssjax.lowrank.relight_lowrank`). It is trained on crops of the training views'
dot-consistent coefficient maps (every fitted pixel supervised, :func:`dense_loss`); since the
basis is orthonormal per channel, the coefficient error is the footprint error.

Pure functions of arrays; the model is a Flax module built by :func:`sssjax.models.get_model`.
"""

from __future__ import annotations

from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from sssjax import basis as basis_lib

Array = jax.Array


def depth_factor(model: nn.Module) -> int:
    """``2 ** (depth - 1)``: the spatial sizes the U-Net takes are multiples of it."""
    return 2 ** (len(tuple(model.features)) - 1)


def apply_dense(model: nn.Module, params: Any, images: Array, *, basis_size: int, light: Array | None = None) -> Array:
    """Coefficient maps of images of any size (zero-padded to the U-Net's size multiple).

    Args:
      model: the dense U-Net (``out_channels = basis_size * C``).
      params: its parameters.
      images: ``(B, H, W, Cin)`` HF input images (or crops of them).
      basis_size: ``R'``, the basis functions per channel.
      light: ``(B, H, W, C)`` measured light (2A - black, target units) for a model that predicts
        coefficients per unit of it (``a = E_meas * g``, the dense analogue of the energy
        parameterisations, :mod:`sssjax.models.parameterisation`); ``None``: the output is ``a``.

    Returns:
      ``(B, H, W, R', C)`` coefficients in target units.
    """
    b, h, w, _ = images.shape
    f = depth_factor(model)
    ph, pw = -h % f, -w % f
    x = jnp.pad(images, ((0, 0), (0, ph), (0, pw), (0, 0))) if ph or pw else images
    out = model.apply({"params": params}, x)[:, :h, :w]
    out = out.reshape(b, h, w, basis_size, out.shape[-1] // basis_size)
    return out if light is None else out * jnp.maximum(light, 0.0)[..., None, :]


def apply_dense_banded(
    model: nn.Module,
    params: Any,
    image: Array,
    *,
    basis_size: int,
    band_rows: int = 256,
    halo: int = 32,
    light: Array | None = None,
    planar: bool = False,
) -> Array:
    """:func:`apply_dense` of one large image ``(H, W, Cin)`` in bands of ``band_rows`` output rows,
    each computed from a window with ``halo`` rows of context above and below, clamped inside the
    image (a loop over windows of one shape: one compiled band, the memory of one band's
    activations, each band written straight into the output). Equal to the whole-image pass when
    ``halo`` covers the net's receptive field and its norm is per pixel. Returns ``(H, W, R', C)``,
    or with ``planar`` the layout ``(R', C, H, W)`` the FFT relighting reads
    (:func:`sssjax.lowrank.relight_planar`), without an intermediate copy."""
    h, w, _ = image.shape
    f = depth_factor(model)
    hp = -(-h // f) * f  # the whole-image pass pads to a multiple of f too
    band = min(hp, max(f, -(-band_rows // f) * f))
    window = min(hp, band + 2 * (-(-halo // f) * f))
    x = jnp.pad(image, ((0, hp - h), (0, 0), (0, 0)))
    e = None if light is None else jnp.pad(light, ((0, hp - h), (0, 0), (0, 0)))
    n = -(-hp // band)
    out_start = jnp.minimum(jnp.arange(n) * band, hp - band)
    win_start = jnp.clip(out_start - (window - band) // 2, 0, hp - window)
    c = model.out_channels // basis_size
    axis = 2 if planar else 0

    def one(i, out):
        rows = lax.dynamic_slice_in_dim(x, win_start[i], window, axis=0)[None]
        lit = None if e is None else lax.dynamic_slice_in_dim(e, win_start[i], window, axis=0)[None]
        a = apply_dense(model, params, rows, basis_size=basis_size, light=lit)[0]
        a = lax.dynamic_slice_in_dim(a, out_start[i] - win_start[i], band, axis=0)  # (band, W, R', C)
        if planar:
            a = jnp.transpose(a, (2, 3, 0, 1))
        return lax.dynamic_update_slice_in_dim(out, a.astype(out.dtype), out_start[i], axis=axis)

    shape = (basis_size, c, hp, w) if planar else (hp, w, basis_size, c)
    out = lax.fori_loop(0, n, one, jnp.zeros(shape, jnp.float32))
    return out[:, :, :h] if planar else out[:h]


def tile_predict(model: nn.Module, basis: Array, *, relative: bool = False) -> Callable:
    """``predict(params, inputs (B, K, K, Cin), energy (B, C)) -> footprints (B, K, K, C)``: the
    dense model on each tile alone, read at the tile's centre pixel ``(K // 2, K // 2)`` (the
    interface of :func:`sssjax.train.make_predict`, for code that works on tiles; ``energy`` scales
    the coefficients of a ``relative`` model). Whole views are predicted with :func:`apply_dense`
    instead, with full context."""
    basis = jnp.asarray(basis, jnp.float32)
    r = basis.shape[0]

    def predict(params, inputs, energy):
        k = inputs.shape[1]
        a = apply_dense(model, params, inputs, basis_size=r)[:, k // 2, k // 2]  # (B, R', C)
        if relative:
            a = a * jnp.maximum(energy, 0.0)[:, None, :]
        return jnp.maximum(basis_lib.reconstruct(a, basis), 0.0)

    return predict


def dense_loss(pred: Array, target: Array, weight: Array, *, tile_values: int) -> Array:
    """Weighted mean squared footprint error of coefficient maps (orthonormal basis: the
    coefficient error equals the footprint error), per footprint value as the tile MSE.

    Args:
      pred, target: ``(B, S, S, R', C)`` coefficients.
      weight: ``(B, S, S)`` per-pixel weights (1 on supervised training pixels, 0 elsewhere).
      tile_values: ``K^2 C``, the values of one footprint.

    Returns:
      ``sum_x w_x ||a_x - a*_x||^2 / (K^2 C sum_x w_x)``.
    """
    err = jnp.sum(jnp.square(pred - target), axis=(-2, -1))
    return jnp.sum(weight * err) / (jnp.maximum(jnp.sum(weight), 1.0) * tile_values)


def footprints_at(coeffs: Array, coords: Array, basis: Array) -> Array:
    """Footprints ``(N, K, K, C)`` (clipped at 0) at ``coords (N, 2)`` of a coefficient map
    ``(H, W, R', C)``."""
    a = coeffs[coords[:, 0], coords[:, 1]]
    return jnp.maximum(basis_lib.reconstruct(a, jnp.asarray(basis, coeffs.dtype)), 0.0)
