"""Sequence stage of ``--rotations graph``: every pair's two-view result is cached, then each
sequence's pair graph is averaged into one orientation per key frame, and each pair is rectified
with the rotation between its frames' orientations.

Each key frame is paired with its next k, so its orientation is measured many times over; the
robust average (GLOMAP's, through the COLMAP adapter) of the poses the pairwise filter trusts
refines every rotation, and gives a rotation to the pairs between those frames whose own two-view
pose was planar-ambiguous or failed.

Phases of a graph run: features (as pairwise); two-view poses of every unit, cached per unit under
``OUTPUT/.work/poses/<sequence>/`` (small: the matches and the pose, no images); averaging per
sequence in the main process; warps and shards per unit, which read the cached matches back.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..io.atomic import atomic_path
from . import colmap_adapter, filters
from .config import PreprocessConfig
from .pair import TwoView

# pairs whose two-view pose is usable at all (the others have no pose or too little support)
EXCLUDED = {
    filters.CORRUPT_FRAME,
    filters.TOO_FEW_MATCHES,
    filters.ESTIMATION_FAILED,
    filters.TOO_FEW_INLIERS,
    filters.LOW_INLIER_RATIO,
}
# the pairs the pairwise filter keeps (low parallax too: a small baseline blurs t, not R); those
# among them whose planar rivals all lie within pose.graph_anchor_deg of their pose anchor the
# orientations. Every other usable pair offers its pose and its rivals, and the graph picks one.
# A planar pair's rival is not noise that an average outvotes: seen from a plane, a small sideways
# translation t looks like a rotation by about n x t / d, so along a stretch of wall-only views the
# rivals of neighbouring pairs compose around every cycle as the true rotations do. Measured on the
# bare-wall walks of `make rotations`: letting every pose vote left 1.24 deg mean residual on seed
# 2's 300 frames; the pairwise filter's own kept poses there are at times the wrong one of the two
# (errors up to 1 deg, each equal to its ambiguity).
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
        "rivals": _pad_rivals(views),
        "t": np.array([np.full(3, np.nan) if v.t is None else v.t for v in views], dtype=np.float64).reshape(n, 3),
        "offsets": offsets,
        "points": points,
        "corrupt": np.array(sorted(corrupt), dtype=str),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, unique=True, durable=False) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


_SUMMARY = ("pairs", "reason", "num_matches", "num_inliers", "ambiguity_deg", "R", "rivals")
MAX_RIVALS = 4  # a homography has at most four decompositions


def _pad_rivals(views: list[TwoView]) -> np.ndarray:
    """Each view's planar rival rotations, (n, MAX_RIVALS, 3, 3), NaN where a view has fewer."""
    out = np.full((len(views), MAX_RIVALS, 3, 3), np.nan)
    for n, v in enumerate(views):
        m = min(len(v.rivals), MAX_RIVALS)
        out[n, :m] = v.rivals[:m]
    return out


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
            rivals=data["rivals"][n][np.all(np.isfinite(data["rivals"][n].reshape(MAX_RIVALS, 9)), axis=1)],
        )
    return views, [str(x) for x in data["corrupt"]]


def _components(num_keys: int, edges: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the graph of ``edges`` (E, 2) over ``num_keys`` frames: their count and
    each frame's label (a frame without an edge is a component of its own), labels numbered in order
    of each component's first frame.

    A union-find in plain Python (under 0.1 s for 100,000 edges): scipy's sparse graphs cost every
    worker process 0.3 s of imports, and workers import this module for its cache format."""
    parent = list(range(num_keys))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in np.asarray(edges, dtype=np.int64).reshape(-1, 2).tolist():
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    labels = np.empty(num_keys, dtype=np.int32)
    index: dict[int, int] = {}
    for i in range(num_keys):
        labels[i] = index.setdefault(root(i), len(index))
    return len(index), labels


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


def _angles_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Angle (deg) of ``A @ B^T`` for stacks of rotations (NaN where either is NaN)."""
    cos = (np.einsum("...ij,...ij->...", A, B) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _predicted(orientations: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The rotation ``R_j R_i^T`` the orientations give each edge (i, j) (NaN where unplaced)."""
    return np.einsum("nij,nkj->nik", orientations[edges[:, 1]], orientations[edges[:, 0]])


def _candidates(summaries: list[dict[str, np.ndarray]]) -> np.ndarray:
    """(E, 1 + MAX_RIVALS, 3, 3): each pair's pose, then its planar rivals (NaN padded)."""
    R = np.concatenate([s["R"] for s in summaries])
    rivals = np.concatenate([s["rivals"] for s in summaries])
    return np.concatenate([R[:, None], rivals], axis=1)


def _pick(orientations: np.ndarray, edges: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each edge's candidate nearest to the rotation the orientations give it: (E,) index, (E,)
    angle in deg (NaN where a frame is unplaced)."""
    gaps = _angles_deg(candidates, _predicted(orientations, edges)[:, None])
    gaps = np.where(np.isnan(gaps), np.inf, gaps)
    best = np.argmin(gaps, axis=1)
    gap = gaps[np.arange(len(edges)), best]
    return best, np.where(np.isfinite(gap), gap, np.nan)


def _merge_by_consensus(
    orientations: np.ndarray, component: np.ndarray, edges: np.ndarray, candidates: np.ndarray, tolerance_deg: float
) -> bool:
    """Join two components (an unplaced frame is one of its own, at the identity) where the edges
    between them agree on how their gauges relate. Each edge (i, j) between components A and B, with
    each of its candidates C, says ``G = R_j^T C R_i`` carries B's orientations into A's gauge
    (``R_j <- R_j G``). The gauge that most of the edges share (within ``tolerance_deg``), at least
    two and half of them, joins B to A. True rotations agree on it; planar rivals, which depend on
    where each pair's frames stand, do not. Returns whether two were joined (in place)."""
    a, b = component[edges[:, 0]], component[edges[:, 1]]
    cross = a != b
    if not cross.any():
        return False
    e, C, a, b = edges[cross], candidates[cross], a[cross], b[cross]
    # orient every cross edge from the smaller label to the larger: G maps hi's gauge into lo's
    flip = a > b
    lo, hi = np.where(flip, b, a), np.where(flip, a, b)
    C = np.where(flip[:, None, None, None], np.transpose(C, (0, 1, 3, 2)), C)
    i = np.where(flip, e[:, 1], e[:, 0])  # frame in lo
    j = np.where(flip, e[:, 0], e[:, 1])  # frame in hi
    gauges = np.einsum("nkj,nckl,nlm->ncjm", orientations[j], C, orientations[i])  # R_j^T C R_i
    best = None
    for x, y in {(int(p), int(q)) for p, q in zip(lo, hi)}:
        rows = np.flatnonzero((lo == x) & (hi == y))
        if len(rows) < 2:
            continue
        G = gauges[rows]
        flat = G.reshape(-1, 3, 3)
        flat = flat[np.all(np.isfinite(flat.reshape(len(flat), 9)), axis=1)]
        near = _angles_deg(flat[:, None, None], G[None]) <= tolerance_deg  # (hypotheses, edges, candidates)
        support = near.any(axis=2).sum(axis=1)
        k = int(np.argmax(support))
        if support[k] >= 2 and 2 * support[k] >= len(rows) and (best is None or support[k] > best[0]):
            best = (int(support[k]), x, y, flat[k])
    if best is None:
        return False
    _, x, y, G = best
    members = component == y
    orientations[members] = orientations[members] @ G
    component[members] = x
    return True


def average_sequence(num_keys: int, summaries: list[dict[str, np.ndarray]], config: PreprocessConfig) -> dict[str, Any]:
    """Robust rotation averaging of one sequence's pair graph, planar ambiguities settled by the graph.

    1. Anchors: the pairs the pairwise filter trusts (``TRUSTED``) whose planar rivals all lie within
       ``pose.graph_anchor_deg`` of their pose. They are averaged in two passes: a frame is placed
       only when most of its anchor edges agree with the first average (within
       ``CONSISTENT_SIGMAS`` robust sigmas), and the second averages the agreeing edges between
       placed frames.
    2. Every other usable pair offers its pose and its planar rivals. Components, and the frames the
       anchors left unplaced, are joined where the candidates of the edges between them agree on
       how their gauges relate (``_merge_by_consensus``), repeatedly.
    3. Each usable edge between placed frames of one component takes the candidate nearest to
       the rotation the orientations give it; all of them are averaged again in two passes as in 1.

    Each connected component has its own gauge. Every pair whose two frames are placed in one
    component then takes its rotation from the orientations (``pair_rotation``).

    Returns ``orientations`` (num_keys, 3, 3) world-to-camera rotations (NaN: unplaced),
    ``component`` (num_keys,) (-1: unplaced), and counts for the manifest (``stats``: usable edges,
    anchor edges, rivals chosen over the pose, agreeing edges, frames placed, components).
    """
    orientations = np.full((num_keys, 3, 3), np.nan)
    component = np.full(num_keys, -1)
    stats = {"edges": 0, "anchor_edges": 0, "rivals_chosen": 0, "agreeing_edges": 0, "frames": 0, "components": 0}
    result = {"orientations": orientations, "component": component, "stats": stats}
    if not summaries:
        return result
    reasons = np.concatenate([s["reason"] for s in summaries])
    usable = np.array([r not in EXCLUDED for r in reasons], dtype=bool)
    ambiguity = np.concatenate([s["ambiguity_deg"] for s in summaries])
    anchor = usable & np.array([r in TRUSTED for r in reasons]) & (ambiguity <= config.pose.graph_anchor_deg)
    edges = np.concatenate([s["pairs"] for s in summaries])[usable]
    candidates = _candidates(summaries)[usable]
    anchor = anchor[usable]
    stats.update(edges=int(usable.sum()), anchor_edges=int(anchor.sum()))
    if not anchor.any():
        return result
    orientations, component, kept = _two_passes(num_keys, edges[anchor], candidates[anchor, 0], config)
    if not anchor.all():  # ambiguous edges to settle (otherwise the anchors' average is the answer)
        # every unplaced frame a component of its own, at the identity, until consensus joins it
        unplaced = np.flatnonzero(component < 0)
        orientations[unplaced] = np.eye(3)
        component[unplaced] = num_keys + np.arange(len(unplaced))
        while _merge_by_consensus(orientations, component, edges, candidates, config.pose.graph_sigma_deg):
            pass
        alone = np.bincount(component, minlength=2 * num_keys + 1)[component] < 2
        component[alone] = -1
        orientations[alone] = np.nan
        inside = (component[edges[:, 0]] >= 0) & (component[edges[:, 0]] == component[edges[:, 1]])
        choice, gap = _pick(orientations, edges[inside], candidates[inside])
        close = gap <= CONSISTENT_SIGMAS * config.pose.graph_sigma_deg
        chosen = candidates[inside][np.arange(int(inside.sum())), choice]
        orientations, component, kept = _two_passes(num_keys, edges[inside][close], chosen[close], config)
        stats["rivals_chosen"] = int(((choice > 0) & close).sum())
    placed = component >= 0
    stats.update(
        agreeing_edges=int(kept.sum()),
        frames=int(placed.sum()),
        components=len(set(component[placed].tolist())),
    )
    return {"orientations": orientations, "component": component, "stats": stats}


def _two_passes(num_keys: int, edges: np.ndarray, R: np.ndarray, config: PreprocessConfig):
    """Average ``edges`` twice: the second time over the edges that agree with the first average
    between frames most of whose edges agree. Returns orientations, components and the (E,) mask of
    the agreeing edges."""
    first, _ = _solve(num_keys, edges, R, config)
    agree = _angles_deg(R, _predicted(first, edges)) <= CONSISTENT_SIGMAS * config.pose.graph_sigma_deg
    degree = np.bincount(edges.ravel(), minlength=num_keys)
    agreeing = np.bincount(edges[agree].ravel(), minlength=num_keys)
    reliable = (agreeing > 0) & (2 * agreeing >= degree)
    keep = agree & reliable[edges[:, 0]] & reliable[edges[:, 1]]
    orientations, component = _solve(num_keys, edges[keep], R[keep], config)
    return orientations, component, keep


def pair_rotation(averaged: dict[str, Any], i: int, j: int) -> np.ndarray | None:
    """The rotation ``R_ij`` (``X_j = R_ij @ X_i + t``) the averaged orientations give a pair, or None
    when a frame is unplaced or the two lie in different components."""
    c = averaged["component"]
    if c[i] < 0 or c[i] != c[j]:
        return None
    Ri, Rj = averaged["orientations"][i], averaged["orientations"][j]
    return Rj @ Ri.T
