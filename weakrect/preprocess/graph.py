"""Sequence stage of ``--rotations graph``: every pair's two-view result is cached, then each
sequence's pair graph is averaged into one orientation per key frame, and each pair is rectified
with the rotation between its frames' orientations.

Each key frame is paired with its next k, so its orientation is measured many times over; the
robust average (GLOMAP's, through the COLMAP adapter) outvotes the two-view rotations that a planar
view leaves ambiguous, and places frames whose own pair failed.

Phases of a graph run: features (as pairwise); two-view poses of every unit, cached per unit under
``OUTPUT/.work/poses/<sequence>/`` (small: the matches and the pose, no images); averaging per
sequence in the main process; warps and shards per unit, which read the cached matches back.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..io.atomic import atomic_path
from . import colmap_adapter, filters
from .config import PreprocessConfig
from .pair import TwoView

# pairs whose two-view pose enters the averaging: every pose with enough inliers. Planar-ambiguous
# ones included: their rivals differ from pair to pair while the true rotations agree, so the
# robust average outvotes the rivals. Every edge weighs the same: weighting by inliers or down by
# the ambiguity (which grows with the baseline, so it favours the short, least certain edges)
# measured worse on rendered planar rooms (median 0.02 deg uniform; 0.02 and 3.1 deg weighted).
EXCLUDED = {
    filters.CORRUPT_FRAME,
    filters.TOO_FEW_MATCHES,
    filters.ESTIMATION_FAILED,
    filters.TOO_FEW_INLIERS,
    filters.LOW_INLIER_RATIO,
}
# the pairs the pairwise filter keeps (low parallax too: a small baseline blurs t, not R)
TRUSTED = {"", filters.LOW_PARALLAX}
# an edge agrees with the average when its residual is within this many sigmas of the robust weights
CONSISTENT_SIGMAS = 3.0


def pose_cache_path(cache: str | os.PathLike, unit: int) -> Path:
    """Where the two-view results of unit ``unit`` of a sequence are cached."""
    return Path(cache) / f"{unit:06d}.npz"


def save_views(
    path: str | os.PathLike,
    pairs: list[tuple[int, int]],
    views: list[TwoView],
    fingerprint: str,
    corrupt: list[str] | tuple[str, ...] = (),
) -> None:
    """Cache a unit's two-view results and the names of its unreadable frames (atomically: a partial
    file is never read back)."""
    n = len(views)
    offsets = np.zeros(n + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(v.points0) for v in views])
    points = np.zeros((int(offsets[-1]), 4))
    for v, a, b in zip(views, offsets[:-1], offsets[1:]):
        if b > a:
            points[a:b] = np.column_stack([v.points0, v.points1])
    nan = np.full((3, 3), np.nan)
    arrays = {
        "fingerprint": np.array(fingerprint),
        "pairs": np.asarray(pairs, dtype=np.int64).reshape(n, 2),
        "reason": np.array([v.reason or "" for v in views], dtype="U32"),
        "num_matches": np.array([v.num_matches for v in views], dtype=np.int64),
        "num_inliers": np.array([v.num_inliers for v in views], dtype=np.int64),
        "ambiguity_deg": np.array([v.ambiguity_deg for v in views], dtype=np.float64),
        "parallax_px": np.array([v.parallax_px for v in views], dtype=np.float64),
        "R": np.array([nan if v.R is None else v.R for v in views], dtype=np.float64).reshape(n, 3, 3),
        "t": np.array([np.full(3, np.nan) if v.t is None else v.t for v in views], dtype=np.float64).reshape(n, 3),
        "offsets": offsets,
        "points": points,
        "corrupt": np.array(sorted(corrupt), dtype=str),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, unique=True, durable=False) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


_SUMMARY = ("pairs", "reason", "num_matches", "num_inliers", "ambiguity_deg", "R")


def load_summary(path: str | os.PathLike, fingerprint: str) -> dict[str, np.ndarray] | None:
    """A cached unit's per-pair results without the matches, or None (absent, stale or damaged)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            if str(z["fingerprint"]) != fingerprint:
                return None
            return {key: z[key] for key in _SUMMARY}
    except (OSError, ValueError, KeyError, EOFError):
        return None


def load_views(path: str | os.PathLike) -> tuple[dict[tuple[int, int], TwoView], list[str]]:
    """A cached unit's two-view results, matches included, keyed by key-frame pair, and the names of
    its unreadable frames."""
    with np.load(path) as z:
        data = {key: z[key] for key in z.files}
    views = {}
    for n, (i, j) in enumerate(data["pairs"]):
        a, b = data["offsets"][n], data["offsets"][n + 1]
        R = data["R"][n]
        has_pose = bool(np.all(np.isfinite(R)))
        views[(int(i), int(j))] = TwoView(
            num_matches=int(data["num_matches"][n]),
            points0=data["points"][a:b, :2],
            points1=data["points"][a:b, 2:],
            R=R if has_pose else None,
            t=data["t"][n] if has_pose else None,
            num_inliers=int(data["num_inliers"][n]),
            ambiguity_deg=float(data["ambiguity_deg"][n]),
            parallax_px=float(data["parallax_px"][n]),
            reason=str(data["reason"][n]) or None,
        )
    return views, [str(x) for x in data["corrupt"]]


def _components(num_keys: int, edges: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the graph of ``edges`` (E, 2) over ``num_keys`` frames: their count and
    each frame's label (a frame without an edge is a component of its own)."""
    adjacency = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(num_keys, num_keys))
    return connected_components(adjacency, directed=False)


def _solve(num_keys: int, edges: np.ndarray, R: np.ndarray, config: PreprocessConfig):
    """Average each connected component of (edges); orientations (NaN: unplaced) and component labels."""
    orientations = np.full((num_keys, 3, 3), np.nan)
    component = np.full(num_keys, -1)
    if not len(edges):
        return orientations, component
    count, labels = _components(num_keys, edges)
    for c in range(count):
        frames = np.flatnonzero(labels == c)
        if len(frames) < 2:
            continue
        local = np.full(num_keys, -1)
        local[frames] = np.arange(len(frames))
        inside = labels[edges[:, 0]] == c
        solved = colmap_adapter.average_rotations(
            len(frames),
            local[edges[inside]],
            R[inside],
            sigma_deg=config.pose.graph_sigma_deg,
            seed=config.pose.seed,
        )
        orientations[frames] = solved
        placed = np.all(np.isfinite(solved.reshape(len(frames), -1)), axis=1)
        component[frames[placed]] = c
    return orientations, component


def _residuals_deg(orientations: np.ndarray, edges: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angle (deg) between each edge's rotation and the one the orientations give (NaN: unplaced)."""
    Ri, Rj = orientations[edges[:, 0]], orientations[edges[:, 1]]
    D = np.einsum("nij,nkj,nkl->nil", Rj, Ri, np.transpose(R, (0, 2, 1)))  # Rj Ri^T R^T
    cos = np.clip((np.trace(D, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def average_sequence(num_keys: int, summaries: list[dict[str, np.ndarray]], config: PreprocessConfig) -> dict[str, Any]:
    """Robust rotation averaging of one sequence's pair graph, in two passes.

    Pass one averages every usable pose (see ``EXCLUDED``). A frame is
    placed only when most of its edges agree with that average (within ``CONSISTENT_SIGMAS`` robust
    sigmas): a frame seen only through contradicting poses has no trustworthy orientation. Pass two
    averages again over the agreeing edges between placed frames, so a contradicting pose no longer
    pulls its neighbours. Each connected component has its own gauge.

    Returns ``orientations`` (num_keys, 3, 3) world-to-camera rotations (NaN: unplaced),
    ``component`` (num_keys,) (-1: unplaced), ``trusted_pairs``: the pairs the pairwise filter
    keeps, ``trusted_component`` (num_keys,): the components of the agreeing edges among them (-1:
    none). A pair the pairwise filter rejects is
    rectified from the graph only when trusted pairs join its frames: otherwise its rotation rests
    on ambiguous poses alone, which a long planar stretch can bias consistently. Plus counts for
    the manifest.
    """
    cat = (lambda key: np.concatenate([s[key] for s in summaries])) if summaries else None
    orientations = np.full((num_keys, 3, 3), np.nan)
    component = np.full(num_keys, -1)
    stats = {"edges": 0, "agreeing_edges": 0, "frames": 0, "components": 0}
    empty = {
        "orientations": orientations,
        "component": component,
        "trusted_component": component,
        "trusted_pairs": set(),
        "stats": stats,
    }
    if not summaries:
        return empty
    reasons = cat("reason")
    usable = np.array([r not in EXCLUDED for r in reasons], dtype=bool)
    stats["edges"] = int(usable.sum())
    if not usable.any():
        return empty
    edges, R = cat("pairs")[usable], cat("R")[usable]
    first, _ = _solve(num_keys, edges, R, config)
    agree = _residuals_deg(first, edges, R) <= CONSISTENT_SIGMAS * config.pose.graph_sigma_deg
    degree = np.bincount(edges.ravel(), minlength=num_keys)
    agreeing = np.bincount(edges[agree].ravel(), minlength=num_keys)
    reliable = (agreeing > 0) & (2 * agreeing >= degree)
    keep = agree & reliable[edges[:, 0]] & reliable[edges[:, 1]]
    orientations, component = _solve(num_keys, edges[keep], R[keep], config)
    is_trusted = np.array([r in TRUSTED for r in reasons[usable]], dtype=bool)
    trusted_component = np.full(num_keys, -1)
    if (keep & is_trusted).any():
        t_edges = edges[keep & is_trusted]
        labels = _components(num_keys, t_edges)[1]
        touched = np.bincount(t_edges.ravel(), minlength=num_keys) > 0
        trusted_component[touched] = labels[touched]
    placed = component >= 0
    stats.update(
        agreeing_edges=int(keep.sum()),
        frames=int(placed.sum()),
        components=len(set(component[placed].tolist())),
    )
    return {
        "orientations": orientations,
        "component": component,
        "trusted_component": trusted_component,
        "trusted_pairs": {(int(i), int(j)) for i, j in edges[is_trusted]},
        "stats": stats,
    }


def pair_rotation(averaged: dict[str, Any], i: int, j: int) -> np.ndarray | None:
    """The rotation ``R_ij`` (``X_j = R_ij @ X_i + t``) the averaged orientations give a pair, or None
    when a frame is unplaced, the two lie in different components, or (a pair the pairwise filter
    rejects) no chain of trusted pairs joins them."""
    c, tc = averaged["component"], averaged["trusted_component"]
    trusted = (i, j) in averaged["trusted_pairs"]
    if c[i] < 0 or c[i] != c[j] or (not trusted and (tc[i] < 0 or tc[i] != tc[j])):
        return None
    Ri, Rj = averaged["orientations"][i], averaged["orientations"][j]
    return Rj @ Ri.T
