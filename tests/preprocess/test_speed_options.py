"""The speed bench's own helpers (bench/): the synthetic band graph whose averaging it times."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import graph_scale  # noqa: E402


def test_band_summary_is_the_pipelines_graph():
    summary, truth = graph_scale.band_summary(30, 10, seed=1)
    pairs = summary["pairs"]
    # each key frame with its next k, as sampling.candidate_pairs pairs them
    expected = [(i, j) for i in range(30) for j in range(i + 1, min(i + 11, 30))]
    assert [tuple(p) for p in pairs.tolist()] == expected
    assert summary["R"].shape == (len(expected), 3, 3) and truth.shape == (30, 3, 3)
    assert all(len(summary[k]) == len(expected) for k in ("reason", "num_matches", "num_inliers", "ambiguity_deg"))
    eye = np.broadcast_to(np.eye(3), (len(expected), 3, 3))
    np.testing.assert_allclose(summary["R"] @ summary["R"].transpose(0, 2, 1), eye, atol=1e-9)


def test_averaging_of_a_band_graph_is_timed_and_accurate():
    r = graph_scale.time_averaging(200, 10)
    assert r["edges"] == sum(min(10, 199 - i) for i in range(199))
    assert r["placed"] == 200
    assert r["seconds"] > 0 and r["pair_error_deg_mean"] < 0.05  # 0.1 deg edges, 5 % outliers
