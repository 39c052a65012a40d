"""Build, cache and register the native CPU kernels (``cpu_kernels.cc``) as XLA FFI targets.

The C++ source ships with the package and is compiled by ``python -m sssjax.kernels`` (which
``make install`` runs), never while a model is built or traced, with the system C++
compiler (``$CXX``, else ``c++``/``g++``/``clang++``) against the XLA FFI headers that jaxlib
ships (``jax.ffi.include_dir()``), with ``-O3 -march=native``. The shared library is cached in
``$SSSJAX_KERNEL_CACHE`` (default ``~/.cache/sssjax/kernels``) under a name that hashes the
source, the compiler and its flags, the jaxlib version and this CPU's feature flags, so a cache
shared between machines never hands one CPU another's instructions. A build is written to a temporary file and renamed
into place, so concurrent first uses and interrupted builds cannot leave a broken library.

``SSSJAX_NATIVE_KERNELS=0`` turns the kernels off (the models then use XLA's convolutions);
unbuilt (or without a compiler) they are off with one warning. Nothing here downloads anything.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

SOURCE = Path(__file__).with_name("cpu_kernels.cc")
TARGETS = {
    "sssjax_conv3x3_fwd": "SssjaxConv3x3Fwd",
    "sssjax_conv3x3_wgrad": "SssjaxConv3x3Wgrad",
    "sssjax_conv3x3_fwd2": "SssjaxConv3x3Fwd2",
    "sssjax_conv3x3_wgrad2": "SssjaxConv3x3Wgrad2",
    "sssjax_matmul_tn": "SssjaxMatmulTn",
    "sssjax_maxpool2": "SssjaxMaxPool2",
    "sssjax_maxpool2_bwd": "SssjaxMaxPool2Bwd",
    "sssjax_scale_shift_relu": "SssjaxScaleShiftRelu",
    "sssjax_scale_shift_relu_bwd": "SssjaxScaleShiftReluBwd",
    "sssjax_upsample2": "SssjaxUpsample2",
    "sssjax_upsample2_bwd": "SssjaxUpsample2Bwd",
    "sssjax_packed_solve": "SssjaxPackedSolve",
}
CXXFLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-w")
ENV_SWITCH = "SSSJAX_NATIVE_KERNELS"
ENV_CACHE = "SSSJAX_KERNEL_CACHE"


class KernelBuildError(RuntimeError):
    """The native kernels could not be compiled or loaded."""


def enabled(environ: dict | None = None) -> bool:
    """Whether ``SSSJAX_NATIVE_KERNELS`` allows the native kernels (default: yes).

    Raises:
      ValueError: the variable is set to something other than 0/1/true/false/yes/no/on/off.
    """
    env = os.environ if environ is None else environ
    value = env.get(ENV_SWITCH, "1").strip().lower()
    if value in ("1", "true", "yes", "on", ""):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{ENV_SWITCH}={env.get(ENV_SWITCH)!r}: expected 1 or 0 (on or off)")


def find_compiler(environ: dict | None = None) -> str | None:
    """``$CXX`` if set (it must exist), else the first of ``c++``, ``g++``, ``clang++`` on PATH."""
    env = os.environ if environ is None else environ
    if env.get("CXX"):
        cxx = shutil.which(env["CXX"])
        if cxx is None:
            raise KernelBuildError(f"CXX={env['CXX']!r} is not an executable on PATH")
        return cxx
    for name in ("c++", "g++", "clang++"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cache_dir(environ: dict | None = None) -> Path:
    env = os.environ if environ is None else environ
    if env.get(ENV_CACHE):
        return Path(env[ENV_CACHE]).expanduser()
    return Path(env.get("XDG_CACHE_HOME", Path.home() / ".cache")).expanduser() / "sssjax" / "kernels"


def library_path(cxx: str, environ: dict | None = None) -> Path:
    """Where the library for this source, compiler, jaxlib and CPU lives in the cache."""
    import jaxlib

    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout.splitlines()[:1]
    key = hashlib.sha256()
    for part in (
        SOURCE.read_bytes(),
        " ".join(CXXFLAGS).encode(),
        cxx.encode(),
        str(version).encode(),
        jaxlib.__version__.encode(),
        platform.machine().encode(),
        _cpu_flags().encode(),
    ):
        key.update(part)
        key.update(b"\0")
    return cache_dir(environ) / f"cpu_kernels-{key.hexdigest()[:16]}.so"


def build(environ: dict | None = None, *, force: bool = False) -> Path:
    """Compile the kernels into the cache (if not already there) and return the library path.

    Raises:
      KernelBuildError: no compiler, or the compile failed (the compiler's message included).
    """
    import jax

    cxx = find_compiler(environ)
    if cxx is None:
        raise KernelBuildError("no C++ compiler found (set CXX, or install g++ or clang++)")
    out = library_path(cxx, environ)
    if out.exists() and not force:
        return out
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise KernelBuildError(f"cannot create the kernel cache {out.parent}: {e}") from e
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [cxx, *CXXFLAGS, "-I", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise KernelBuildError(f"compiling {SOURCE.name} failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}")
    os.replace(tmp, out)
    return out


@functools.lru_cache(maxsize=None)
def load() -> bool:
    """Load and register the already-built FFI targets; ``True`` if the native kernels are usable.

    Never compiles: ``make install`` / ``python -m sssjax.kernels`` (:func:`build`) does that.
    ``False`` (with one warning saying why) when they are switched off, not built for this
    source, compiler, jaxlib and CPU, or fail to load; the models then use XLA's convolutions.
    """
    if not enabled():
        return False
    import jax

    cxx = find_compiler()
    path = library_path(cxx) if cxx is not None else None
    if path is None or not path.exists():
        warnings.warn(
            "sssjax native CPU kernels are not built for this jaxlib and CPU (python -m sssjax.kernels "
            "builds them); using XLA's convolutions and solves",
            stacklevel=2,
        )
        return False
    try:
        lib = ctypes.cdll.LoadLibrary(str(path))
    except OSError as e:
        warnings.warn(f"sssjax native CPU kernels unavailable, using XLA's convolutions and solves: {e}", stacklevel=2)
        return False
    for target, symbol in TARGETS.items():
        jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return True
