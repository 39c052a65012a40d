"""Neural footprint models, selected by name from the config (``config.model.name``).

``get_model("attention_unet", features=(16, 32, 64, 128))`` is the paper's Attention U-Net
("Learning Footprint Prediction"); ``get_model("unet")`` is the vanilla U-Net of its ablation.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

import flax.linen as nn

from sssjax.models.attention_unet import AttentionGate, UNet
from sssjax.models.layers import CONV_IMPLS, UNetOps, resolve_ops

MODELS: Mapping[str, Callable[..., nn.Module]] = MappingProxyType(
    {
        "attention_unet": functools.partial(UNet, attention=True),
        "unet": functools.partial(UNet, attention=False),
        # Fully convolutional: the whole HF image to per-pixel basis coefficients (sssjax.models.dense).
        "dense_attention_unet": functools.partial(UNet, attention=True),
    }
)
DENSE_MODELS = frozenset({"dense_attention_unet"})


def get_model(name: str, *, conv_impl: str = "auto", **kwargs: Any) -> nn.Module:
    """Build the model registered under ``name``.

    Args:
      name: ``"attention_unet"`` (``UNet(attention=True)``), ``"unet"``
        (``UNet(attention=False)``) or ``"dense_attention_unet"`` (the attention net run over whole
        images to basis coefficients, :mod:`sssjax.models.dense`).
      conv_impl: how the layers are computed (``"auto"``, ``"xla"``, ``"im2col"``, ``"cpu"``,
        ``"native"``; :mod:`sssjax.models.layers`), resolved here, once, to the model's ``ops``.
      **kwargs: further ``UNet`` fields (``features``, ``norm``, ``output_activation``,
        ``dtype``, ``out_channels``); ``attention`` is fixed by the name.

    Returns:
      an unbound Flax Linen module; ``model.init(key, x)`` / ``model.apply(params, x)`` with
      ``x (B, K, K, Cin) -> (B, K, K, out_channels)``.
    """
    if name not in MODELS:
        raise ValueError(f"name must be one of {sorted(MODELS)}, got {name!r}")
    if "attention" in kwargs:
        raise ValueError(f"attention is fixed by the model name ({name!r}); pick 'attention_unet' or 'unet'")
    if "ops" in kwargs:
        raise ValueError("get_model takes conv_impl (a name), not ops; build UNet(ops=...) directly for custom ops")
    return MODELS[name](ops=resolve_ops(conv_impl), **kwargs)


__all__ = ["CONV_IMPLS", "DENSE_MODELS", "MODELS", "AttentionGate", "UNet", "UNetOps", "get_model", "resolve_ops"]
