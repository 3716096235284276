import cv2
import numpy as np
import pytest

from weakrect import synthetic
from weakrect.preprocess import matching


def _render_pair(width, height):
    scene = synthetic.make_scene(2)
    poses = synthetic.handheld_trajectory(20, seed=2)
    K = synthetic.default_intrinsics(width, height)
    a, depth = synthetic.render_frame(scene, poses[0], K, width, height)
    b, _ = synthetic.render_frame(scene, poses[10], K, width, height)
    R, t = synthetic.relative_pose(poses[0], poses[10])
    return K, a, b, depth, R, t


def _true_error_px(K, depth, R, t, p0, p1):
    z = depth[
        np.clip(np.round(p0[:, 1]).astype(int), 0, depth.shape[0] - 1),
        np.clip(np.round(p0[:, 0]).astype(int), 0, depth.shape[1] - 1),
    ]
    X = (np.linalg.inv(K) @ np.column_stack([p0, np.ones(len(p0))]).T) * z
    x1 = K @ (R @ X + t[:, None])
    return np.linalg.norm(x1[:2].T / x1[2][:, None] - p1, axis=1)


def test_ratio_test_equals_brute_force_knn():
    K, a, b, *_ = _render_pair(320, 240)
    cfg = matching.MatchingConfig(max_keypoints=500)
    f0 = matching.extract_features(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cfg)
    f1 = matching.extract_features(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), cfg)
    ours = matching.ratio_test_matches(f0, f1, 0.8)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(f0.descriptors, f1.descriptors, k=2)
    theirs = {(m.queryIdx, m.trainIdx) for m, n in knn if m.distance < 0.8 * n.distance}
    got = {tuple(x) for x in ours}
    # float rounding may flip a borderline match or two
    assert len(got ^ theirs) <= max(2, 0.01 * len(theirs))
    assert len(got) > 100


def test_ratio_test_is_exact_across_blocks():
    """SIFT descriptors are whole numbers, so the blocked float32 product gives exact distances:
    the matches equal an int64 brute force exactly, on more rows than one block holds."""
    K, a, b, *_ = _render_pair(640, 480)
    cfg = matching.MatchingConfig(max_keypoints=1500)
    f0 = matching.extract_features(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cfg)
    f1 = matching.extract_features(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), cfg)
    assert len(f0) > 2 * matching._BLOCK_ROWS
    d0, d1 = f0.descriptors.astype(np.int64), f1.descriptors.astype(np.int64)
    dist = (d0**2).sum(1)[:, None] + (d1**2).sum(1)[None, :] - 2 * d0 @ d1.T
    nearest = np.argmin(dist, axis=1)
    rows = np.arange(len(d0))
    best = dist[rows, nearest]
    dist[rows, nearest] = np.iinfo(np.int64).max
    second = dist.min(axis=1)
    keep = best < 0.8**2 * second
    expected = np.column_stack([rows[keep], nearest[keep]])
    np.testing.assert_array_equal(matching.ratio_test_matches(f0, f1, 0.8), expected)


@pytest.mark.parametrize("name", ["bf16", "int8"])
def test_accelerated_engines_give_the_float32_matches_exactly(name):
    engine = matching.engine(name)
    if engine is None:
        pytest.skip(f"the {name} engine is not available or failed its self-test here: {matching._ENGINES[name][1]}")
    K, a, b, *_ = _render_pair(640, 480)
    cfg = matching.MatchingConfig()
    f0 = matching.extract_features(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cfg)
    f1 = matching.extract_features(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), cfg)
    assert len(f0) > 2 * matching._BLOCK_ROWS and len(f0) % 256 and len(f1) % 64  # ragged blocks, padded columns
    for x, y in ((f0, f1), (f1, f0)):
        got = engine.nearest_two(x, y)
        expected = matching._nearest_two_float32(x, y)
        for g, e in zip(got, expected):
            np.testing.assert_array_equal(g, e)
        np.testing.assert_array_equal(
            matching.ratio_test_matches(x, y, 0.8, name), matching.ratio_test_matches(x, y, 0.8)
        )


def test_bf16_engine_is_exact_at_the_extremes_and_declines_other_descriptors():
    """The largest scores (all-255 descriptors: |b|^2 = 128 * 255^2 needs all three of its bytes) are
    exact, and descriptors that are not whole bytes go to the float32 product, not rounded to bf16."""
    engine = matching.engine("bf16")
    if engine is None:
        pytest.skip(f"the bf16 engine is not available here: {matching._ENGINES['bf16'][1]}")
    rng = np.random.default_rng(3)

    def features(d):
        zeros = np.zeros(len(d), np.float32)
        return matching.Features(np.zeros((len(d), 2), np.float32), d.astype(np.float32), zeros, zeros, zeros, (1, 1))

    a = rng.integers(0, 256, (150, 128))
    b = rng.integers(0, 256, (90, 128))
    a[:3], b[:2], b[2] = 255, 255, 0
    a[3, :64], b[3, 64:] = 255, 255  # a row and a column of half-extremes
    f0, f1 = features(a), features(b)
    nearest, best, second = engine.nearest_two(f0, f1)
    dist = (a**2).sum(1)[:, None] + (b**2).sum(1)[None, :] - 2 * a @ b.T
    rows = np.arange(len(a))
    np.testing.assert_array_equal(best, dist[rows, nearest])
    assert np.all(best == dist.min(1))
    frac = features(a + 0.25)
    assert engine._query(frac) is None
    for g, e in zip(engine.nearest_two(frac, f1), matching._nearest_two_float32(frac, f1)):
        np.testing.assert_array_equal(g, e)


def test_gms_on_non_square_images_keeps_correct_matches():
    """GMS takes (width, height); on a portrait frame a swapped size would mis-grid the keypoints."""
    for width, height in ((480, 640), (640, 360)):
        K, a, b, depth, R, t = _render_pair(width, height)
        cfg = matching.MatchingConfig()
        f0 = matching.extract_features(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cfg)
        f1 = matching.extract_features(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), cfg)
        assert f0.image_size == (width, height)
        raw = matching.ratio_test_matches(f0, f1, cfg.ratio)
        kept = matching.gms_filter(f0, f1, raw, cfg)
        err_raw = _true_error_px(K, depth, R, t, f0.points[raw[:, 0]], f1.points[raw[:, 1]])
        err = _true_error_px(K, depth, R, t, f0.points[kept[:, 0]], f1.points[kept[:, 1]])
        correct_raw = (err_raw < 2).sum()
        assert len(kept) > 0.8 * correct_raw  # GMS keeps most of the correct matches
        assert (err < 2).mean() > 0.97  # and what it keeps is right
        # features everywhere in the frame survive: the grid spans the whole (width, height)
        pts = f0.points[kept[:, 0]]
        assert pts[:, 0].max() > 0.8 * width and pts[:, 1].max() > 0.8 * height


def test_features_empty_image():
    f = matching.extract_features(np.full((100, 120), 128, np.uint8), matching.MatchingConfig())
    assert len(f) == 0 and f.image_size == (120, 100)
    assert matching.match_pair(f, f, matching.MatchingConfig()).shape == (0, 2)


def test_bf16_self_test_catches_a_product_that_is_not_exact(monkeypatch):
    """A kernel that lost |b|^2's low byte (as a bf16 rounding of the whole norm would) fails the self-test,
    so such an engine is never used."""
    engine = matching.engine("bf16")
    if engine is None:
        pytest.skip(f"the bf16 engine is not available here: {matching._ENGINES['bf16'][1]}")
    broken = matching._MKLBF16(engine.gemm)
    original = broken._reference

    def lossy(f):
        r = original(f).copy()
        r[130] = 0  # |b|^2 mod 256 dropped
        return r

    monkeypatch.setattr(broken, "_reference", lossy)
    assert engine.self_test() and not broken.self_test()
