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

MODELS: Mapping[str, Callable[..., nn.Module]] = MappingProxyType(
    {
        "attention_unet": functools.partial(UNet, attention=True),
        "unet": functools.partial(UNet, attention=False),
    }
)


def get_model(name: str, **kwargs: Any) -> nn.Module:
    """Build the model registered under ``name``.

    Args:
      name: ``"attention_unet"`` (``UNet(attention=True)``) or ``"unet"``
        (``UNet(attention=False)``).
      **kwargs: further ``UNet`` fields (``features``, ``norm``, ``output_activation``,
        ``conv_impl``, ``dtype``, ``out_channels``); ``attention`` is fixed by the name.

    Returns:
      an unbound Flax Linen module; ``model.init(key, x)`` / ``model.apply(params, x)`` with
      ``x (B, K, K, Cin) -> (B, K, K, out_channels)``.
    """
    if name not in MODELS:
        raise ValueError(f"name must be one of {sorted(MODELS)}, got {name!r}")
    if "attention" in kwargs:
        raise ValueError(f"attention is fixed by the model name ({name!r}); pick 'attention_unet' or 'unet'")
    return MODELS[name](**kwargs)


__all__ = ["MODELS", "AttentionGate", "UNet", "get_model"]
