"""``python -m sssjax.kernels``: build the native kernels into the cache and check them against XLA."""

from __future__ import annotations

import sys


def main() -> int:
    import jax
    import numpy as np
    from jax import lax

    from sssjax.kernels import build, ops

    try:
        path = build.build()
    except build.KernelBuildError as e:
        print(f"sssjax.kernels: {e}\nXLA's convolutions and solves will be used.", file=sys.stderr)
        return 1
    if not ops.available():
        print("sssjax.kernels: built but not usable here (switched off or not the CPU backend)", file=sys.stderr)
        return 1
    rng = np.random.default_rng(0)
    x = jax.numpy.asarray(rng.standard_normal((2, 8, 8, 5), np.float32))
    w = jax.numpy.asarray(rng.standard_normal((3, 3, 5, 16), np.float32))
    ref = lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    err = float(jax.numpy.max(jax.numpy.abs(ops.conv3x3(x, w) - ref)))
    print(f"sssjax.kernels: {path} (max |native - XLA| = {err:.1e})")
    return 0 if err < 1e-4 else 1


if __name__ == "__main__":
    sys.exit(main())
