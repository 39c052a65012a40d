"""Projector backend: a fullscreen pyglet (OpenGL) window that shows frames pixel-exact.

A DLP projector is a second display. :class:`PygletProjector` opens a fullscreen window on
the chosen monitor and shows each frame at its native resolution, never scaled: the 8-bit
image is uploaded to a texture and copied 1:1 into an 8-bit-per-channel, double-buffered
framebuffer with ``glBlitFramebuffer`` (nearest filtering, no shader, no sRGB conversion, no
dithering), then the buffers are swapped with vsync on and ``glFinish`` waits for the swap.
After opening, the window's position, size and framebuffer size are checked against the
monitor and the expected projector shape: a desktop scaling factor, a window manager that
moved the window, or a wrong monitor is a :class:`ProjectorSetupError`, never a silently
resampled pattern.

Sessions record linear pattern values (docs/design.md). The projector's response is undone at
display time by a per-channel LUT ``(L, 3)`` uint8 (linear value ``i / (L - 1)`` -> display
value), fitted by :func:`hw.calibrate.fit_lut`; :func:`lut_to_display` is the NumPy twin of
:func:`sssjax.sim.sensor.apply_lut`, which the virtual projector uses.

The monitor is chosen by name (pyglet's ``get_monitor_name()``: the RandR output name such as
``HDMI-1`` on Linux) and/or by geometry ``(x, y, width, height)`` in desktop pixels from
``pyglet.display.get_display().get_screens()`` (:func:`list_monitors`); the choice itself is
the pure function :func:`select_monitor`. pyglet is imported only when a window is opened, so
this module imports on machines without a display.
"""

from __future__ import annotations

import ctypes
import dataclasses
import os
import re
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np


class ProjectorSetupError(RuntimeError):
    """The projector window cannot show frames pixel-exact (wrong monitor, size, scaling,
    framebuffer depth) or was closed."""


@dataclasses.dataclass(frozen=True)
class MonitorInfo:
    """One display output: its name and desktop geometry in pixels."""

    name: str
    x: int
    y: int
    width: int
    height: int

    @property
    def geometry(self) -> tuple[int, int, int, int]:
        return (self.x, self.y, self.width, self.height)

    def describe(self) -> str:
        return f"{self.name!r} {self.width}x{self.height}+{self.x}+{self.y}"


_GEOMETRY_RE = re.compile(r"^\s*(\d+)\s*x\s*(\d+)\s*([+-]\s*\d+)\s*([+-]\s*\d+)\s*$")


def parse_geometry(value: Any) -> tuple[int, int, int, int]:
    """A monitor geometry ``(x, y, width, height)`` from a 4-sequence, a mapping with those
    keys, or an X11 geometry string ``"WIDTHxHEIGHT+X+Y"`` (e.g. ``"1920x1080+1920+0"``)."""
    if isinstance(value, str):
        m = _GEOMETRY_RE.match(value)
        if not m:
            raise ValueError(f"geometry {value!r} must look like 'WIDTHxHEIGHT+X+Y', e.g. '1920x1080+1920+0'")
        w, h, x, y = (int(g.replace(" ", "")) for g in m.groups())
        out = (x, y, w, h)
    elif isinstance(value, dict):
        try:
            out = tuple(value[k] for k in ("x", "y", "width", "height"))
        except KeyError as e:
            raise ValueError(f"geometry mapping needs keys x, y, width, height; missing {e}") from None
    elif isinstance(value, (list, tuple)) and len(value) == 4:
        out = tuple(value)
    else:
        raise ValueError(f"geometry must be [x, y, width, height] or 'WIDTHxHEIGHT+X+Y', got {value!r}")
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in out):
        raise ValueError(f"geometry values must be integers, got {value!r}")
    x, y, w, h = (int(v) for v in out)
    if w <= 0 or h <= 0:
        raise ValueError(f"geometry width and height must be positive, got {w}x{h}")
    return (x, y, w, h)


def select_monitor(
    monitors: Sequence[MonitorInfo], *, name: str | None = None, geometry: Sequence[int] | str | None = None
) -> MonitorInfo:
    """Choose the projector's monitor from a list (pure; the list comes from :func:`list_monitors`).

    ``name`` matches exactly, else case-insensitively; ``geometry`` ``(x, y, w, h)`` must match
    exactly; with both, one monitor must match both. With neither, a single monitor is chosen,
    and several are an error (a pattern must never go fullscreen on the operator's screen by
    accident). Every failure lists the monitors there are.
    """
    monitors = list(monitors)
    listing = "; ".join(m.describe() for m in monitors) or "none"
    if not monitors:
        raise ProjectorSetupError("no monitors found (is the projector connected and the display running?)")
    cands = monitors
    if name is not None:
        exact = [m for m in cands if m.name == name]
        cands = exact or [m for m in cands if m.name.lower() == name.lower()]
        if not cands:
            raise ProjectorSetupError(f"no monitor named {name!r}; monitors: {listing}")
    if geometry is not None:
        geo = parse_geometry(geometry)
        cands = [m for m in cands if m.geometry == geo]
        if not cands:
            what = f"named {name!r} with" if name is not None else "with"
            raise ProjectorSetupError(
                f"no monitor {what} geometry {geo[2]}x{geo[3]}+{geo[0]}+{geo[1]}; monitors: {listing}"
            )
    if len(cands) > 1:
        how = "several monitors match" if (name or geometry) else "several monitors and none chosen"
        raise ProjectorSetupError(
            f"{how}: {'; '.join(m.describe() for m in cands)}; choose the projector "
            "by name and/or geometry (x, y, width, height)"
        )
    return cands[0]


# -- LUT ------------------------------------------------------------------------------------


def check_lut(lut: Any, *, name: str = "lut") -> np.ndarray:
    """A LUT as a ``(L, 3)`` uint8 array (L >= 2), or a ValueError naming ``name``."""
    arr = np.asarray(lut)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 2:
        raise ValueError(
            f"{name} must have shape (L, 3) with L >= 2 (linear value -> display value per channel), got {arr.shape}"
        )
    if arr.dtype != np.uint8:
        if not np.issubdtype(arr.dtype, np.integer) or arr.min() < 0 or arr.max() > 255:
            raise ValueError(
                f"{name} must hold 8-bit display values (uint8 0..255), got {arr.dtype} in [{arr.min()}, {arr.max()}]"
            )
        arr = arr.astype(np.uint8)
    return arr


def identity_lut(size: int = 256) -> np.ndarray:
    """The LUT that displays linear value ``v`` as ``round(255 v)`` (no response correction)."""
    return np.repeat(np.round(np.linspace(0.0, 255.0, size))[:, None], 3, axis=1).astype(np.uint8)


def lut_to_display(linear: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """Linear pattern ``(..., 3)`` in [0, 1] -> 8-bit display values ``(..., 3)`` through a
    ``(L, 3)`` LUT: ``lut[round(v (L - 1)), c]`` (values outside [0, 1] clip). Same result as
    :func:`sssjax.sim.sensor.apply_lut` (round half to even), in NumPy."""
    linear = np.asarray(linear)
    if linear.shape[-1:] != (3,):
        raise ValueError(f"linear image must end in 3 channels, got shape {linear.shape}")
    n = lut.shape[0]
    idx = np.clip(np.rint(np.asarray(linear, np.float32) * np.float32(n - 1)), 0, n - 1).astype(np.intp)
    return lut[idx, np.arange(3)]


def load_lut(path: str | os.PathLike) -> np.ndarray:
    """Read a LUT file: ``.npy`` ``(L, 3)`` uint8, or text (``.csv``/``.txt``, L rows of 3 values)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: projector LUT file not found")
    if path.suffix.lower() == ".npy":
        arr = np.load(path, allow_pickle=False)
    else:
        arr = np.loadtxt(path, delimiter="," if path.suffix.lower() == ".csv" else None, ndmin=2)
        if np.any(arr != np.round(arr)):
            raise ValueError(f"{path}: LUT entries must be integers 0..255")
        arr = arr.astype(np.int64)
    return check_lut(arr, name=str(path))


def save_lut(path: str | os.PathLike, lut: np.ndarray) -> None:
    """Write a LUT as ``.npy`` (atomically)."""
    path = Path(path)
    lut = check_lut(lut)
    tmp = path.with_name(path.stem + ".partial.npy")
    np.save(tmp, lut, allow_pickle=False)
    os.replace(tmp, path)


# -- pyglet ---------------------------------------------------------------------------------


def _pyglet():
    try:
        import pyglet
    except ImportError as e:
        raise ImportError("the pyglet projector needs pyglet: pip install -e '.[hw]' (or pip install pyglet)") from e
    pyglet.options["shadow_window"] = False  # no hidden window on the default display
    import pyglet.window  # noqa: F401
    from pyglet import gl

    return pyglet, gl


def _pyglet_display(display: str | None):
    pyglet, _ = _pyglet()
    try:
        return pyglet.display.Display(name=display) if display else pyglet.display.get_display()
    except Exception as e:  # NoSuchDisplayException and platform errors
        if display is None and os.name == "posix" and not os.environ.get("DISPLAY"):
            raise ProjectorSetupError(
                "no display to open the projector window on: $DISPLAY is not set "
                "(run on the rig's desktop session, or set projector.display)"
            ) from e
        raise ProjectorSetupError(f"cannot open display {display or os.environ.get('DISPLAY')!r}: {e}") from e


def list_monitors(display: str | None = None) -> list[MonitorInfo]:
    """The monitors pyglet sees (``display``: an X11 display name such as ``":1"``; None = default)."""
    disp = _pyglet_display(display)
    return [
        MonitorInfo(str(s.get_monitor_name()), int(s.x), int(s.y), int(s.width), int(s.height))
        for s in disp.get_screens()
    ]


class PygletProjector:
    """A fullscreen pyglet window showing frames pixel-exact on one monitor.

    ``shape`` is the projector's ``(height, width)``; ``name`` / ``geometry`` choose the monitor
    (:func:`select_monitor`); ``lut`` ``(L, 3)`` uint8 maps linear values to display values
    (None: :func:`identity_lut`); ``flips`` swaps per :meth:`show` (with vsync each waits one
    refresh: 2 guarantees the new frame has been scanned out once on drivers that queue a
    frame); ``display`` an X11 display name. Escape or closing the window makes the next
    :meth:`show` raise, which stops an acquisition cleanly (it stays resumable).
    """

    backend = "pyglet"

    def __init__(
        self,
        shape: tuple[int, int],
        *,
        name: str | None = None,
        geometry: Sequence[int] | str | None = None,
        lut: np.ndarray | None = None,
        vsync: bool = True,
        flips: int = 1,
        display: str | None = None,
        timeout_s: float = 3.0,
    ):
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"shape must be (height, width) of the projector, got {shape}")
        if flips < 1:
            raise ValueError(f"flips must be >= 1, got {flips}")
        self.shape = (int(shape[0]), int(shape[1]))
        self.lut = identity_lut() if lut is None else check_lut(lut)
        self.flips = int(flips)
        self._window = None
        self._closed_by_user = False
        pyglet, gl = _pyglet()
        self._gl = gl
        disp = _pyglet_display(display)
        screens = disp.get_screens()
        infos = [
            MonitorInfo(str(s.get_monitor_name()), int(s.x), int(s.y), int(s.width), int(s.height)) for s in screens
        ]
        self.monitor = select_monitor(infos, name=name, geometry=geometry)
        hp, wp = self.shape
        if (self.monitor.height, self.monitor.width) != (hp, wp):
            raise ProjectorSetupError(
                f"monitor {self.monitor.describe()} is {self.monitor.width}x{self.monitor.height} but the projector "
                f"shape is {wp}x{hp} (width x height): set the display mode to the projector's native resolution "
                "or fix projector.width/height"
            )
        screen = screens[infos.index(self.monitor)]
        config = gl.Config(red_size=8, green_size=8, blue_size=8, double_buffer=True, depth_size=0)
        try:
            self._window = pyglet.window.Window(
                fullscreen=True, screen=screen, vsync=vsync, config=config, caption="sssjax projector"
            )
        except pyglet.window.NoSuchConfigException as e:
            raise ProjectorSetupError(
                f"no 8-bit-per-channel double-buffered OpenGL framebuffer on {self.monitor.describe()}: {e}"
            ) from e
        win = self._window

        @win.event
        def on_close():  # noqa: ANN202  (pyglet handler)
            self._closed_by_user = True

        win.set_mouse_visible(False)
        self._verify(timeout_s)
        self._setup_gl()
        self.show_display(np.zeros((hp, wp, 3), np.uint8))

    # -- setup ----------------------------------------------------------------------------
    def _geometry_problems(self) -> list[str]:
        win, mon = self._window, self.monitor
        hp, wp = self.shape
        problems = []
        loc, size, fb = tuple(win.get_location()), tuple(win.get_size()), tuple(win.get_framebuffer_size())
        if loc != (mon.x, mon.y):
            problems.append(f"window at {loc}, expected the monitor's origin {(mon.x, mon.y)}")
        if size != (wp, hp):
            problems.append(f"window size {size[0]}x{size[1]}, expected {wp}x{hp}")
        if fb != (wp, hp):
            problems.append(f"framebuffer {fb[0]}x{fb[1]}, expected {wp}x{hp} (desktop scaling must be 100%)")
        cfg = win.context.config
        bits = (cfg.red_size, cfg.green_size, cfg.blue_size)
        if bits != (8, 8, 8):
            problems.append(f"framebuffer has {bits} bits per channel, expected (8, 8, 8)")
        return problems

    def _verify(self, timeout_s: float) -> None:
        # Window managers place fullscreen windows asynchronously: poll a little before judging.
        deadline = time.monotonic() + timeout_s
        while True:
            self._window.dispatch_events()
            problems = self._geometry_problems()
            if not problems or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        if problems:
            self.close()
            raise ProjectorSetupError(
                f"projector window on {self.monitor.describe()} is not pixel-exact: " + "; ".join(problems)
            )

    def _setup_gl(self) -> None:
        gl = self._gl
        hp, wp = self.shape
        self._window.switch_to()
        self._tex = gl.GLuint()
        gl.glGenTextures(1, ctypes.byref(self._tex))
        gl.glBindTexture(gl.GL_TEXTURE_2D, self._tex)
        gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_NEAREST)
        gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_NEAREST)
        gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGBA8, wp, hp, 0, gl.GL_RGB, gl.GL_UNSIGNED_BYTE, None)
        self._fbo = gl.GLuint()
        gl.glGenFramebuffers(1, ctypes.byref(self._fbo))
        gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, self._fbo)
        gl.glFramebufferTexture2D(gl.GL_READ_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0, gl.GL_TEXTURE_2D, self._tex, 0)
        status = gl.glCheckFramebufferStatus(gl.GL_READ_FRAMEBUFFER)
        if status != gl.GL_FRAMEBUFFER_COMPLETE:
            self.close()
            raise ProjectorSetupError(f"OpenGL framebuffer object incomplete (status {status:#x})")
        # A blit copies values as they are, provided nothing converts them on the way.
        gl.glDisable(gl.GL_DITHER)
        gl.glDisable(gl.GL_FRAMEBUFFER_SRGB)

    # -- showing --------------------------------------------------------------------------
    def _ready(self) -> None:
        if self._window is None:
            raise ProjectorSetupError("projector is closed")
        self._window.dispatch_events()
        if self._closed_by_user:
            self.close()
            raise ProjectorSetupError("projector window was closed (Escape or the window manager)")
        self._window.switch_to()

    def _blit(self) -> None:
        gl = self._gl
        hp, wp = self.shape
        gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, self._fbo)
        gl.glBindFramebuffer(gl.GL_DRAW_FRAMEBUFFER, 0)
        # Destination rows reversed: image row 0 is the top of the screen, GL's row 0 the bottom.
        gl.glBlitFramebuffer(0, 0, wp, hp, 0, hp, wp, 0, gl.GL_COLOR_BUFFER_BIT, gl.GL_NEAREST)

    def show_display(self, values: np.ndarray) -> None:
        """Show raw 8-bit display values ``(Hp, Wp, 3)`` uint8 (no LUT); returns after the swap."""
        gl = self._gl
        values = np.asarray(values)
        if values.shape != self.shape + (3,) or values.dtype != np.uint8:
            raise ValueError(
                f"display values must be uint8 of shape {self.shape + (3,)}, got {values.dtype} {values.shape}"
            )
        self._ready()
        data = np.ascontiguousarray(values)
        hp, wp = self.shape
        gl.glPixelStorei(gl.GL_UNPACK_ALIGNMENT, 1)
        gl.glBindTexture(gl.GL_TEXTURE_2D, self._tex)
        gl.glTexSubImage2D(
            gl.GL_TEXTURE_2D, 0, 0, 0, wp, hp, gl.GL_RGB, gl.GL_UNSIGNED_BYTE, data.ctypes.data_as(ctypes.c_void_p)
        )
        for _ in range(self.flips):
            self._blit()
            self._window.flip()
        gl.glFinish()

    def show(self, linear: np.ndarray) -> None:
        """Show a linear projector image ``(Hp, Wp, 3)`` in [0, 1] through the LUT; returns
        after the buffer swap has completed (``glFinish``)."""
        linear = np.asarray(linear)
        if linear.shape != self.shape + (3,):
            raise ValueError(f"projector image must be {self.shape + (3,)}, got {linear.shape}")
        if not np.all(np.isfinite(linear)):
            raise ValueError("projector image has NaN or infinite values")
        self.show_display(lut_to_display(linear, self.lut))

    def read_back(self) -> np.ndarray:
        """The window's framebuffer as ``(Hp, Wp, 3)`` uint8 (``glReadPixels``): the current frame
        is copied into the back buffer again and read, i.e. exactly what the swap presents."""
        gl = self._gl
        self._ready()
        hp, wp = self.shape
        self._blit()
        gl.glFinish()
        gl.glBindFramebuffer(gl.GL_READ_FRAMEBUFFER, 0)
        gl.glReadBuffer(gl.GL_BACK)
        gl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        out = np.empty((hp, wp, 3), np.uint8)
        gl.glReadPixels(0, 0, wp, hp, gl.GL_RGB, gl.GL_UNSIGNED_BYTE, out.ctypes.data_as(ctypes.c_void_p))
        return out[::-1].copy()

    def info(self) -> dict[str, Any]:
        """What sessions record about the projector."""
        gl = self._gl
        out: dict[str, Any] = {
            "backend": self.backend,
            "monitor": dataclasses.asdict(self.monitor),
            "flips": self.flips,
        }
        try:
            out["gl_renderer"] = gl.gl_info.get_renderer()
            out["gl_version"] = ".".join(map(str, gl.gl_info.get_version()))
        except Exception:
            pass
        return out

    def close(self) -> None:
        win, self._window = self._window, None
        if win is None:
            return
        try:
            win.switch_to()
            gl = self._gl
            if getattr(self, "_fbo", None) is not None:
                gl.glDeleteFramebuffers(1, ctypes.byref(self._fbo))
            if getattr(self, "_tex", None) is not None:
                gl.glDeleteTextures(1, ctypes.byref(self._tex))
        except Exception:
            pass
        finally:
            win.close()

    def __enter__(self) -> "PygletProjector":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
