"""Free space before writing: a full disk (or a file-size limit) is one clear error naming the
folder and the bytes, raised before the write, never a half-written file, a SIGBUS from a memory
map or a storm of writer-thread tracebacks."""

from __future__ import annotations

import os
import resource
import shutil
from pathlib import Path


class DiskSpaceError(OSError):
    """The folder's disk has less free space than the data about to be written needs."""


def existing_ancestor(path: str | os.PathLike) -> Path:
    """``path`` or its nearest folder that exists (whose disk the data will land on)."""
    probe = Path(path).absolute()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    return probe


def check_space(
    path: str | os.PathLike,
    needed_bytes: int,
    *,
    what: str,
    largest_file: int | None = None,
    margin_fraction: float = 0.05,
    margin_bytes: int = 16 << 20,
) -> int:
    """Raise :class:`DiskSpaceError` unless the disk of ``path`` has ``needed_bytes`` plus a margin
    free, and the process may write a file of ``largest_file`` bytes (``ulimit -f``). ``what``
    names the data in the message. Returns the free bytes."""
    probe = existing_ancestor(path)
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if largest_file is not None and limit != resource.RLIM_INFINITY and largest_file > limit:
        raise DiskSpaceError(
            f"{probe}: {what} writes a file of about {largest_file / 2**20:.1f} MiB, over this process's "
            f"file-size limit of {limit / 2**20:.1f} MiB (ulimit -f)"
        )
    free = int(shutil.disk_usage(probe).free)
    want = int(needed_bytes * (1 + margin_fraction)) + margin_bytes
    if free < want:
        raise DiskSpaceError(
            f"{probe}: {free / 2**30:.2f} GiB free, but {what} take about {needed_bytes / 2**30:.3f} GiB "
            f"(+{margin_fraction:.0%} and {margin_bytes / 2**20:.0f} MiB margin): free space or write elsewhere"
        )
    return free
