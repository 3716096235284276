"""--rotations graph: rotation averaging over the pair graph, translation with a known rotation,
the graph's verdict on a pair, and a graph run end to end (kept pairs, accuracy, resume)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from weakrect import geometry
from weakrect.dataset import reader, shards
from weakrect.io import groundtruth
from weakrect.preprocess import PreprocessConfig, colmap_adapter, filters, graph, preprocess
from weakrect.preprocess.pair import TwoView, graph_pose

K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])


def _walk(n: int, rng: np.random.Generator, step_rad: float = 0.04) -> list[np.ndarray]:
    """World-to-camera orientations of a random rotational walk."""
    out = [np.eye(3)]
    for _ in range(n - 1):
        out.append(geometry.so3_exp(rng.normal(size=3) * step_rad) @ out[-1])
    return out


def _band_edges(orientations, k, rng, noise_rad, outlier_share):
    edges, rotations = [], []
    for i in range(len(orientations)):
        for j in range(i + 1, min(i + k + 1, len(orientations))):
            noise = geometry.so3_exp(rng.normal(size=3) * noise_rad)
            if rng.random() < outlier_share:  # a planar rival or a wrong pose: several degrees off
                noise = geometry.so3_exp(rng.normal(size=3) * 0.1)
            edges.append((i, j))
            rotations.append(noise @ orientations[j] @ orientations[i].T)
    return np.array(edges), np.array(rotations)


def _pair_errors(solved, truth, edges):
    return np.array(
        [geometry.rotation_angle_deg((solved[j] @ solved[i].T) @ (truth[j] @ truth[i].T).T) for i, j in edges]
    )


def test_averaging_outvotes_outliers_and_beats_each_edge():
    rng = np.random.default_rng(3)
    truth = _walk(80, rng)
    edges, rotations = _band_edges(truth, 8, rng, np.deg2rad(0.1) / np.sqrt(3), outlier_share=0.1)
    edge_error = np.array(
        [geometry.rotation_angle_deg(R @ (truth[j] @ truth[i].T).T) for (i, j), R in zip(edges, rotations)]
    )
    solved = colmap_adapter.average_rotations(
        len(truth), edges, rotations, np.full(len(edges), 300), sigma_deg=PreprocessConfig().pose.graph_sigma_deg
    )
    assert np.all(np.isfinite(solved))
    errors = _pair_errors(solved, truth, edges)
    # 10 % of the edges are several degrees off; the average is better than the median clean edge
    assert np.percentile(edge_error, 90) > 2.0
    assert errors.max() < 0.1
    assert errors.mean() < np.median(edge_error[edge_error < 1.0])


def test_averaging_weights_follow_the_evidence():
    # neighbours' edges agree with the truth, the edges two apart with a rival 1.7 deg off: the
    # solution follows whichever set carries the inliers
    rng = np.random.default_rng(5)
    truth = _walk(30, rng)
    bias = geometry.so3_exp(np.array([0.0, 0.03, 0.0]))
    near = [(i, i + 1) for i in range(29)]
    far = [(i, i + 2) for i in range(28)]
    edges = np.array(near + far)
    rotations = np.array([truth[j] @ truth[i].T for i, j in near] + [bias @ truth[j] @ truth[i].T for i, j in far])
    for heavy, light in ((near, far), (far, near)):
        weights = np.array([1000 if (i, j) in heavy else 20 for i, j in edges])
        solved = colmap_adapter.average_rotations(len(truth), edges, rotations, weights, sigma_deg=0.5)
        errors = {
            tuple(e): geometry.rotation_angle_deg((solved[e[1]] @ solved[e[0]].T) @ R.T)
            for e, R in zip(edges, rotations)
        }
        assert np.mean([errors[e] for e in heavy]) < 0.5 * np.mean([errors[e] for e in light])


def test_components_match_scipys_labels_on_random_graphs():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(4)
    for num_keys, num_edges in [(1, 0), (7, 0), (30, 12), (200, 150), (500, 2000)]:
        edges = rng.integers(0, num_keys, size=(num_edges, 2))
        adjacency = coo_matrix((np.ones(num_edges), (edges[:, 0], edges[:, 1])), shape=(num_keys, num_keys))
        count, labels = graph._components(num_keys, edges)
        want_count, want_labels = connected_components(adjacency, directed=False)
        assert count == want_count
        np.testing.assert_array_equal(labels, want_labels)


def test_components_are_averaged_apart_and_never_mixed():
    rng = np.random.default_rng(1)
    truth = _walk(12, rng)
    cfg = PreprocessConfig()
    pairs = [(i, i + 1) for i in range(5)] + [(i, i + 1) for i in range(6, 11)] + [(0, 2), (7, 9)]
    summary = {
        "pairs": np.array(pairs),
        "reason": np.array([""] * len(pairs)),
        "num_matches": np.full(len(pairs), 500),
        "num_inliers": np.full(len(pairs), 400),
        "ambiguity_deg": np.zeros(len(pairs)),
        "R": np.array([truth[j] @ truth[i].T for i, j in pairs]),
        "rivals": np.full((len(pairs), graph.MAX_RIVALS, 3, 3), np.nan),
    }
    averaged = graph.average_sequence(12, [summary], cfg)
    assert averaged["stats"]["components"] == 2 and averaged["stats"]["frames"] == 12
    assert graph.pair_rotation(averaged, 2, 8) is None  # frames 0-5 and 6-11 share no edge
    for i, j in [(0, 5), (6, 11), (1, 4)]:
        R = graph.pair_rotation(averaged, i, j)
        assert geometry.rotation_angle_deg(R @ (truth[j] @ truth[i].T).T) < 1e-6


def test_unusable_edges_do_not_place_a_frame():
    rng = np.random.default_rng(2)
    truth = _walk(4, rng)
    pairs = [(0, 1), (1, 2), (2, 3)]
    summary = {
        "pairs": np.array(pairs),
        "reason": np.array(["", "", filters.TOO_FEW_INLIERS]),
        "num_matches": np.full(3, 500),
        "num_inliers": np.full(3, 400),
        "ambiguity_deg": np.zeros(3),
        "R": np.array([truth[j] @ truth[i].T for i, j in pairs]),
        "rivals": np.full((3, graph.MAX_RIVALS, 3, 3), np.nan),
    }
    averaged = graph.average_sequence(4, [summary], PreprocessConfig())
    assert graph.pair_rotation(averaged, 2, 3) is None
    assert graph.pair_rotation(averaged, 0, 2) is not None


def _planar_summary(truth, k, anchors, rival_of):
    """A band graph whose pairs in ``anchors`` are trusted and exact; every other pair is planar-
    ambiguous, its pose the rival ``rival_of(i, j)`` and the true rotation among its rivals."""
    pairs, reasons, rotations, rivals = [], [], [], []
    for i in range(len(truth)):
        for j in range(i + 1, min(i + k + 1, len(truth))):
            true = truth[j] @ truth[i].T
            pad = np.full((graph.MAX_RIVALS, 3, 3), np.nan)
            if (i, j) in anchors:
                reasons.append("")
                rotations.append(true)
            else:
                reasons.append(filters.DEGENERATE)
                rotations.append(rival_of(i, j))
                pad[0] = true
            pairs.append((i, j))
            rivals.append(pad)
    return {
        "pairs": np.array(pairs),
        "reason": np.array(reasons),
        "num_matches": np.full(len(pairs), 500),
        "num_inliers": np.full(len(pairs), 400),
        "ambiguity_deg": np.array([0.0 if r == "" else 1.5 for r in reasons]),
        "R": np.array(rotations),
        "rivals": np.array(rivals),
    }


def _pair_error(averaged, truth, i, j):
    R = graph.pair_rotation(averaged, i, j)
    return geometry.rotation_angle_deg(R @ (truth[j] @ truth[i].T).T)


def test_consistent_planar_rivals_do_not_vote():
    # a stretch of wall-only views: each ambiguous pose is the rival the plane allows, a rotation
    # growing with the sideways translation, so the rivals compose around every cycle as the true
    # rotations do and outnumber the trusted poses 5 to 1. The orientations follow the trusted
    # poses, and each ambiguous pair picks its true rotation from its rivals.
    rng = np.random.default_rng(4)
    n, k = 14, 6
    truth = _walk(n, rng)
    drift = [geometry.so3_exp(np.array([0.0, 0.004 * i, 0.0])) for i in range(n)]  # 0.23 deg a frame
    anchors = {(i, i + 1) for i in range(n - 1)}
    summary = _planar_summary(truth, k, anchors, lambda i, j: drift[j] @ truth[j] @ (drift[i] @ truth[i]).T)
    averaged = graph.average_sequence(n, [summary], PreprocessConfig())
    stats = averaged["stats"]
    assert stats["anchor_edges"] == n - 1 and stats["frames"] == n and stats["rivals_chosen"] > 40
    for i, j in [(0, 6), (3, 9), (7, 13)]:  # ambiguous pairs, their rival 1.4 deg off
        assert _pair_error(averaged, truth, i, j) < 1e-3


def test_a_frame_seen_only_by_ambiguous_pairs_is_placed_where_their_candidates_agree():
    # frame 7 has no trusted pair; each of its pairs' poses is a rival that depends on where the
    # partner stands, so the neighbours' rivals disagree while their true rotations agree
    rng = np.random.default_rng(6)
    n, k = 14, 6
    truth = _walk(n, rng)
    anchors = {(i, j) for i in range(n) for j in range(i + 1, min(i + k + 1, n)) if 7 not in (i, j)}

    def rival(i, j):
        return geometry.so3_exp(np.array([0.0, 0.006 * (j - i), 0.002 * i])) @ truth[j] @ truth[i].T

    summary = _planar_summary(truth, k, anchors, rival)
    averaged = graph.average_sequence(n, [summary], PreprocessConfig())
    assert averaged["stats"]["frames"] == n and averaged["stats"]["components"] == 1
    for i in (1, 4, 6, 8, 13):
        assert _pair_error(averaged, truth, min(i, 7), max(i, 7)) < 1e-3
    # without the true rotation among its rivals the frame stays unplaced: no consensus
    for row in np.flatnonzero((summary["pairs"] == 7).any(axis=1)):
        summary["rivals"][row, 0] = np.nan
    averaged = graph.average_sequence(n, [summary], PreprocessConfig())
    assert averaged["stats"]["frames"] == n - 1 and graph.pair_rotation(averaged, 6, 7) is None


def _scene_points(rng, n=600, planar=False):
    x, y = rng.uniform(-2.0, 2.0, n), rng.uniform(-1.5, 1.5, n)
    z = np.full(n, 4.0) if planar else rng.uniform(2.0, 6.0, n)
    return np.column_stack([x, y, z])


def _project(X):
    p = X @ K.T
    return p[:, :2] / p[:, 2:]


def _correspondences(rng, R, t, noise_px=0.3, planar=False, outliers=0):
    X = _scene_points(rng, planar=planar)
    p0, p1 = _project(X), _project(X @ R.T + t)
    p0 = p0 + rng.normal(0, noise_px, p0.shape)
    p1 = p1 + rng.normal(0, noise_px, p1.shape)
    if outliers:
        p1[:outliers] = rng.uniform([0, 0], [640, 480], (outliers, 2))
    return p0, p1


def test_translation_with_known_rotation():
    rng = np.random.default_rng(0)
    R = geometry.so3_exp(np.array([0.02, -0.06, 0.01]))
    t = np.array([0.25, 0.04, 0.08])
    p0, p1 = _correspondences(rng, R, t, noise_px=0.0, outliers=100)
    t_est, inliers = geometry.translation_given_rotation(p0, p1, K, R, 1.0)
    assert np.degrees(np.arccos(np.clip(t_est @ t / np.linalg.norm(t), -1, 1))) < 1e-6  # sign included
    assert inliers[100:].all() and inliers[:100].sum() < 10
    p0, p1 = _correspondences(rng, R, t, noise_px=0.5)
    t_est, _ = geometry.translation_given_rotation(p0, p1, K, R, 1.0)
    assert np.degrees(np.arccos(t_est @ t / np.linalg.norm(t))) < 1.5
    # a pure rotation has no translation to find
    p0, p1 = _correspondences(rng, R, np.zeros(3), noise_px=0.0)
    assert geometry.translation_given_rotation(p0, p1, K, R, 1.0) is None


def _view(p0, p1, R, t, reason=None):
    inliers = geometry.sampson_error_px(p0, p1, K, R, t) <= 1.0
    return TwoView(len(p0), p0, p1, R, t / np.linalg.norm(t), int(inliers.sum()), 0.0, 10.0, reason)


def test_graph_pose_keeps_a_consistent_pair_and_rejects_a_contradiction():
    rng = np.random.default_rng(4)
    cfg = PreprocessConfig()
    R = geometry.so3_exp(np.array([0.03, 0.05, -0.02]))
    t = np.array([0.2, 0.0, 0.05])
    p0, p1 = _correspondences(rng, R, t, outliers=60)
    view = _view(p0, p1, R, t)
    near = geometry.so3_exp(np.array([0.0, 0.0005, 0.0])) @ R  # the graph 0.03 deg away
    pose, reason = graph_pose(view, near, K, cfg)
    assert reason is None and pose.source == "graph"
    assert np.allclose(pose.R, near) and pose.num_inliers >= 0.9 * view.num_inliers
    far = geometry.so3_exp(np.array([0.0, np.deg2rad(3.0), 0.0])) @ R
    assert graph_pose(view, far, K, cfg) == (None, filters.GRAPH_INCONSISTENT)
    # frames the graph does not join: the pair's own verdict and pose stand
    pose, reason = graph_pose(view, None, K, cfg)
    assert reason is None and pose.source == "pairwise" and np.array_equal(pose.R, view.R)
    failed = TwoView(len(p0), p0, p1, reason=filters.ESTIMATION_FAILED)
    assert graph_pose(failed, None, K, cfg) == (None, filters.ESTIMATION_FAILED)
    # a pair whose own estimate failed is rectified from a good graph rotation
    pose, reason = graph_pose(failed, near, K, cfg)
    assert reason is None and pose.source == "graph"


def test_graph_pose_recovers_a_planar_pair():
    # a plane: the two-view pose is ambiguous, the graph rotation is supported as well as the truth
    rng = np.random.default_rng(6)
    cfg = PreprocessConfig()
    R = geometry.so3_exp(np.array([0.01, 0.08, 0.0]))
    t = np.array([0.3, 0.02, 0.05])
    p0, p1 = _correspondences(rng, R, t, planar=True)
    view = _view(p0, p1, R, t, reason=filters.DEGENERATE)
    view.ambiguity_deg = 4.0
    pose, reason = graph_pose(view, R, K, cfg)
    assert reason is None and geometry.rotation_angle_deg(pose.R @ R.T) < 1e-9


def _residuals(raw, out):
    errors, sources = [], []
    for path, group in reader.iter_pair_refs(out):
        with h5py.File(path) as f:
            p = shards.read_pair(f, group)
            sources.append(f[group].attrs["rotation_source"])
        R = groundtruth.frame_relative_pose(raw, p["frame0"], p["frame1"])[0]
        errors.append(geometry.rotation_angle_deg(p["R1"] @ R @ p["R0"].T))
    return np.array(errors), sources


@pytest.fixture(scope="module")
def wall_walk(tmp_path_factory):
    """30 key frames of a walk towards and away from a wall in a room without furniture: most views
    hold the wall alone, where two-view poses are planar-ambiguous."""
    from weakrect import synthetic

    root = tmp_path_factory.mktemp("wall") / "seq"
    synthetic.render_sequence(root, num_frames=300, seed=1, every=10, trajectory="wall")
    return root


def _config(rotations, **sampling):
    return PreprocessConfig.from_dict(
        {"sampling": {"every": 1, **sampling}, "pose": {"rotations": rotations}, "execution": {"jobs": 2}}
    )


def test_graph_run_recovers_planar_pairs(wall_walk, tmp_path):
    pairwise = preprocess(wall_walk, tmp_path / "pairwise", _config("pairwise"))
    both = preprocess(wall_walk, tmp_path / "graph", _config("graph"))
    # measured (seed 1): pairwise keeps 72 of 245 (168 planar-ambiguous), mean 0.072 deg, worst 1.0;
    # the graph keeps 153, every pair the crop and aspect checks accept, mean 0.013, worst 0.051
    assert pairwise["totals"]["rejected"]["degenerate"] >= 100
    assert both["num_pairs"] >= 1.8 * pairwise["num_pairs"]
    rejected = both["totals"]["rejected"]
    crop_ok = both["totals"]["candidate_pairs"] - rejected["crop_too_small"] - rejected["aspect_distorted"]
    assert both["num_pairs"] >= 0.9 * crop_ok
    errors, sources = _residuals(wall_walk, tmp_path / "graph")
    assert set(sources) == {"graph"}
    base, base_sources = _residuals(wall_walk, tmp_path / "pairwise")
    assert set(base_sources) == {"pairwise"}
    assert errors.mean() < 0.03 and errors.max() < 0.15 and errors.mean() < 0.5 * base.mean()
    assert both["config"]["pose"]["rotations"] == "graph"
    [seq] = both["sequences"]
    assert seq["graph"]["frames"] == seq["key_frames"] and seq["graph"]["components"] == 1
    assert seq["graph"]["rivals_chosen"] > 50  # the planar pairs whose own pose was the wrong one


def test_graph_rotations_refine_a_furnished_room(synthetic_keys, tmp_path):
    raw = synthetic_keys["dir"]
    pairwise = preprocess(raw, tmp_path / "pairwise", _config("pairwise"))
    both = preprocess(raw, tmp_path / "graph", _config("graph"))
    assert both["num_pairs"] >= pairwise["num_pairs"]
    errors, _ = _residuals(raw, tmp_path / "graph")
    base, _ = _residuals(raw, tmp_path / "pairwise")
    assert errors.mean() <= base.mean() * 1.05 and errors.mean() < 0.02


def test_graph_run_resumes_after_its_two_view_phase(synthetic_keys, tmp_path):
    out = tmp_path / "out"
    seen = []

    class Stop(Exception):
        pass

    def stop_at_first_warp(event, **info):
        seen.append(event)
        if event == "unit":
            raise Stop

    raw = synthetic_keys["dir"]
    cfg = _config("graph", k=3, unit_size=2)
    with pytest.raises(Stop):
        preprocess(raw, out, cfg, jobs=1, progress=stop_at_first_warp)
    assert "poses" in seen and "graph" in seen
    events = []
    resumed = preprocess(raw, out, cfg, jobs=1, progress=lambda e, **i: events.append(e))
    assert "poses" not in events and "features" not in events  # the cached two-view results are reused
    assert events.count("unit") == len(resumed["shards"]) - 1  # the first unit's shard was kept
    fresh = preprocess(raw, tmp_path / "fresh", cfg, jobs=1)
    assert resumed["num_pairs"] == fresh["num_pairs"]
    assert resumed["totals"]["rejected"] == fresh["totals"]["rejected"]
    assert not (out / ".work").exists()  # the caches of a finished run are gone
