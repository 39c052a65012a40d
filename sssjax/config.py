"""Experiment configs: ``experiments/NAME.py`` files with ``get_config(arg=None) -> ConfigDict``.

``load_config("experiments/ablate_losses.py:loss=msle")`` imports the file and calls
``get_config("loss=msle")`` (big_vision style). ``parse_arg("smoke,loss=msle")`` turns such an
argument into a dict (a bare word is ``True``).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import ml_collections


def parse_arg(arg: str | None) -> dict[str, Any]:
    """``"smoke,loss=msle,steps=10"`` -> ``{"smoke": True, "loss": "msle", "steps": 10}``."""
    out: dict[str, Any] = {}
    for part in (arg or "").split(","):
        part = part.strip()
        if not part:
            continue
        if "=" in part:
            k, v = part.split("=", 1)
            for cast in (int, float):
                try:
                    v = cast(v)
                    break
                except ValueError:
                    pass
            out[k.strip()] = v
        else:
            out[part] = True
    return out


def load_config(spec: str) -> ml_collections.ConfigDict:
    """Load ``PATH[:ARG]``; errors name the file."""
    path, _, arg = spec.partition(":")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: config file not found")
    mod_spec = importlib.util.spec_from_file_location(f"sssjax_config_{p.stem}", p)
    module = importlib.util.module_from_spec(mod_spec)
    import sys

    sys.path.insert(0, str(p.parent.resolve()))  # lets configs import experiments/common.py
    try:
        mod_spec.loader.exec_module(module)
    finally:
        sys.path.pop(0)
    if not hasattr(module, "get_config"):
        raise ValueError(f"{p}: an experiment config must define get_config(arg=None)")
    config = module.get_config(arg or None)
    if not isinstance(config, ml_collections.ConfigDict):
        raise ValueError(f"{p}: get_config must return an ml_collections.ConfigDict")
    return config
