"""Camera intrinsics and camera trajectories through the synthetic room.

:func:`default_intrinsics` gives the pinhole K used for every rendering;
:func:`handheld_trajectory` a smooth random 30 Hz handheld indoor walk-around
and :func:`driving_trajectory` a KITTI-like forward drive (scaled down by 10)
along the room's long axis.  Poses are 4x4 camera-to-world ``T_wc`` with
OpenCV camera axes (x right, y down, z forward) in the world frame of
:mod:`.scene` (metres, Z up).
"""

from __future__ import annotations

import numpy as np

from .scene import CAMERA_REGION_MAX, CAMERA_REGION_MIN, DRIVING_REGION_MAX, DRIVING_REGION_MIN


def default_intrinsics(width: int = 640, height: int = 480) -> np.ndarray:
    """3x3 float64 pinhole K: fx = 0.90625 * width, fy = fx + 0.1 % (slightly
    non-square), cx = (width - 1) / 2 + 0.3, cy = (height - 1) / 2 - 0.2 (so
    580.0 / 580.58 / 319.8 / 239.3 at 640x480).  Deliberately not a
    "round" principal point, so half-pixel convention errors show up in tests.
    """
    fx = 0.90625 * width
    fy = fx * 1.001
    return np.array(
        [[fx, 0.0, (width - 1) / 2.0 + 0.3], [0.0, fy, (height - 1) / 2.0 - 0.2], [0.0, 0.0, 1.0]], np.float64
    )


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _cam_rotation(yaw, pitch, roll):
    """Camera-to-world rotation(s): level camera (y_c = -Z_w) looking along
    (cos yaw, sin yaw, 0), then pitch about camera x (positive = up), then roll
    about camera z."""
    yaw = np.asarray(yaw, np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z = np.zeros_like(yaw)
    # columns: x_c = (sin, -cos, 0), y_c = (0, 0, -1), z_c = (cos, sin, 0)
    R0 = np.stack([np.stack([s, z, c], -1), np.stack([-c, z, s], -1), np.stack([z, z - 1.0, z], -1)], -2)
    return R0 @ _rot_x(np.asarray(pitch, np.float64)) @ _rot_z(np.asarray(roll, np.float64))


class _SinSum:
    """Sum of sinusoids sum_k A_k sin(w_k tau + phi_k) (+ c0 + c1 tau)."""

    def __init__(self, amps, freqs, phases, c0=0.0, c1=0.0):
        self.A = np.asarray(amps, np.float64)
        self.w = np.asarray(freqs, np.float64)
        self.p = np.asarray(phases, np.float64)
        self.c0, self.c1 = float(c0), float(c1)

    def __call__(self, tau):
        tau = np.asarray(tau, np.float64)
        return self.c0 + self.c1 * tau + np.sum(self.A * np.sin(tau[..., None] * self.w + self.p), axis=-1)


def _reparametrise(num_frames, per_frame, speed_fn, span_guess, beta=0.5):
    """Frame times tau_i (N,) along a curve so the mean per-frame arc length is
    exactly ``per_frame``, the speed following the curve's own speed v(tau)
    to the power beta (beta=0: constant speed; 1: natural speed).

    speed_fn(tau_grid) -> per-step arc lengths between consecutive grid points.
    """
    if num_frames <= 1:
        return np.zeros(max(num_frames, 0))
    need = per_frame * (num_frames - 1)
    span = span_guess
    dtau = 1e-3
    for _ in range(40):
        tau = np.arange(0.0, span + dtau, dtau)
        arc_steps = speed_fn(tau)  # (len-1,)
        v = np.maximum(arc_steps / dtau, 1e-12)
        arc = np.concatenate([[0.0], np.cumsum(arc_steps)])
        if arc[-1] >= need:
            break
        span *= 2.0
    q_steps = v ** (1.0 - beta) * dtau
    q = np.concatenate([[0.0], np.cumsum(q_steps)])
    tau_end = np.interp(need, arc, tau)
    q_end = np.interp(tau_end, tau, q)
    qi = np.linspace(0.0, q_end, num_frames)
    return np.interp(qi, q, tau)


def handheld_trajectory(
    num_frames: int, seed: int = 0, rot_deg_per_frame: float = 0.23, trans_m_per_frame: float = 0.005
) -> np.ndarray:
    """Smooth random handheld-like camera trajectory inside the room.

    Returns ``(num_frames, 4, 4)`` float64 camera-to-world poses ``T_wc``.

    Models a 30 Hz handheld indoor video: the camera centre wanders smoothly
    (sum of incommensurate sinusoids with random phases, i.e. a bounded
    Lissajous-like curve) inside ``CAMERA_REGION_MIN .. CAMERA_REGION_MAX``
    (x 2.5-3.5, y 2.8-4.2, z 1.26-1.54 m), so it stays in the room for
    any length and is always > 2.5 m from the walls and >= 1 m
    (horizontally) from the furniture of any scene (>= 0.4 m in a cluttered
    one).  Orientation: looking
    roughly horizontally (pitch about -8 +- 12 deg, roll within about
    +-2 deg) with a yaw that pans back and
    forth and slowly drifts round the room; rotation is mostly yaw, then
    pitch, a little roll.  Translation is mostly horizontal (sideways /
    forwards in the camera frame) with some vertical bobbing.

    Both the rotation and the translation curves are time-warped so that
    over the returned ``num_frames`` the mean per-frame rotation angle is
    exactly ``rot_deg_per_frame`` and the mean per-frame translation is
    ``trans_m_per_frame`` (arc length; chords over 10 frames are ~1-3 %
    shorter).  The speed still wobbles (it follows the square root of the
    curves' natural speed).  Deterministic given (num_frames, seed, speeds);
    note that a longer trajectory is not an extension of a shorter one.
    """
    n = int(num_frames)
    if rot_deg_per_frame < 0 or trans_m_per_frame < 0:
        raise ValueError("rot_deg_per_frame and trans_m_per_frame must be >= 0")
    rng = np.random.default_rng([int(seed), 0x7A3C])
    d2r = np.pi / 180.0

    def sins(amps_deg, fmin, fmax):
        k = len(amps_deg)
        base = np.exp(np.linspace(np.log(fmin), np.log(fmax), k))
        freqs = base * rng.uniform(0.8, 1.25, k)
        amps = np.asarray(amps_deg) * rng.uniform(0.7, 1.0, k)
        return amps, freqs, rng.uniform(0, 2 * np.pi, k)

    ya, yf, yp = sins([35.0, 10.0, 2.5, 0.6], 1.0, 9.0)
    pa, pf, pp = sins([8.0, 3.0, 1.0, 0.3], 1.3, 11.0)
    ra, rf, rp = sins([1.5, 0.5, 0.15], 1.7, 12.0)
    drift = rng.choice([-1.0, 1.0]) * rng.uniform(15.0, 25.0)
    yaw_f = _SinSum(np.array(ya) * d2r, yf, yp, rng.uniform(0, 2 * np.pi), drift * d2r)
    pitch_f = _SinSum(np.array(pa) * d2r, pf, pp, rng.uniform(-10.0, -6.0) * d2r)
    roll_f = _SinSum(np.array(ra) * d2r, rf, rp, 0.0)

    def rot_curve(tau):
        return _cam_rotation(yaw_f(tau), pitch_f(tau), roll_f(tau))

    def rot_steps(tau):
        Rg = rot_curve(tau)
        rel = np.einsum("nji,njk->nik", Rg[:-1], Rg[1:])
        c = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        s = (
            np.linalg.norm(
                np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], -1),
                axis=-1,
            )
            / 2.0
        )
        return np.arctan2(s, c)

    centre = (CAMERA_REGION_MIN + CAMERA_REGION_MAX) / 2.0
    half = (CAMERA_REGION_MAX - CAMERA_REGION_MIN) / 2.0
    pos_f = []
    for a, (shares, fmin, fmax) in enumerate(
        [([0.55, 0.3, 0.15], 1.0, 5.0), ([0.55, 0.3, 0.15], 1.0, 5.0), ([0.6, 0.4], 1.5, 6.0)]
    ):
        k = len(shares)
        freqs = np.exp(np.linspace(np.log(fmin), np.log(fmax), k)) * rng.uniform(0.8, 1.25, k)
        amps = half[a] * 0.995 * np.asarray(shares) * rng.uniform(0.6, 1.0, k)
        pos_f.append(_SinSum(amps, freqs, rng.uniform(0, 2 * np.pi, k), centre[a]))

    def pos_curve(tau):
        return np.stack([f(tau) for f in pos_f], -1)

    def pos_steps(tau):
        return np.linalg.norm(np.diff(pos_curve(tau), axis=0), axis=-1)

    if n <= 0:
        return np.zeros((0, 4, 4))
    tau_r = _reparametrise(n, rot_deg_per_frame * d2r, rot_steps, span_guess=max(1.0, n * 0.006))
    tau_t = _reparametrise(n, trans_m_per_frame, pos_steps, span_guess=max(1.0, n * 0.006))
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = rot_curve(tau_r)
    T[:, :3, 3] = pos_curve(tau_t)
    T[:, 3, 3] = 1.0
    return T


def mirror_sideways(poses: np.ndarray) -> np.ndarray:
    """The same walk with every step's sideways motion reversed: ``(N, 4, 4)`` ``T_wc`` in, out.

    The rotations are kept, and so are the first camera centre and each step's length, while the
    component of each step along the camera's x axis (its right, at the step's first frame) changes
    sign. A pan that the walk made while stepping one way it now makes while stepping the other, so
    ``yaw_sideways_agreement`` changes sign: a walk that circles a point in front of the camera (the
    yaw turning the view against the sideways motion, as the default experiment's walk mostly does)
    becomes one that pans with its motion. The camera centre
    no longer stays in ``CAMERA_REGION_MIN .. CAMERA_REGION_MAX``: check its clearance before
    rendering in a furnished room.
    """
    poses = np.asarray(poses, np.float64)
    out = poses.copy()
    flip = np.diag([-1.0, 1.0, 1.0])
    for i in range(len(poses) - 1):
        R = poses[i, :3, :3]
        step = poses[i + 1, :3, 3] - poses[i, :3, 3]
        out[i + 1, :3, 3] = out[i, :3, 3] + R @ flip @ R.T @ step
    return out


def yaw_sideways_agreement(poses: np.ndarray, lag: int = 10) -> float:
    """``geometry.yaw_sideways_agreement`` over the frame pairs ``lag`` apart of a trajectory
    (``(N, 4, 4)`` ``T_wc``, N > lag): +1 when every pair pans the way it moves sideways, -1 when
    every pair turns against it (circling a point in front of the camera). The 7-Scenes excerpt:
    +0.29 at lag 10; the default experiment's walk -0.57.
    """
    from ..geometry import yaw_sideways_agreement as agreement

    poses = np.asarray(poses, np.float64)
    if len(poses) <= lag:
        raise ValueError(f"need more than {lag} poses for lag {lag}")
    rel = np.linalg.inv(poses[lag:]) @ poses[:-lag]  # frame i's camera in frame i + lag's: X1 = R X0 + t
    return agreement(rel[:, :3, :3], rel[:, :3, 3])


def _wobble(
    rng: np.random.Generator, shares, wavelength_m, step_m: float, rms_per_frame: float, c0: float = 0.0
) -> _SinSum:
    """A smooth random wobble in the distance travelled s (metres): a sum of
    sinusoids with wavelengths spread log-uniformly over ``wavelength_m``
    (longest first, amplitudes in proportion to ``shares``), scaled so that
    the expected RMS change between frames ``step_m`` apart is exactly
    ``rms_per_frame``; plus the constant c0.  Draws 3 * len(shares) numbers."""
    k = len(shares)
    lam = np.exp(np.linspace(np.log(wavelength_m[1]), np.log(wavelength_m[0]), k)) * rng.uniform(0.8, 1.25, k)
    amps = np.asarray(shares, np.float64) * rng.uniform(0.7, 1.0, k)
    phases = rng.uniform(0, 2 * np.pi, k)
    w = 2 * np.pi / lam
    # A sin(w s + p) changes by 2 A sin(w step / 2) cos(...) per frame: RMS sqrt(2) A |sin(w step / 2)|
    rms_unit = max(float(np.sqrt(np.sum(2.0 * (amps * np.sin(w * step_m / 2.0)) ** 2))), 1e-12)
    return _SinSum(amps * (rms_per_frame / rms_unit), w, phases, c0)


def driving_trajectory(
    num_frames: int,
    seed: int = 0,
    forward_m_per_frame: float = 0.1,
    yaw_deg_per_frame: float = 0.15,
    pitch_deg_per_frame: float = 0.08,
    roll_deg_per_frame: float = 0.04,
) -> np.ndarray:
    """KITTI-like forward drive along the room's long axis (+y), scaled down by 10.

    Returns ``(num_frames, 4, 4)`` float64 camera-to-world poses ``T_wc``
    (OpenCV camera axes, world Z up, as :func:`handheld_trajectory`).

    Models a car-mounted camera at 10 Hz: KITTI moves about 1 m per frame,
    here ``forward_m_per_frame`` (0.1 m) of world y per frame, starting at
    y = 0.5 m; the camera centre stays in ``DRIVING_REGION_MIN ..
    DRIVING_REGION_MAX`` (x 2.75-3.25, y 0.5-5.5, z 1.2-1.4 m), so at most
    51 frames fit at 0.1 m (ValueError beyond).  Render it in a scene built
    with ``make_scene(seed, clear_path=DRIVING_CORRIDOR, roadside=True)``
    (as ``render_sequence(..., trajectory="driving")`` does): no furniture box
    is then within 0.45 m (horizontally) of the camera, and rows of boxes
    line the lane like buildings and parked cars along a street.

    The camera looks along the direction of travel: its yaw is the heading of
    the path, which wobbles smoothly (wavelengths 2-10 m, i.e. 20-100 m in
    KITTI) around +y by a degree or so and steers the camera sideways by a few
    centimetres; pitch (about 0-1 deg down, plus suspension wobble of 0.4-1.5
    m wavelength) and roll (around 0) wobble a little, and the height bobs by
    at most 4 mm (0.8-3 m wavelength) around 1.27-1.33 m.
    ``*_deg_per_frame`` are the expected RMS per-frame changes of yaw, pitch
    and roll (per-frame rotations stay well under a degree at the defaults).
    Deterministic given (seed, speeds); a longer trajectory is an extension
    of a shorter one.
    """
    n = int(num_frames)
    f = float(forward_m_per_frame)
    if not f > 0:
        raise ValueError("forward_m_per_frame must be > 0")
    if min(yaw_deg_per_frame, pitch_deg_per_frame, roll_deg_per_frame) < 0:
        raise ValueError("yaw/pitch/roll_deg_per_frame must be >= 0")
    y0, y1 = float(DRIVING_REGION_MIN[1]), float(DRIVING_REGION_MAX[1])
    if n > 1 and y0 + (n - 1) * f > y1 + 1e-9:
        raise ValueError(
            f"{n} frames at {f} m per frame do not fit in the room: at most "
            f"{int((y1 - y0) / f + 1e-9) + 1} frames ({y1 - y0:.1f} m of travel)"
        )
    rng = np.random.default_rng([int(seed), 0xD21E])
    d2r = np.pi / 180.0
    heading = _wobble(rng, [1.0, 0.5, 0.25], (2.0, 10.0), f, yaw_deg_per_frame * d2r)
    pitch = _wobble(rng, [1.0, 0.6, 0.3], (0.4, 1.5), f, pitch_deg_per_frame * d2r, rng.uniform(-1.0, 0.0) * d2r)
    roll = _wobble(rng, [1.0, 0.5], (0.6, 2.5), f, roll_deg_per_frame * d2r)
    x0 = 3.0 + rng.uniform(-0.03, 0.03)
    z0 = rng.uniform(1.27, 1.33)
    bob_w = 2 * np.pi / (np.exp(np.linspace(np.log(3.0), np.log(0.8), 3)) * rng.uniform(0.8, 1.25, 3))
    bob_a = np.array([0.5, 0.3, 0.2]) * 0.004 * rng.uniform(0.5, 1.0, 3)
    bob = _SinSum(bob_a, bob_w, rng.uniform(0, 2 * np.pi, 3), z0)

    def lateral(s):
        # the path's slope dx/ds = -psi for the heading psi (positive: turned left, to -x); x is
        # its exact integral (the camera yaw below is the exact tangent direction atan(psi))
        return -np.sum(
            heading.A / heading.w * (np.cos(heading.p) - np.cos(s[..., None] * heading.w + heading.p)), axis=-1
        )

    # centre the lane wobble over the longest drive that fits (so frame i never depends on n)
    drift = lateral(np.linspace(0.0, y1 - y0, 2001))
    x0 -= (drift.max() + drift.min()) / 2.0
    if n <= 0:
        return np.zeros((0, 4, 4))
    s = np.arange(n, dtype=np.float64) * f
    c = np.stack([x0 + lateral(s), y0 + s, bob(s)], -1)
    if np.any(c < DRIVING_REGION_MIN - 1e-9) or np.any(c > DRIVING_REGION_MAX + 1e-9):
        raise ValueError("the yaw wobble steers the camera out of its lane; lower yaw_deg_per_frame")
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = _cam_rotation(np.pi / 2.0 + np.arctan(heading(s)), pitch(s), roll(s))
    T[:, :3, 3] = c
    T[:, 3, 3] = 1.0
    return T


def wall_trajectory(num_frames: int, seed: int = 0) -> np.ndarray:
    """Handheld walk towards and away from the far wall (y = 7 m), facing it: planar views.

    Returns ``(num_frames, 4, 4)`` camera-to-world poses ``T_wc``. The camera centre sways between
    y = 3.0 m (the floor and the side walls in view) and y = 5.2 m (1.8 m from the wall: nothing but
    the wall in view, the case where a two-view pose is planar-ambiguous), x in 2.2-3.8 m, at about
    1.4 m height; it pans +-15 deg and tilts +-6 deg about a view straight at the wall, about 0.3 deg
    and 5 mm a frame. Meant for rooms without furniture (``make_scene(seed, clear_path=(0, 0, 6, 7))``):
    furniture in front of the wall would give the views off-plane structure.
    """
    n = int(num_frames)
    rng = np.random.default_rng([int(seed), 0x3A11])
    f = np.arange(n, dtype=np.float64)
    phase = rng.uniform(0, 2 * np.pi, 8)
    d2r = np.pi / 180.0
    yaw = (15.0 * np.sin(2 * np.pi * f / 210 + phase[0]) + 3.0 * np.sin(2 * np.pi * f / 47 + phase[1])) * d2r
    pitch = (-1.0 + 6.0 * np.sin(2 * np.pi * f / 160 + phase[2])) * d2r
    roll = 1.5 * np.sin(2 * np.pi * f / 130 + phase[3]) * d2r
    y = 4.1 + 1.1 * np.sin(2 * np.pi * f / 880 + phase[4])
    x = 3.0 + 0.8 * np.sin(2 * np.pi * f / 640 + phase[5])
    z = 1.4 + 0.05 * np.sin(2 * np.pi * f / 90 + phase[6])
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = _cam_rotation(np.pi / 2 + yaw, pitch, roll)  # yaw pi/2: looking along +y
    poses[:, :3, 3] = np.stack([x, y, z], -1)
    return poses
