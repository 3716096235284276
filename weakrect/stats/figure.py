"""The paper's Fig. 3: rotational and translational flow distributions overlaid, as a PNG."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..io import atomic

LABELS = {"raw_gt": "Original", "dataset_gt": "Rectified", "matches": "Matches"}
FIGSIZE, DPI = (8.0, 5.0), 100  # an 800 x 500 PNG


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "n/a" if v is None else format(v, spec)


def _title_part(s: dict[str, Any]) -> str:
    t = "" if s.get("translation_m_mean") is None else f", T={_fmt(s['translation_m_mean'], '.3f')} m"
    return f"{s.get('label') or LABELS.get(s['source'], s['source'])}: R={_fmt(s['rotation_deg_mean'])}\u00b0{t}"


def plot(stats: dict[str, Any], path: str | os.PathLike, compare: dict[str, Any] | None = None) -> Path:
    """Fig. 3 style: the two flow-magnitude distributions overlaid; mean R and T in the title."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    runs = [(stats, "-")] + ([(compare, "--")] if compare else [])
    for s, style in runs:
        h = s["histogram"]
        edges = np.asarray(h["bin_edges_px"], np.float64)
        label = s.get("label") or LABELS.get(s["source"], s["source"])
        for key, colour, what in (("rot_flow", "tab:red", "rotational"), ("trans_flow", "tab:blue", "translational")):
            counts = np.asarray(h[key], np.float64)
            mean = s["rot_flow_px_mean"] if key == "rot_flow" else s["trans_flow_px_mean"]
            ax.stairs(
                counts,
                edges,
                fill=style == "-",
                alpha=0.35 if style == "-" else 1.0,
                color=colour,
                linestyle=style,
                linewidth=1.5,
                label=f"{label} {what} (mean {_fmt(mean, '.1f')} source px)",
            )
    ax.set_xlabel("mean flow magnitude per pair (source-frame px)")
    ax.set_ylabel("pairs")
    ax.set_title("   |   ".join(_title_part(s) for s, _ in runs), fontsize=10)
    ax.legend(fontsize=8)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.92, bottom=0.11)
    path = Path(path)
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=DPI, format="png")
    plt.close(fig)
    return path
