"""`weakrect stats`: rotational versus translational flow, before and after rectification.

``measure`` defines the flows and measures each pair of a source (raw sequences with ground truth,
a dataset with ground truth, or matches); ``summary`` and ``figure`` turn the pairs into
``stats.json`` figures and ``stats.png``. Every flow is in source pixels (``measure.FLOW_UNIT``), so a
run compared with another (``--compare``) is on the same scale whatever images each measured.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..io import atomic
from .figure import LABELS, plot
from .measure import FLOW_UNIT, SOURCES, compute_stats

__all__ = ["FLOW_UNIT", "LABELS", "SOURCES", "compute_stats", "plot", "run_stats"]


def _flow_unit(stats: dict[str, Any]) -> str | None:
    """The flow unit of a stats.json; files written before it was recorded measured raw sources in
    source pixels and datasets in stored-image pixels."""
    if "flow_unit" in stats:
        return stats["flow_unit"]
    return FLOW_UNIT if stats.get("input") == "raw" else "stored_px"


def run_stats(source_path, out_dir, compare_path=None, label: str | None = None, **kwargs) -> dict[str, Any]:
    """Compute, then write ``stats.json`` and ``stats.png`` in ``out_dir``; returns the stats."""
    compare = None
    if compare_path:
        try:
            compare = json.loads(Path(compare_path).read_text())
            compare["histogram"]["bin_edges_px"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"--compare {compare_path}: not a weakrect stats.json ({exc})") from exc
        if _flow_unit(compare) != FLOW_UNIT:
            raise InputError(
                f"--compare {compare_path}: its flows are in {_flow_unit(compare)}, not {FLOW_UNIT} (written by an "
                f"older weakrect); run `weakrect stats` on its source again to compare like with like"
            )
    stats = compute_stats(source_path, **kwargs)
    if label:
        stats["label"] = label
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_json(out / "stats.json", stats)
    plot(stats, out / "stats.png", compare)
    return stats | {"_compare": compare}
