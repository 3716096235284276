import numpy as np
import pytest

from weakrect import geometry
from weakrect.preprocess import pose
from weakrect.preprocess.sampling import SamplingConfig, candidate_pairs, key_frame_indices, work_units


def random_rotation(rng, max_deg):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return geometry.so3_exp(axis * np.radians(rng.uniform(0, max_deg)))


def test_half_rotation_identity():
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = random_rotation(rng, 170)
        R0, R1 = geometry.rectifying_rotations(R)
        np.testing.assert_allclose(R1 @ R @ R0.T, np.eye(3), atol=1e-12)
        # each half carries half the angle, and R0 = R1.T
        assert geometry.rotation_angle_deg(R0) == pytest.approx(geometry.rotation_angle_deg(R) / 2, abs=1e-9)
        np.testing.assert_allclose(R0, R1.T, atol=1e-12)


def test_so3_exp_log_match_scipy_from_zero_to_pi():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    for angle in (0.0, 1e-12, 1e-7, 1e-3, 0.3, 1.0, 2.5, 3.1, np.pi - 1e-7):
        for _ in range(20):
            axis = rng.normal(size=3)
            v = axis / np.linalg.norm(axis) * angle
            R = Rotation.from_rotvec(v).as_matrix()
            np.testing.assert_allclose(geometry.so3_exp(v), R, atol=1e-14)
            # the log is unique below pi; at pi - 1e-7 the axis is still well defined
            np.testing.assert_allclose(
                geometry.so3_log(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-8 if angle > 3.1 else 1e-14
            )
    Rpi = geometry.so3_exp([0.0, np.pi, 0.0])
    np.testing.assert_allclose(geometry.so3_exp(geometry.so3_log(Rpi)), Rpi, atol=1e-12)


def test_rotation_angle_small():
    R = geometry.so3_exp([0, np.radians(0.01), 0])
    assert geometry.rotation_angle_deg(R) == pytest.approx(0.01, rel=1e-6)


def _two_view(rng, n=300):
    K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    X0 = rng.uniform([-2, -1.5, 2], [2, 1.5, 6], (n, 3))
    R = random_rotation(rng, 5)
    t = np.array([0.1, -0.02, 0.03])
    X1 = X0 @ R.T + t
    p0 = X0 @ K.T
    p1 = X1 @ K.T
    return K, R, t, p0[:, :2] / p0[:, 2:], p1[:, :2] / p1[:, 2:], X0


def test_sampson_zero_on_exact_geometry_and_parallax():
    rng = np.random.default_rng(1)
    K, R, t, p0, p1, X0 = _two_view(rng)
    assert geometry.sampson_error_px(p0, p1, K, R, t / np.linalg.norm(t)).max() < 1e-8
    # with the rotation removed, the flow left is the translational flow: zero for t = 0
    q1 = (X0 @ R.T) @ K.T
    q1 = q1[:, :2] / q1[:, 2:]
    assert geometry.rotation_removed_parallax_px(p0, q1, K, R).max() < 1e-8
    assert np.median(geometry.rotation_removed_parallax_px(p0, p1, K, R)) > 3


def test_refine_pose_reaches_colmaps_optimum():
    """The Levenberg-Marquardt refinement lands where COLMAP's own refinement does, from a perturbed start."""
    from weakrect.preprocess import colmap_adapter

    rng = np.random.default_rng(5)
    for n in (60, 1500):
        K, R, t, p0, p1, _ = _two_view(rng, n)
        p0 = p0 + rng.normal(0, 0.5, p0.shape)
        p1 = p1 + rng.normal(0, 0.5, p1.shape)
        R_start = geometry.so3_exp(rng.normal(0, 0.01, 3)) @ R
        t_start = t / np.linalg.norm(t) + rng.normal(0, 0.05, 3)
        ours = geometry.refine_pose(R_start, t_start, p0, p1, K)
        theirs = colmap_adapter.refine_relative_pose(R_start, t_start, p0, p1, np.ones(n, bool), K, (640, 480))
        assert ours is not None and theirs is not None
        cost = lambda R_, t_, p0=p0, p1=p1, K=K: float(np.square(geometry.sampson_error_px(p0, p1, K, R_, t_)).sum())
        # same minimum of the Sampson cost (COLMAP's tangent-space form differs from pixels by a hair)
        assert cost(*ours) <= cost(theirs.R, theirs.t) * (1 + 1e-4)
        assert geometry.rotation_angle_deg(ours[0] @ theirs.R.T) < 2e-3
        assert np.degrees(np.arccos(min(1.0, ours[1] @ theirs.t))) < 0.05
        assert cost(*ours) < 0.1 * cost(R_start, t_start / np.linalg.norm(t_start))
    # a start without translation has no epipolar geometry: refused, not a NaN pose
    with np.errstate(invalid="ignore", divide="ignore"):
        assert geometry.refine_pose(R, np.zeros(3), p0, p1, K) is None


def test_pose_from_essential_picks_the_decomposition_in_front_on_a_short_baseline():
    """A 1 cm baseline before points 2-6 m away: every point lies beyond cv2.recoverPose's 50-baseline
    cut, which then picks a wrong decomposition on about half the pairs; the closed-form depths pick
    the right one for either sign of E."""
    import cv2

    rng = np.random.default_rng(7)
    K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    opencv_wrong = 0
    for _ in range(20):
        X0 = rng.uniform([-2, -1.5, 2], [2, 1.5, 6], (300, 3))
        R = random_rotation(rng, 5)
        t = rng.normal(size=3)
        t *= 0.01 / np.linalg.norm(t)
        x0, x1 = X0 @ K.T, (X0 @ R.T + t) @ K.T
        p0, p1 = x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:]
        E = geometry.skew(t / np.linalg.norm(t)) @ R
        for sign in (1.0, -1.0):
            R_, t_, in_front = geometry.pose_from_essential(sign * E, p0, p1, K)
            assert geometry.rotation_angle_deg(R_ @ R.T) < 1e-6
            assert t_ @ t / np.linalg.norm(t) > 1 - 1e-9 and in_front == 300
            _, R_cv, _, _ = cv2.recoverPose(sign * E, p0, p1, K)
            opencv_wrong += geometry.rotation_angle_deg(R_cv @ R.T) > 1.0
    assert opencv_wrong >= 5  # the case the closed form is there for


def test_pose_from_essential_on_identical_frames_is_the_identity_not_the_twisted_pair():
    """Identical frames (a static camera, a duplicated frame) match every point to itself: any
    ``E = [t]x`` fits, and its decompositions are R = I and the twisted pair, 180 deg about t. The
    parallel rays of R = I fix no depth; counted as behind both cameras, they handed the pose to the
    180-degree rotation (whose "parallax" then passed the filter and turned both stored frames)."""
    rng = np.random.default_rng(3)
    K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    p = rng.uniform([0, 0], [640, 480], (500, 2))
    for _ in range(10):
        t = rng.normal(size=3)
        E = geometry.skew(t / np.linalg.norm(t))
        for sign in (1.0, -1.0):
            R_, _, in_front = geometry.pose_from_essential(sign * E, p, p, K)
            assert geometry.rotation_angle_deg(R_) < 1e-9 and in_front == 500
    # a pose with parallax is untouched by the parallel-ray rule: still the one in front
    R = random_rotation(rng, 3)
    t = np.array([0.01, 0.0, 0.002])
    X0 = rng.uniform([-2, -1.5, 2], [2, 1.5, 6], (300, 3))
    x0, x1 = X0 @ K.T, (X0 @ R.T + t) @ K.T
    R_, _, in_front = geometry.pose_from_essential(
        geometry.skew(t / np.linalg.norm(t)) @ R, x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:], K
    )
    assert geometry.rotation_angle_deg(R_ @ R.T) < 1e-6 and in_front == 300


@pytest.mark.parametrize("ransac", ["colmap", "opencv"])
def test_estimate_pose_recovers_rotation_with_outliers(ransac):
    rng = np.random.default_rng(2)
    K, R, t, p0, p1, _ = _two_view(rng, 400)
    p0 = p0 + rng.normal(0, 0.3, p0.shape)
    p1 = p1 + rng.normal(0, 0.3, p1.shape)
    p1[:80] = rng.uniform([0, 0], [640, 480], (80, 2))  # 20% outliers
    config = pose.PoseConfig(ransac=ransac)
    est = pose.estimate_pose(p0, p1, K, (640, 480), config, seed=3)
    assert est is not None
    assert geometry.rotation_angle_deg(est.R.T @ R) < 0.05
    assert np.degrees(np.arccos(est.t @ t / np.linalg.norm(t))) < 2.0
    assert est.inlier_mask[:80].sum() < 8 and est.inlier_mask[80:].mean() > 0.9
    again = pose.estimate_pose(p0, p1, K, (640, 480), config, seed=3)
    np.testing.assert_array_equal(again.R, est.R)
    # other seeds, other RANSAC streams: the same basin (the refined poses differ by the inliers
    # their starts admit, 0.023 or 0.031 deg from the truth here, either engine)
    for seed in range(4, 10):
        other = pose.estimate_pose(p0, p1, K, (640, 480), config, seed=seed)
        assert geometry.rotation_angle_deg(other.R.T @ R) < 0.05


@pytest.mark.parametrize("ransac", ["colmap", "opencv"])
def test_planar_scene_is_ambiguous_and_3d_scene_is_not(ransac):
    rng = np.random.default_rng(4)
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    R = geometry.so3_exp(np.radians([1.0, 2.0, 0.5]))
    t = np.array([0.2, 0.05, 0.0])

    def project(X):
        x = X @ K.T
        return x[:, :2] / x[:, 2:]

    plane = np.column_stack([rng.uniform(-1.5, 1.5, 400), rng.uniform(-1, 1, 400), np.full(400, 3.0)])
    plane[:, 2] += 0.3 * plane[:, 0]  # a slanted wall
    p0, p1 = project(plane), project(plane @ R.T + t)
    est = pose.estimate_pose(p0, p1, K, (640, 480), pose.PoseConfig(ransac=ransac))
    assert (
        geometry.planar_ambiguity_deg(est.R, geometry.planar_rivals(p0, p1, K, est.R, est.t, 1.0, 1.5)) > 1.0
    )  # a rival pose as good as the true one
    box = rng.uniform([-1.5, -1, 1.5], [1.5, 1, 5], (400, 3))
    q0, q1 = project(box), project(box @ R.T + t)
    est = pose.estimate_pose(q0, q1, K, (640, 480), pose.PoseConfig(ransac=ransac))
    assert geometry.rotation_angle_deg(est.R @ R.T) < 0.01
    assert geometry.planar_ambiguity_deg(est.R, geometry.planar_rivals(q0, q1, K, est.R, est.t, 1.0, 1.5)) == 0.0


def test_key_frames_pairs_and_units():
    assert key_frame_indices(25, 10) == [0, 10, 20]
    assert candidate_pairs(4, 2) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
    units = work_units("s", 40, SamplingConfig(k=10, unit_size=16))
    assert [(u.start, u.stop) for u in units] == [(0, 16), (16, 32), (32, 40)]
    all_pairs = [p for u in units for p in u.pairs]
    assert all_pairs == candidate_pairs(40, 10)
    assert units[0].keys == list(range(0, 26))
    assert work_units("s", 1, SamplingConfig()) == []
