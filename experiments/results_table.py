"""The README's results table from one evaluation (``runs/demo/report/report.json`` by default).

Relit PSNR against the noiseless image per validation and test view and test pattern: the refined
U-Net beside the capture-noise floor, the oracle ceiling, the true footprints through the decoded
geometry, the span baseline (the captures the refinement reads, no footprints) and the baselines
that read the dot frames (the consistent targets, light transport); then the refined U-Net's margin
over each of them, per view (min / max over its patterns).

    python experiments/results_table.py [REPORT]              # docs/results.md's full table
    python experiments/results_table.py --headline [REPORT]   # the README's: one row per view

REPORT defaults to the demo's (``runs/demo/report/report.json`` under the repository root).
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


HEADLINE = ("noise_floor", "unet_refined", "oracle", "span", "light_transport")


def headline(result: dict) -> str:
    """One row per validation / test view: each method's relit PSNR, mean over the view's patterns."""
    lines = [
        "| view | role | " + " | ".join(HEADLINE) + " |",
        "|---|---|" + "---|" * len(HEADLINE),
    ]
    for role, label in ROLES:
        for v, r in result["roles"].items():
            if r != role or v not in result["relit"]:
                continue
            info = result["relit"][v]
            cells = []
            for c in HEADLINE:
                vals = [psnr(info, c, p) for p in info.get("unet_refined", {})]
                cells.append("-" if not vals or None in vals else f"{sum(vals) / len(vals):.1f}")
            lines.append(f"| {v} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--headline"]
    default = Path(__file__).resolve().parents[1] / "runs" / "demo" / "report" / "report.json"
    path = Path(args[0]) if args else default
    result = json.loads(path.read_text())
    print(headline(result) if "--headline" in sys.argv[1:] else table(result))
