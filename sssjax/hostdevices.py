"""How many XLA CPU devices a process gets (imported before JAX starts; no JAX import here).

XLA CPU runs each fused elementwise loop on one thread per device (``docs/measurements.md``), so
on a CPU-only machine training and relighting gain from splitting the batch (or the image rows)
over several *host* devices: the U-Net's training step ran 1.7x faster over two host devices
than on one on this project's 2-core machine (``experiments/benchmarks/bench_unet.py``, rows
``sssjax auto`` and ``[2 host devices]``), with results equal up to reduction order.

:func:`configure_host_devices` adds ``--xla_force_host_platform_device_count=N`` to
``XLA_FLAGS`` unless it is there already; ``N`` is ``SSSJAX_CPU_DEVICES`` if set, else the
number of CPU cores this process may use, at most :data:`MAX_DEFAULT_DEVICES`. It only affects
the CPU platform (GPU runs keep using their accelerators) and must run before JAX creates its
backends; the ``sssjax`` CLI, ``experiments/common.py`` and the benchmarks call it first thing.

:func:`configure_compile_cache` points JAX's persistent compilation cache at a per-user folder
(``SSSJAX_XLA_CACHE``, default ``$XDG_CACHE_HOME/sssjax/xla`` or ``~/.cache/sssjax/xla``) unless
``JAX_COMPILATION_CACHE_DIR`` is set already or ``SSSJAX_XLA_CACHE`` is ``0``: a verb's XLA
compiles are then paid once per machine and program, not once per process (docs/measurements.md,
"Where a fresh process's time goes: compiles"). The CLI calls it beside
:func:`configure_host_devices`.
"""

from __future__ import annotations

import os
from typing import MutableMapping

FLAG = "--xla_force_host_platform_device_count"
ENV = "SSSJAX_CPU_DEVICES"
MAX_DEFAULT_DEVICES = 8
CACHE_ENV = "SSSJAX_XLA_CACHE"
# Compiles shorter than this are not cached (JAX's own default is 1 s; the verbs' small programs
# add up to tens of seconds a process, so they are kept too).
CACHE_MIN_COMPILE_SECS = "0.5"


def default_count() -> int:
    """CPU cores available to this process, capped at :data:`MAX_DEFAULT_DEVICES`."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        n = os.cpu_count() or 1
    return max(1, min(n, MAX_DEFAULT_DEVICES))


def configure_host_devices(environ: MutableMapping[str, str] | None = None, *, count: int | None = None) -> int | None:
    """Set the XLA CPU host-device count in ``environ`` (default ``os.environ``).

    ``count`` asks for a fixed number of devices (benchmarks that time a given split);
    otherwise it is ``SSSJAX_CPU_DEVICES`` or :func:`default_count`.

    Returns the count set, or ``None`` when ``XLA_FLAGS`` already names it (the user's choice
    wins). Raises ``ValueError`` naming ``SSSJAX_CPU_DEVICES`` (or ``count``) if it is not a
    positive integer.
    """
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if FLAG.lstrip("-") in flags:
        return None
    raw = env.get(ENV)
    if count is not None:
        if count < 1:
            raise ValueError(f"count={count!r}: expected a positive integer number of XLA CPU devices")
        n = count
    elif raw is None or raw == "":
        n = default_count()
    else:
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"{ENV}={raw!r}: expected a positive integer number of XLA CPU devices")
    env["XLA_FLAGS"] = f"{flags} {FLAG}={n}".strip()
    return n


def configure_compile_cache(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Point JAX's persistent compilation cache at sssjax's per-user folder in ``environ``
    (default ``os.environ``), before JAX is imported. Returns the folder, or None where the user
    chose (``JAX_COMPILATION_CACHE_DIR`` set) or switched it off (``SSSJAX_XLA_CACHE=0``)."""
    env = os.environ if environ is None else environ
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    choice = env.get(CACHE_ENV, "").strip()
    if choice in ("0", "off", "false", "no"):
        return None
    if choice:
        folder = os.path.expanduser(choice)
    else:
        base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = os.path.join(base, "sssjax", "xla")
    env["JAX_COMPILATION_CACHE_DIR"] = folder
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", CACHE_MIN_COMPILE_SECS)
    return folder
