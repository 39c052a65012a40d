"""Cameras that deliver raw files into a folder (:class:`TetheredRawCamera`)."""

from __future__ import annotations

import os
import shlex
import subprocess
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from hw.devices import CaptureError, Frame
from hw.camera.common import CameraConfigError


def _default_reader(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    from sssjax.io.images import read_raw

    raw = read_raw(path)
    return raw.mosaic, {"cfa": raw.cfa, "black_level": list(raw.black_level), "white_level": raw.white_level}


class TetheredRawCamera:
    """A camera that delivers raw files into ``folder`` (gphoto2 tethering, a vendor's tool).

    Each :meth:`capture` runs ``command`` (a shell string, or an argument list run without a
    shell; ``{index}`` (plan position), ``{shot}`` (1, 2, ... per command run, unique across
    retries) and ``{folder}`` are replaced), then waits up to ``timeout_s`` for exactly one new
    (or rewritten) raw file (extension in ``extensions``) whose size has stopped changing for
    ``stable_s``, and reads it (``reader(path) -> (mosaic, info)``, default
    :func:`sssjax.io.images.read_raw`; a file still being written is read again once it grows).
    More than one new raw file means a late file of an earlier shot: all are set aside and the
    capture fails (:class:`CaptureError`), so the runner shoots again. ``frame_id`` counts raw
    files that arrived, so a set-aside file shows as a drop to :class:`CheckedCamera`.

    Example command: ``gphoto2 --capture-image-and-download --filename {folder}/shot_{shot}.%C``.
    """

    backend = "tethered"

    def __init__(
        self,
        folder: str | os.PathLike,
        command: str | Sequence[str],
        *,
        timeout_s: float = 30.0,
        poll_s: float = 0.05,
        stable_s: float = 0.2,
        extensions: Sequence[str] | None = None,
        reader: Callable[[Path], tuple[np.ndarray, dict[str, Any]]] | None = None,
        command_timeout_s: float | None = None,
    ):
        from sssjax.io.images import RAW_EXTENSIONS

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise CameraConfigError(f"tethered camera folder {self.folder} does not exist")
        if isinstance(command, str):
            if not command.strip():
                raise ValueError("command must not be empty")
        elif not command:
            raise ValueError("command must not be empty")
        self.command = command
        self.timeout_s, self.poll_s, self.stable_s = float(timeout_s), float(poll_s), float(stable_s)
        self.command_timeout_s = command_timeout_s if command_timeout_s is not None else max(60.0, self.timeout_s)
        self.extensions = tuple(e.lower() for e in (extensions or RAW_EXTENSIONS))
        self.reader = reader or _default_reader
        self._seen = self._raw_files()  # name -> mtime_ns: a rewritten file counts as new
        self._shots = 0
        self._arrived = 0
        self._set_aside = 0  # raw files that arrived but were not returned, since the last frame
        self.cfa: str | None = None
        self.black_level: list[float] | None = None
        self.white_level: float | None = None
        self._shape: tuple[int, ...] | None = None
        self.settings: dict[str, Any] = {"command": command if isinstance(command, str) else list(command)}

    @property
    def shape(self) -> tuple[int, ...] | None:
        return self._shape

    def _raw_files(self) -> dict[str, int]:
        out = {}
        for p in self.folder.iterdir():
            if p.suffix.lower() in self.extensions and ".partial" not in p.name:
                try:
                    st = p.stat()
                except OSError:
                    continue
                out[p.name] = st.st_mtime_ns
        return out

    def _new_files(self) -> list[str]:
        return sorted(n for n, m in self._raw_files().items() if self._seen.get(n) != m)

    def _run_command(self, index: int) -> None:
        self._shots += 1

        def fill(s: str) -> str:
            return (
                s.replace("{index}", str(index))
                .replace("{shot}", str(self._shots))
                .replace("{folder}", str(self.folder))
            )

        if isinstance(self.command, str):
            args: Any = fill(self.command)
            shell = True
        else:
            args, shell = [fill(a) for a in self.command], False
        try:
            res = subprocess.run(args, shell=shell, capture_output=True, text=True, timeout=self.command_timeout_s)
        except subprocess.TimeoutExpired as e:
            raise CaptureError(f"trigger command timed out after {self.command_timeout_s} s: {args}") from e
        except OSError as e:
            raise CaptureError(f"trigger command could not run: {args} ({e})") from e
        if res.returncode != 0:
            tail = (res.stderr or res.stdout or "").strip()[-500:]
            raise CaptureError(f"trigger command exited {res.returncode}: {args}: {tail}")

    def _wait_for_file(self) -> Path:
        deadline = time.monotonic() + self.timeout_s
        last: tuple[str, int] | None = None
        stable_since = 0.0
        while True:
            new = self._new_files()
            if len(new) > 1:
                self._set_aside_files(new)
                raise CaptureError(
                    f"{len(new)} new raw files appeared ({', '.join(new)}): a late file of an "
                    "earlier shot? all set aside"
                )
            if new:
                path = self.folder / new[0]
                try:
                    size = path.stat().st_size
                except OSError:
                    size = -1
                now = time.monotonic()
                if last != (new[0], size):
                    last, stable_since = (new[0], size), now
                elif size > 0 and now - stable_since >= self.stable_s:
                    return path
            if time.monotonic() > deadline:
                what = f"{new[0]} kept changing or could not be read" if new else "no new raw file appeared"
                raise CaptureError(f"tethered camera: {what} in {self.folder} within {self.timeout_s} s")
            time.sleep(self.poll_s)

    def _set_aside_files(self, names: Sequence[str]) -> None:
        files = self._raw_files()
        self._seen.update({n: files.get(n) for n in names})
        self._arrived += len(names)
        self._set_aside += len(names)

    def capture(self, *, index: int) -> Frame:
        t0 = time.monotonic()
        # Files that arrived since the last capture belong to an earlier shot.
        self._set_aside_files(self._new_files())
        self._run_command(index)
        deadline = time.monotonic() + self.timeout_s
        while True:
            path = self._wait_for_file()
            try:
                mosaic, info = self.reader(path)
                break
            except Exception as e:  # a file still being written reads as truncated: wait for it to grow
                if time.monotonic() > deadline:
                    self._set_aside_files([path.name])
                    raise CaptureError(f"tethered camera: cannot read {path} ({e})") from e
                size = path.stat().st_size
                while path.stat().st_size == size and time.monotonic() < deadline:
                    time.sleep(self.poll_s)
        self._seen[path.name] = self._raw_files().get(path.name)
        self._arrived += 1
        mosaic = np.asarray(mosaic)
        if mosaic.dtype != np.uint16:
            mosaic = mosaic.astype(np.uint16)
        self.cfa = info.get("cfa", self.cfa)
        self.black_level = info.get("black_level", self.black_level)
        self.white_level = info.get("white_level", self.white_level)
        self._shape = mosaic.shape
        discarded, self._set_aside = self._set_aside, 0
        meta = {
            "backend": self.backend,
            "index": index,
            "frame_id": self._arrived,
            "discarded": discarded,
            "file": path.name,
            "cfa": self.cfa,
            "black_level": self.black_level,
            "white_level": self.white_level,
            "bit_depth": int(np.ceil(np.log2(float(self.white_level) + 1))) if self.white_level else None,
            "capture_s": time.monotonic() - t0,
        }
        return Frame(mosaic, meta)

    def probe(self) -> Frame:
        """Take one shot to learn the frame size, CFA and levels (before a session starts)."""
        return self.capture(index=-1)

    def close(self) -> None:
        pass


def command_string(command: str | Sequence[str]) -> str:
    """A command as one shell-quoted string (for logs and session metadata)."""
    return command if isinstance(command, str) else " ".join(shlex.quote(c) for c in command)
