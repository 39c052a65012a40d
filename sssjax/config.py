"""Experiment configs: ``experiments/NAME.py`` files with ``get_config(arg=None) -> ConfigDict``.

``load_config("experiments/ablate_losses.py:loss=msle")`` (or ``"ablate_losses:loss=msle"`` from
any folder) imports the file and calls
``get_config("loss=msle")`` (big_vision style). ``parse_arg("smoke,loss=msle")`` turns such an
argument into a dict (a bare word is ``True``). An argument the config never reads (a typo such
as ``step=4`` for ``steps=4``) is an error naming it and the arguments the config does read.
"""

from __future__ import annotations

import contextvars
import importlib.util
from pathlib import Path

import ml_collections


class ConfigArgs(dict):
    """The parsed argument; remembers which keys the config asked for (``get``, ``in``, ``[]``)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.asked: set[str] = set()

    def get(self, key, default=None):
        self.asked.add(key)
        return super().get(key, default)

    def __contains__(self, key):
        self.asked.add(key)
        return super().__contains__(key)

    def __getitem__(self, key):
        self.asked.add(key)
        return super().__getitem__(key)


# The arguments parsed while load_config runs a config's get_config (checked for unused keys).
_PARSED: contextvars.ContextVar[list | None] = contextvars.ContextVar("sssjax_config_parsed", default=None)


def parse_arg(arg: str | None) -> ConfigArgs:
    """``"smoke,loss=msle,steps=10"`` -> ``{"smoke": True, "loss": "msle", "steps": 10}``."""
    out = ConfigArgs()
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
    parsed = _PARSED.get()
    if parsed is not None:
        parsed.append(out)
    return out


def experiments_dir() -> Path:
    """The ``experiments/`` folder beside the ``sssjax`` package (a checkout or an editable install)."""
    return Path(__file__).resolve().parents[1] / "experiments"


def resolve_config(path: str) -> Path:
    """A config file from a path (absolute, or relative to the working directory) or a name
    (``paper``, ``paper.py``, ``experiments/paper.py``) looked up in :func:`experiments_dir`, so
    configs load from any working directory."""
    p = Path(path).expanduser()
    if p.is_file():
        return p
    if not p.is_absolute():
        name = p if p.suffix == ".py" else p.with_suffix(".py")
        for cand in (
            experiments_dir() / name,
            experiments_dir() / Path(*name.parts[1:])
            if len(name.parts) > 1 and name.parts[0] == "experiments"
            else None,
        ):
            if cand is not None and cand.is_file():
                return cand
    raise FileNotFoundError(f"{p}: config file not found (looked in the working directory and in {experiments_dir()})")


def load_config(spec: str) -> ml_collections.ConfigDict:
    """Load ``PATH[:ARG]`` (``PATH`` as :func:`resolve_config` finds it); errors name the file."""
    path, _, arg = spec.partition(":")
    p = resolve_config(path)
    if p.suffix != ".py":
        raise ValueError(
            f"{p}: not a config file; expected a Python file that defines get_config(arg=None) "
            "(experiments/NAME.py, or NAME); a run folder's config.json records a run's settings "
            "and is not loaded as a config"
        )
    mod_spec = importlib.util.spec_from_file_location(f"sssjax_config_{p.stem}", p)
    module = importlib.util.module_from_spec(mod_spec)
    import sys

    sys.path.insert(0, str(p.parent.resolve()))  # lets configs import experiments/common.py
    try:
        mod_spec.loader.exec_module(module)
    except Exception as e:  # a config file is user code: any failure is reported with its name
        line = f" (line {e.lineno})" if isinstance(e, SyntaxError) and e.lineno else ""
        raise ValueError(f"{p}: could not be loaded{line}: {type(e).__name__}: {e}") from e
    finally:
        sys.path.pop(0)
    if not hasattr(module, "get_config"):
        raise ValueError(f"{p}: an experiment config must define get_config(arg=None)")
    parsed: list[ConfigArgs] = []
    token = _PARSED.set(parsed)
    try:
        config = module.get_config(arg or None)
    except Exception as e:  # user code as well: any failure is reported with the file's name
        raise ValueError(f"{p}: get_config({arg!r}) failed: {type(e).__name__}: {e}") from e
    finally:
        _PARSED.reset(token)
    if not isinstance(config, ml_collections.ConfigDict):
        raise ValueError(f"{p}: get_config must return an ml_collections.ConfigDict")
    for args in parsed:
        unused = sorted(set(args) - args.asked)
        if unused:
            raise ValueError(
                f"{p}: config argument(s) {', '.join(unused)} not used by this config "
                f"(it reads: {', '.join(sorted(args.asked)) or 'nothing'})"
            )
    return config


def apply_overrides(config: ml_collections.ConfigDict, overrides: list[str]) -> ml_collections.ConfigDict:
    """Apply ``--config.SECTION.KEY=VALUE`` overrides (ml_collections' config_flags style) in place.

    The key must exist; the value is a Python literal (``100``, ``1e-3``, ``(16, 32)``, ``True``)
    or else a string, and must have the existing value's type (an int may stand for a float).
    Errors name the override."""
    import ast

    for item in overrides:
        if not item.startswith("--config.") or "=" not in item:
            raise ValueError(f"{item!r}: expected --config.SECTION.KEY=VALUE")
        path, _, text = item[len("--config.") :].partition("=")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        node, parts = config, path.split(".")
        for i, part in enumerate(parts[:-1]):
            if not isinstance(node, ml_collections.ConfigDict) or part not in node:
                raise ValueError(f"{item}: config has no {'.'.join(parts[: i + 1])!r}")
            node = node[part]
        last = parts[-1]
        if not isinstance(node, ml_collections.ConfigDict) or last not in node:
            raise ValueError(f"{item}: config has no {path!r}")
        old = node[last]
        if isinstance(old, (list, tuple)) and isinstance(value, (list, tuple)):
            value = type(old)(value)
        elif isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if old is not None and type(value) is not type(old):
            raise ValueError(f"{item}: {path} is {type(old).__name__} ({old!r}), got {type(value).__name__}")
        node[last] = value
    return config
