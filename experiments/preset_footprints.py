"""Figure: ground-truth footprints of every virtual-rig preset at a few pixels, beside the view.

    python experiments/preset_footprints.py [size=smoke|default]   # -> runs/presets/footprints.png

Rows: presets; first column the albedo of the view with the sampled pixels marked, then each
pixel's (K, K, 3) footprint (gamma-stretched, common scale per row) and its red-minus-blue
spread, which shows the colour dependence of the scattering.
"""

import sys
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from hw.simulate import sim_config
from sssjax import sim
from sssjax.config import parse_arg
from sssjax.io.images import to_uint8_preview


def main(argv):
    a = parse_arg(",".join(argv))
    cfg, _ = sim_config(a.get("size", "smoke"), cfa=None)
    names = sorted(sim.PRESETS)
    n_px = 4
    fig, ax = plt.subplots(len(names), n_px + 1, figsize=(2.0 * (n_px + 1), 2.0 * len(names)))
    for i, name in enumerate(names):
        scene = sim.build_scene(jax.random.key(0), name, "front", cfg)
        tiles = np.asarray(sim.footprints.to_tiles(scene.footprints))
        obj = np.argwhere(np.asarray(scene.object_mask))
        pick = obj[np.linspace(0, len(obj) - 1, n_px + 2).astype(int)[1:-1]]
        ax[i, 0].imshow(to_uint8_preview(np.asarray(scene.albedo)))
        ax[i, 0].scatter(pick[:, 1], pick[:, 0], s=12, c="cyan")
        ax[i, 0].set_ylabel(name)
        scale = max(float(np.percentile(tiles[pick[:, 0], pick[:, 1]], 99.5)), 1e-6)
        for j, (y, x) in enumerate(pick):
            f = tiles[y, x]
            ax[i, j + 1].imshow(to_uint8_preview(f, scale=scale, gamma=3.0))
            tail = 1 - f[f.shape[0] // 2 - 1 : f.shape[0] // 2 + 2, f.shape[1] // 2 - 1 : f.shape[1] // 2 + 2].sum(
                (0, 1)
            ) / f.sum((0, 1))
            ax[i, j + 1].set_title(f"({y},{x}) tail R{tail[0]:.2f} B{tail[2]:.2f}", fontsize=7)
        for a_ in ax[i]:
            a_.set_xticks([])
            a_.set_yticks([])
    fig.suptitle("virtual-rig ground-truth footprints (K x K x 3) per preset", fontsize=10)
    fig.tight_layout()
    out = Path("runs") / "presets"
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "footprints.png", dpi=90)
    print(f"wrote {out / 'footprints.png'}")


if __name__ == "__main__":
    main(sys.argv[1:])
