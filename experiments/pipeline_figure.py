"""The README's pipeline picture from a demo folder: PSP frame -> correspondence -> dot frame ->
footprints -> relit vs captured.

    python experiments/pipeline_figure.py runs/demo [docs/pipeline.png]
"""

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from sssjax.io import images
from sssjax.io.session import Session


def main(demo: str, out: str = "docs/pipeline.png") -> None:
    demo = Path(demo)
    s = Session(demo / "sessions" / "soap-back")
    psp = s.read(s.select("psp")[0])
    dots = s.read(s.select("dots")[len(s.select("dots")) // 2])
    corr = images.read_image(demo / "decoded" / "soap-back" / "correspondence.png")
    gallery = images.read_image(next((demo / "report" / "figures").glob("footprints_soap_back_*.png")))
    relit = images.read_image(next((demo / "report" / "figures").glob("relit_soap_back_red_white.png")))
    panels = [
        (images.to_uint8_preview(psp), "PSP frame (p = 4 px)"),
        (corr, "decoded correspondence"),
        (images.to_uint8_preview(dots, gamma=3.0), "dot-grid frame"),
        (gallery, "footprints: target / U-Net / baselines"),
        (relit, "captured / relit / error"),
    ]
    widths = [1, 1, 1, 2.2, 2.6]
    fig, ax = plt.subplots(1, len(panels), figsize=(17, 3.3), gridspec_kw={"width_ratios": widths})
    for a, (img, title) in zip(ax, panels):
        a.imshow(img)
        a.set_title(title, fontsize=9)
        a.axis("off")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
