"""The README's results table from one evaluation (``runs/demo/report/report.json`` by default).

Relit PSNR against the noiseless image per validation and test view and test pattern: the refined
U-Net beside the capture-noise floor, the oracle ceiling, the true footprints through the decoded
geometry, the span baseline (the captures the refinement reads, no footprints) and the baselines
that read the dot frames (the consistent targets, light transport); then the refined U-Net's margin
over each of them, per view (min / max over its patterns).

    python experiments/results_table.py [runs/demo/report/report.json]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

COLUMNS = (
    "noise_floor",
    "oracle",
    "truth_decoded_geometry",
    "unet_refined",
    "unet",
    "span",
    "consistent",
    "light_transport",
    "energy_delta",
)
ROLES = (("validation", "validation"), ("heldout_view", "test"), ("heldout_object", "test (unseen object)"))


def psnr(info: dict, method: str, pattern: str) -> float | None:
    m = info.get(method, {}).get(pattern)
    return None if m is None else m.get("noiseless", {}).get("psnr")


def table(result: dict) -> str:
    views = [
        (v, label) for role, label in ROLES for v, r in result["roles"].items() if r == role and v in result["relit"]
    ]
    lines = [
        "| view | role | pattern | " + " | ".join(COLUMNS) + " |",
        "|---|---|---|" + "---|" * len(COLUMNS),
    ]
    margins = []
    for v, label in views:
        info = result["relit"][v]
        for p in info.get("unet_refined", {}):
            cells = [psnr(info, c, p) for c in COLUMNS]
            lines.append(
                f"| {v} | {label} | {p} | " + " | ".join("-" if x is None else f"{x:.1f}" for x in cells) + " |"
            )
        gaps = {}
        for ref in ("noise_floor", "oracle", "truth_decoded_geometry", "span", "consistent", "light_transport"):
            d = [psnr(info, "unet_refined", p) - psnr(info, ref, p) for p in info["unet_refined"] if psnr(info, ref, p)]
            if d:
                gaps[ref] = f"{min(d):+.1f} to {max(d):+.1f}"
        margins.append(f"| {v} | {label} | " + " | ".join(gaps.get(r, "-") for r in gaps) + " |")
    head = "| view | role | " + " | ".join(f"- {r}" for r in gaps) + " |"
    lines += ["", "Refined U-Net minus each reference, dB (min to max over the view's test patterns):", "", head]
    lines += ["|---|---|" + "---|" * len(gaps)] + margins
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    path = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo/report/report.json")
    print(table(json.loads(path.read_text())))
