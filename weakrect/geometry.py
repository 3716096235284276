"""Two-view geometry shared by every layer: rotations, relative poses, Sampson error and its
refinement, the rotational/translational flow split, and the planar-ambiguity measure.

Conventions (CONVENTIONS.md): a relative pose (R, t) maps camera-0 to camera-1 coordinates,
``X1 = R @ X0 + t``; pixels are OpenCV's (centre of the top-left pixel is (0, 0)).
"""

from __future__ import annotations

import cv2
import numpy as np


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a Rodrigues vector (3,), radians."""
    v = np.asarray(rotvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(v))
    Kx = skew(v)
    if theta < 1e-8:  # Taylor terms; exact to double precision here
        return np.eye(3) + Kx + 0.5 * (Kx @ Kx)
    a = np.sin(theta) / theta
    b = 2.0 * (np.sin(0.5 * theta) / theta) ** 2  # (1 - cos) / theta^2 without cancellation
    return np.eye(3) + a * Kx + b * (Kx @ Kx)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rodrigues vector (3,), radians, of a rotation matrix (3, 3) (via a unit quaternion: stable
    near 0 and near pi)."""
    m = np.asarray(R, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    i = int(np.argmax([m[0, 0], m[1, 1], m[2, 2], trace]))
    q = np.empty(4)  # x, y, z, w
    if i == 3:
        q[:3] = m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
        q[3] = 1.0 + trace
    else:
        j, k = (i + 1) % 3, (i + 2) % 3
        q[i] = 1.0 - trace + 2.0 * m[i, i]
        q[j] = m[j, i] + m[i, j]
        q[k] = m[k, i] + m[i, k]
        q[3] = m[k, j] - m[j, k]
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    s = float(np.linalg.norm(q[:3]))
    angle = 2.0 * np.arctan2(s, q[3])
    scale = angle / s if s > 1e-12 else 2.0 / q[3]  # small angles: angle / sin(angle / 2) -> 2
    return scale * q[:3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (numerically stable near zero)."""
    return float(np.degrees(np.linalg.norm(so3_log(R))))


def yaw_sideways_agreement(R: np.ndarray, t: np.ndarray) -> float | None:
    """Does the camera turn with its sideways motion or against it? Pairs (R, t) as CONVENTIONS
    (``(N, 3, 3)`` and ``(N, 3)``, any scale of t) in, the mean over pairs of sign(yaw) * sign(sideways),
    where the yaw is the y component of frame 1's rotation vector in frame 0 (``so3_log(R.T)[1]``,
    radians) and the sideways motion is the x of frame 1's centre in frame 0 (``-R.T @ t``).

    +1: every pair pans the way it moves (a camera turned about a pivot behind it, as a hand holds
    it); -1: every pair turns against its motion (a camera circling a point in front of it). A pose
    network that cannot yet turn explains a pair's yaw by sideways motion and a depth to match; how
    the pairs turn is one thing that decides that depth (``bench/walks.py``: not the only one).
    Pairs that do not move or turn count 0; None for no pairs.
    """
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    if len(R) == 0:
        return None
    yaw = np.array([so3_log(r.T)[1] for r in R])
    side = -np.einsum("nji,nj->ni", R, t)[:, 0]
    return float(np.mean(np.sign(yaw) * np.sign(side)))


def rectifying_rotations(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-rotations (R0, R1) with ``R1 @ R @ R0.T == I``: R0 = exp(+r/2), R1 = exp(-r/2), r = log(R)."""
    r = so3_log(R)
    return so3_exp(r / 2.0), so3_exp(-r / 2.0)


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix [v]x of a 3-vector."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _fundamental(K: np.ndarray, R: np.ndarray, t: np.ndarray, Kinv: np.ndarray | None = None) -> np.ndarray:
    Kinv = np.linalg.inv(K) if Kinv is None else Kinv
    return Kinv.T @ skew(t) @ R @ Kinv


def _homogeneous(points: np.ndarray) -> np.ndarray:
    return np.column_stack([np.asarray(points, np.float64), np.ones(len(points))])


def _sampson_parts(F: np.ndarray, x0: np.ndarray, x1: np.ndarray):
    """``F x0``, ``F^T x1``, the epipolar residual ``x1^T F x0`` and the Sampson denominator."""
    a = x0 @ F.T
    b = x1 @ F
    e = np.einsum("ij,ij->i", x1, a)
    g = a[:, 0] ** 2 + a[:, 1] ** 2 + b[:, 0] ** 2 + b[:, 1] ** 2
    return a, b, e, g


def sampson_error_px(
    points0: np.ndarray, points1: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """Sampson distance (N,) in pixels of correspondences to the epipolar geometry of (R, t, K)."""
    _, _, e, g = _sampson_parts(_fundamental(K, R, t), _homogeneous(points0), _homogeneous(points1))
    return np.abs(e) / np.sqrt(np.maximum(g, 1e-300))


def refine_pose(
    R: np.ndarray,
    t: np.ndarray,
    points0: np.ndarray,
    points1: np.ndarray,
    K: np.ndarray,
    max_iterations: int = 30,
    tolerance: float = 1e-8,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Levenberg-Marquardt refinement of (R, unit t) on the pixel Sampson error of correspondences.

    Five parameters: a left rotation increment ``R <- exp(w) R`` and a step of t in the tangent
    plane of the unit sphere. The Jacobian is analytic. Stops when the cost falls by less than
    ``tolerance`` (relative); returns None when it cannot evaluate the error (degenerate input).
    """
    Kinv = np.linalg.inv(K)
    x0, x1 = _homogeneous(points0), _homogeneous(points1)
    R = np.array(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64) / np.linalg.norm(t)

    def evaluate(R, t):
        a, b, e, g = _sampson_parts(_fundamental(K, R, t, Kinv), x0, x1)
        if not np.all(g > 0):
            return None
        r = e / np.sqrt(g)
        return a, b, e, g, r, float(r @ r)

    state = evaluate(R, t)
    if state is None:
        return None
    lam = 1e-4
    for _ in range(max_iterations):
        a, b, e, g, r, cost = state
        helper = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        b1 = np.cross(t, helper)
        b1 /= np.linalg.norm(b1)
        b2 = np.cross(t, b1)
        # dF/dp for the five parameters (the Sampson error ignores the scale of F, so the
        # normalisation of t needs no term)
        D = np.stack(
            [Kinv.T @ skew(t) @ skew(axis) @ R @ Kinv for axis in np.eye(3)]
            + [Kinv.T @ skew(bk) @ R @ Kinv for bk in (b1, b2)]
        )
        da = x0 @ D.transpose(0, 2, 1)  # (5, n, 3): dF x0
        db = x1 @ D  # dF^T x1
        de = np.einsum("nj,knj->kn", x1, da)
        dg = 2.0 * (a[:, 0] * da[:, :, 0] + a[:, 1] * da[:, :, 1] + b[:, 0] * db[:, :, 0] + b[:, 1] * db[:, :, 1])
        inv_sqrt = 1.0 / np.sqrt(g)
        J = (de * inv_sqrt - 0.5 * (e * inv_sqrt**3) * dg).T  # (n, 5)
        H = J.T @ J
        grad = J.T @ r
        accepted = None
        for _ in range(10):
            try:
                step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -grad)
            except np.linalg.LinAlgError:
                return None
            R_new = so3_exp(step[:3]) @ R
            t_new = t + step[3] * b1 + step[4] * b2
            t_new /= np.linalg.norm(t_new)
            trial = evaluate(R_new, t_new)
            if trial is not None and np.isfinite(trial[5]) and trial[5] < cost:
                accepted = trial
                break
            lam *= 10.0
        if accepted is None:
            break
        R, t, state = R_new, t_new, accepted
        lam = max(lam / 10.0, 1e-12)
        if cost - accepted[5] < tolerance * cost:
            break
    return R, t


def rotation_flow_split(
    points0: np.ndarray, points1: np.ndarray, K: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rotational ``H x0 - x0`` and translational ``x1 - H x0`` flow (N, 2) px of correspondences.

    ``H = K R inv(K)`` is the infinite homography: what is left between the mapped first-frame
    points and the second frame's points is the translational (depth-carrying) flow.
    """
    x0 = np.column_stack([np.asarray(points0, np.float64), np.ones(len(points0))])
    hx = x0 @ (K @ R @ np.linalg.inv(K)).T
    mapped = hx[:, :2] / hx[:, 2:3]
    return mapped - x0[:, :2], np.asarray(points1, np.float64) - mapped


def rotation_removed_parallax_px(points0: np.ndarray, points1: np.ndarray, K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Per-correspondence displacement (N,) in pixels left once the rotation R is removed."""
    return np.linalg.norm(rotation_flow_split(points0, points1, K, R)[1], axis=1)


def homography_poses(
    points0: np.ndarray, points1: np.ndarray, K: np.ndarray, threshold_px: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Distinct (R, unit t) of the decomposition of a RANSAC homography of the correspondences.

    These are the poses a planar scene cannot tell apart from the true one; a pure rotation gives
    t = 0 and no pose here.
    """
    if len(points0) < 8:
        return []
    H, _ = cv2.findHomography(
        points0.astype(np.float64),
        points1.astype(np.float64),
        cv2.RANSAC,
        threshold_px,
        maxIters=2000,
        confidence=0.999,
    )
    if H is None:
        return []
    _, rotations, translations, _ = cv2.decomposeHomographyMat(H, K)
    poses = []
    for Rh, th in zip(rotations, translations):
        th = th.reshape(3)
        norm = np.linalg.norm(th)
        if norm > 1e-9 and all(rotation_angle_deg(Rh @ R.T) > 1e-6 or abs(t @ th / norm) < 0.999 for R, t in poses):
            poses.append((Rh, th / norm))
    return poses


def pose_from_essential(
    E: np.ndarray, points0: np.ndarray, points1: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """The decomposition (R, unit t) of an essential matrix that puts the most correspondences in
    front of both cameras, and that count.

    E: (3, 3) with ``x1^T E x0 = 0`` for normalised coordinates; points: (N, 2) undistorted pixels
    of the inliers. Each point's two depths are solved for in closed form (least squares of
    ``z1 x1 = z0 R x0 + t``), with no distance cut: ``cv2.recoverPose`` drops points farther than
    50 baselines, which on a short baseline is nearly all of them, and then picks the wrong one of
    the four decompositions (seen on the rendered walk's pairs).
    """
    U, _, Vt = np.linalg.svd(np.asarray(E, np.float64))
    U = U if np.linalg.det(U) > 0 else -U
    Vt = Vt if np.linalg.det(Vt) > 0 else -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    Kinv = np.linalg.inv(K)
    x0, x1 = _homogeneous(points0) @ Kinv.T, _homogeneous(points1) @ Kinv.T
    best: tuple[np.ndarray, np.ndarray, int] | None = None
    for R in (U @ W @ Vt, U @ W.T @ Vt):
        a = x0 @ R.T  # R x0 per point
        aa, ab, bb = (a * a).sum(1), (a * x1).sum(1), (x1 * x1).sum(1)
        gram = aa * bb - ab * ab
        # rays that R makes parallel (no parallax: a point at infinity) fix no depth; they are in
        # front of both cameras when they point the same way. Identical frames (a static camera) have
        # only such points: counted as behind, they would hand the pose to the twisted 180-degree pair
        parallel = gram <= 1e-15 * aa * bb
        det = np.where(parallel, np.inf, gram)
        for t in (U[:, 2], -U[:, 2]):
            # normal equations of [R x0, -x1] [z0, z1]^T = -t
            r0, r1 = -(a @ t), x1 @ t
            z0 = (bb * r0 + ab * r1) / det
            z1 = (ab * r0 + aa * r1) / det
            count = int(np.count_nonzero(np.where(parallel, ab > 0, (z0 > 0) & (z1 > 0))))
            if best is None or count > best[2]:
                best = (R, t / np.linalg.norm(t), count)
    return best


def hull_coverage(points: np.ndarray, image_size: tuple[int, int]) -> float:
    """The share of the frame (``image_size`` (width, height)) that the convex hull of ``points``
    (N, 2) px covers: 0 for fewer than three points. Matches crowded into a small patch of the view
    constrain the relative pose badly (its rotation trades off against its translation)."""
    if len(points) < 3:
        return 0.0
    hull = cv2.convexHull(np.ascontiguousarray(points, dtype=np.float32))
    return float(cv2.contourArea(hull)) / float(image_size[0] * image_size[1])


def msac_cost(errors_px: np.ndarray, threshold_px: float) -> float:
    """Truncated quadratic (MSAC) cost of residuals: how well a hypothesis explains all matches."""
    return float(np.square(np.minimum(errors_px, threshold_px)).sum())


def planar_rivals(
    points0: np.ndarray,
    points1: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    threshold_px: float,
    rival_cost_ratio: float,
) -> np.ndarray:
    """Rotations (M, 3, 3) of the homography poses that explain the matches about as well as (R, t).

    On a planar scene the essential matrix has a competing solution. The inliers' homography is
    decomposed; each of its poses whose MSAC cost is at most ``rival_cost_ratio`` times that of
    (R, t) is a rival (none when the data rule every rival out, as off-plane structure does).
    """
    poses = homography_poses(points0, points1, K, 2.0 * threshold_px)
    if not poses:
        return np.zeros((0, 3, 3))
    reference = msac_cost(sampson_error_px(points0, points1, K, R, t), threshold_px)
    limit = rival_cost_ratio * reference + 1e-9 * len(points0)
    rivals = [Rh for Rh, th in poses if msac_cost(sampson_error_px(points0, points1, K, Rh, th), threshold_px) <= limit]
    return np.array(rivals, np.float64).reshape(-1, 3, 3)


def planar_ambiguity_deg(R: np.ndarray, rivals: np.ndarray) -> float:
    """Largest rotation gap (deg) between R and its planar rivals (``planar_rivals``); 0 without one."""
    return max((rotation_angle_deg(Rh @ R.T) for Rh in rivals), default=0.0)


def relative_pose(T_wi: np.ndarray, T_wj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose (R (3, 3), t (3,)) of frame i to frame j from camera-to-world 4x4 poses:
    ``inv(T_wj) @ T_wi``, so that ``X_j = R @ X_i + t`` (CONVENTIONS.md). The inverse is taken as
    is: a dataset's slightly non-orthonormal poses give what its own tools compute."""
    T = np.linalg.inv(np.asarray(T_wj, np.float64)) @ np.asarray(T_wi, np.float64)
    return T[:3, :3], T[:3, 3]


def translation_given_rotation(
    points0: np.ndarray,
    points1: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    threshold_px: float,
    seed: int = 0,
    trials: int = 32,
    t_init: np.ndarray | None = None,
    max_points: int = 300,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Unit translation (3,) of a pair whose rotation R is known, and its inlier mask (N,).

    With R fixed the epipolar constraint ``x1 . (t x R x0) = 0`` is linear in t: ``t . a = 0`` with
    ``a = (R x0) x x1`` in normalised coordinates. Two-point MSAC hypotheses (``t = a_p x a_q``) on the
    pixel Sampson error pick the inliers (scored on a seeded subset of ``max_points`` matches;
    ``trials`` samples find an all-inlier pair with probability 1 - 1e-4 at 35 % outliers, and
    ``t_init``, e.g. the pair's own two-view translation, is one more hypothesis: with little
    parallax random pairs of constraints are noisy); then t is the
    least-squares null vector of the inliers' constraints, each row weighted by its Sampson
    normaliser (iterated). The sign puts most inliers in front of both cameras. None when fewer than
    5 inliers support any t (a pure rotation included).
    """
    n = len(points0)
    if n < 5:
        return None
    Kinv = np.linalg.inv(K)
    x0 = _homogeneous(points0) @ Kinv.T
    x1 = _homogeneous(points1) @ Kinv.T
    rx0 = x0 @ np.asarray(R, np.float64).T
    a = np.cross(rx0, x1)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, n, size=(trials, 2))
    hyps = np.cross(a[picks[:, 0]], a[picks[:, 1]])
    norms = np.linalg.norm(hyps, axis=1)
    hyps = hyps[norms > 1e-12] / norms[norms > 1e-12, None]
    if t_init is not None and np.linalg.norm(t_init) > 0:
        hyps = np.vstack([np.asarray(t_init, np.float64) / np.linalg.norm(t_init), hyps])
    if not len(hyps):
        return None
    # MSAC cost of every hypothesis at once. With r = R Kinv x0 and q = Kinv x1: x1^T F x0 = t . a,
    # F x0 = Kinv^T (t x r) and F^T x1 = -Kinv^T R^T (t x q), whose first two entries make the
    # Sampson denominator.
    score = np.arange(n) if n <= max_points else rng.choice(n, max_points, replace=False)
    M = Kinv.T[:2]
    MR = M @ np.asarray(R, np.float64).T
    e = hyps @ a[score].T  # (H, S)
    fx0 = np.einsum("ij,hnj->hni", M, np.cross(hyps[:, None, :], rx0[score][None]))
    ftx1 = np.einsum("ij,hnj->hni", MR, np.cross(hyps[:, None, :], x1[score][None]))
    g = np.square(fx0).sum(-1) + np.square(ftx1).sum(-1)
    err = np.abs(e) / np.sqrt(np.maximum(g, 1e-300))
    costs = np.square(np.minimum(err, threshold_px)).sum(axis=1)
    t = hyps[int(np.argmin(costs))]
    h0, h1 = _homogeneous(points0), _homogeneous(points1)
    for step in range(4):
        _, _, e_px, g = _sampson_parts(_fundamental(K, R, t, Kinv), h0, h1)
        g = np.maximum(g, 1e-300)
        inliers = np.abs(e_px) / np.sqrt(g) <= threshold_px
        if inliers.sum() < 5:
            return None
        if step == 3:
            break
        # x1^T F x0 in pixels equals t . a in normalised coordinates, so weighting each row by the
        # Sampson normaliser 1 / sqrt(g) makes the fit minimise the pixel Sampson error
        _, _, vt = np.linalg.svd(a[inliers] / np.sqrt(g[inliers])[:, None], full_matrices=False)
        t = vt[-1]
    # depth of each point in camera 0: d0 (R x0 x x1) = x1 x t
    d0 = np.einsum("ij,ij->i", np.cross(x1[inliers], t), a[inliers])
    if np.count_nonzero(d0 > 0) < np.count_nonzero(d0 < 0):
        t = -t
    return t, inliers
