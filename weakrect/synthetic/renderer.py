"""Ray-cast rendering of the synthetic room, and the 7-Scenes layout sequence writer.

:func:`render_frame` renders one view of a :class:`~.scene.Scene` (RGB and exact
z-depth) by casting rays analytically against the room planes and the furniture
boxes and sampling the face textures with trilinear mip-mapping and ``S x S``
box-averaged supersampling (pure numpy).  :func:`render_sequence` renders a whole
trajectory and writes images, depth, poses and intrinsics in the 7-Scenes layout.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import cv2
import numpy as np

from .scene import DRIVING_CORRIDOR, Scene, make_scene
from .trajectory import default_intrinsics, driving_trajectory, handheld_trajectory, wall_trajectory

_F32 = np.float32
#: Sub-pixel samples shaded per block (keeps temporaries in cache).
_BLOCK_SAMPLES = 16384


def _cast(scene: Scene, T_wc, K, us, vs):
    """Cast rays through sample positions (us: (Ws,) columns, vs: (Hs,) rows, in
    pixel coordinates).  Returns (t, face, d) with t (Hs, Ws) float32 = z-depth
    (rays are inv(K)[u, v, 1] with unit camera z), face (Hs, Ws) int16 and d =
    list of 3 world-direction component arrays."""
    T_wc = np.asarray(T_wc, np.float64)
    K = np.asarray(K, np.float64)
    R = T_wc[:3, :3]
    o = T_wc[:3, 3]
    if not (np.all(o > scene.room_min) and np.all(o < scene.room_max)):
        raise ValueError(f"camera centre {o} is not inside the room")
    for lo, hi in scene.boxes:
        if np.all(o >= lo) and np.all(o <= hi):
            raise ValueError(f"camera centre {o} is inside a furniture box")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError("K's last row must be [0, 0, 1]")
    M = R @ np.linalg.inv(K)
    us64 = np.asarray(us, np.float64)
    vs64 = np.asarray(vs, np.float64)
    d, inv, pos = [], [], []
    for k in range(3):
        # world ray direction R @ inv(K) @ [u, v, 1] (camera z component 1 => t is z-depth)
        dk = (M[k, 0] * us64).astype(_F32)[None, :] + (M[k, 1] * vs64 + M[k, 2]).astype(_F32)[:, None]
        dk[dk == 0] = _F32(1e-30)
        d.append(dk)
        inv.append(_F32(1.0) / dk)
        pos.append(dk > 0)
    lo_r, hi_r = scene.room_min, scene.room_max
    # room (camera inside a convex box: nearest exit plane)
    t = None
    face = None
    for a in range(3):
        num = np.where(pos[a], _F32(hi_r[a] - o[a]), _F32(lo_r[a] - o[a]))
        ta = num * inv[a]
        fa = pos[a].astype(np.int16) + np.int16(2 * a)
        if t is None:
            t, face = ta, fa
        else:
            m = ta < t
            np.copyto(t, ta, where=m)
            np.copyto(face, fa, where=m)
    # boxes
    Rcw = R.T
    tcw = -R.T @ o
    for m in range(scene.boxes.shape[0]):
        lo, hi = scene.boxes[m]
        rect = _box_rect_grid(lo, hi, Rcw, tcw, K, us, vs)
        if rect is None:
            continue
        r0, r1, c0, c1 = rect
        sl = (slice(r0, r1), slice(c0, c1))
        base = 6 + 6 * m
        tn = tf = fn = None
        for a in range(3):
            ia = inv[a][sl]
            if o[a] < lo[a]:
                na = _F32(lo[a] - o[a]) * ia
                fa_ = _F32(hi[a] - o[a]) * ia
                fid = base + 2 * a
            elif o[a] > hi[a]:
                na = _F32(hi[a] - o[a]) * ia
                fa_ = _F32(lo[a] - o[a]) * ia
                fid = base + 2 * a + 1
            else:
                na = None
                fa_ = np.where(pos[a][sl], _F32(hi[a] - o[a]), _F32(lo[a] - o[a])) * ia
            tf = fa_ if tf is None else np.minimum(tf, fa_, out=tf)
            if na is not None:
                if tn is None:
                    tn, fn = na, np.int16(fid)
                else:
                    mm = na > tn
                    fn = np.where(mm, np.int16(fid), fn).astype(np.int16)
                    tn = np.maximum(tn, na, out=tn)
        tsub = t[sl]
        hit = (tn < tf) & (tn > 0) & (tn < tsub)
        np.copyto(tsub, tn, where=hit)
        np.copyto(face[sl], fn, where=hit)
    return t, face, d


def _box_rect_grid(lo, hi, Rcw, tcw, K, us, vs):
    """Index rectangle of the sample grid (positions us, vs; increasing) covering
    the box's projection (clipped to z > 0), or None if invisible."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    Xc = corners @ Rcw.T + tcw
    eps = 1e-3
    z = Xc[:, 2]
    if np.all(z <= eps):
        return None
    pts = [Xc[z > eps]]
    if np.any(z <= eps):
        extra = []
        for i in range(8):
            for j in range(i + 1, 8):
                if bin(i ^ j).count("1") != 1:
                    continue
                zi, zj = z[i], z[j]
                if (zi > eps) != (zj > eps):
                    s = (eps - zi) / (zj - zi)
                    extra.append(Xc[i] + s * (Xc[j] - Xc[i]))
        if extra:
            pts.append(np.array(extra))
    P = np.concatenate(pts, 0)
    uvw = P @ K.T
    u = uvw[:, 0] / uvw[:, 2]
    v = uvw[:, 1] / uvw[:, 2]
    c0 = max(0, int(np.searchsorted(us, u.min())) - 2)
    c1 = min(us.shape[0], int(np.searchsorted(us, u.max())) + 2)
    r0 = max(0, int(np.searchsorted(vs, v.min())) - 2)
    r1 = min(vs.shape[0], int(np.searchsorted(vs, v.max())) + 2)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def _face_level_tables(scene: Scene, o: np.ndarray, K: np.ndarray, footprint_px: float):
    """Per-frame lookup tables for :func:`_shade_block`."""
    dens = scene.texel_density
    F, Lv = scene.level_offset.shape
    fax = scene.face_axis
    kf = np.maximum(np.abs(scene.face_plane - o[fax]), 1e-6)  # plane distances
    pix_norm = footprint_px / min(K[0, 0], K[1, 1])
    # rho^2 = (t^2 |d| dens pix_norm / k_f)^2 : squared level-0 texels per pixel (upper bound)
    coef2 = ((dens * pix_norm / kf) ** 2).astype(_F32)
    scale = 2.0 ** -np.arange(Lv)  # (L,)
    A = (dens * scale[None, :] * np.ones((F, 1))).astype(_F32).reshape(-1)
    ox = scene.face_origin[:, 0:1] * dens + 0.5
    oy = scene.face_origin[:, 1:2] * dens + 0.5
    # padded level-l texel coordinate: x_p = (u * dens - ox) * 2^-l + 1
    Bx = (1.0 - ox * scale[None, :]).astype(_F32).reshape(-1)
    By = (1.0 - oy * scale[None, :]).astype(_F32).reshape(-1)
    hl = scene.level_shape[..., 0]
    wl = scene.level_shape[..., 1]
    Xmax = (wl + 1).astype(_F32).reshape(-1)
    Ymax = (hl + 1).astype(_F32).reshape(-1)
    ws = (wl + 3).reshape(-1).astype(np.int64)
    off = scene.level_offset.reshape(-1).astype(np.int64)
    return {
        "fax": fax.astype(np.int8),
        "coef2": coef2,
        "A": A,
        "Bx": Bx,
        "By": By,
        "Xmax": Xmax,
        "Ymax": Ymax,
        "ws": ws,
        "off": off,
        "Lv": Lv,
    }


def _shade_block(scene: Scene, tab: dict, o: np.ndarray, t, face, d, dn2, lod_bias: float):
    """Trilinear-mip-mapped colours (N, 4) float32 (0..255) of the rays of one block.

    t, face: (n,) z-depth / face id; d: 3 direction components (n,); dn2: |d|^2.
    Bilinear interpolation is done in float32 (no fixed-point coordinate
    rounding); the mip level is log2 of the analytic footprint bound."""
    P0 = _F32(o[0]) + t * d[0]
    P1 = _F32(o[1]) + t * d[1]
    P2 = _F32(o[2]) + t * d[2]
    ax = tab["fax"][face]
    ucoord = np.where(ax == 0, P1, P0)
    vcoord = np.where(ax == 2, P1, P2)
    Lv = tab["Lv"]
    tt = t * t
    rho2 = tt * tt * dn2 * tab["coef2"][face]
    lam = np.log2(np.maximum(rho2, _F32(1e-30)))
    lam *= _F32(0.5)
    if lod_bias:
        lam += _F32(lod_bias)
    np.clip(lam, 0.0, Lv - 1.001, out=lam)
    l0 = lam.astype(np.intp)
    fr = (lam - l0.astype(_F32))[:, None]
    fl0 = face.astype(np.intp) * Lv + l0
    atlas = scene.atlas
    out = None
    for dl in (0, 1):
        fl = fl0 + dl if dl else fl0
        Al = tab["A"][fl]
        xp = ucoord * Al + tab["Bx"][fl]
        yp = vcoord * Al + tab["By"][fl]
        np.clip(xp, 0.0, tab["Xmax"][fl], out=xp)
        np.clip(yp, 0.0, tab["Ymax"][fl], out=yp)
        xi = xp.astype(np.intp)
        yi = yp.astype(np.intp)
        wx = (xp - xi)[:, None]
        wy = (yp - yi)[:, None]
        ws = tab["ws"][fl]
        i00 = tab["off"][fl] + yi * ws + xi
        i10 = i00 + ws
        c00 = atlas[i00].view(np.uint8).reshape(-1, 4).astype(_F32)
        c01 = atlas[i00 + 1].view(np.uint8).reshape(-1, 4).astype(_F32)
        c10 = atlas[i10].view(np.uint8).reshape(-1, 4).astype(_F32)
        c11 = atlas[i10 + 1].view(np.uint8).reshape(-1, 4).astype(_F32)
        c01 -= c00
        c01 *= wx
        c00 += c01  # top row
        c11 -= c10
        c11 *= wx
        c10 += c11  # bottom row
        c10 -= c00
        c10 *= wy
        c00 += c10  # bilinear
        if dl == 0:
            out = c00
            out *= _F32(1.0) - fr
        else:
            c00 *= fr
            out += c00
    return out


def render_frame(
    scene: Scene, T_wc: np.ndarray, K: np.ndarray, width: int, height: int, supersample: int = 2, lod_bias: float = 0.0
):
    """Render one view of ``scene``.

    Parameters
    ----------
    scene : Scene
    T_wc : (4, 4) camera-to-world pose (OpenCV camera axes); the camera centre
        must be inside the room and outside every box.
    K : (3, 3) intrinsics (last row [0, 0, 1]); pixel (u, v) <-> ray
        ``inv(K) @ [u, v, 1]``, the top-left pixel's centre being (0, 0).
    width, height : image size in pixels.
    supersample : S; S x S sub-pixel rays per pixel at pixel coordinates
        ``u + (i + 0.5) / S - 0.5`` (i = 0..S-1, same for v), box-averaged.
    lod_bias : added to the mip level (log2 texels per sample); 0 selects,
        per sub-pixel sample, the level whose texel size matches the sample's
        footprint on the surface (1/S pixel, upper bound over directions).

    Returns
    -------
    rgb : (height, width, 3) uint8, RGB.
    depth : (height, width) float32, z-depth in metres of the ray through the
        exact pixel centre (not averaged across edges; every ray hits the
        closed room, so all values are valid and > 0).
    """
    S = int(supersample)
    if S < 1:
        raise ValueError("supersample must be >= 1")
    W, H = int(width), int(height)
    K = np.asarray(K, np.float64)
    T_wc = np.asarray(T_wc, np.float64)
    o = T_wc[:3, 3]
    us = (np.arange(W * S, dtype=np.float64) + 0.5) / S - 0.5
    vs = (np.arange(H * S, dtype=np.float64) + 0.5) / S - 0.5
    t, face, d = _cast(scene, T_wc, K, us, vs)
    # mip level from the footprint of one sub-pixel sample (1/S pixel): every
    # sample is alias-free on the sample grid, the S x S box average does the rest
    tab = _face_level_tables(scene, o, K, footprint_px=1.0 / S)
    # |d|^2 = |inv(K) [u, v, 1]|^2 (rotation invariant), per sample
    Ki = np.linalg.inv(K)
    xr = (Ki[0, 0] * us)[None, :] + (Ki[0, 1] * vs + Ki[0, 2])[:, None]
    yr = (Ki[1, 1] * vs + Ki[1, 2])[:, None]
    dn2_full = (xr * xr + (yr * yr + 1.0)).astype(_F32)
    rgbf = np.empty((H, W, 3), _F32)
    rows = max(1, _BLOCK_SAMPLES // (W * S * S))  # pixel rows per block (cache-sized blocks)
    inv_s2 = _F32(1.0 / (S * S))
    for r in range(0, H, rows):
        r1 = min(H, r + rows)
        sl = slice(r * S, r1 * S)
        col = _shade_block(
            scene,
            tab,
            o,
            t[sl].reshape(-1),
            face[sl].reshape(-1),
            [dk[sl].reshape(-1) for dk in d],
            dn2_full[sl].reshape(-1),
            lod_bias,
        )
        k = r1 - r
        if S > 1:
            col = col.reshape(k, S, W * S * 4).sum(axis=1).reshape(k, W, S, 4).sum(axis=2)
            col *= inv_s2
        else:
            col = col.reshape(k, W, 4)
        rgbf[r:r1] = col[..., :3]
    rgbf += _F32(0.5)
    np.clip(rgbf, 0, 255, out=rgbf)
    rgb = rgbf.astype(np.uint8)
    if S % 2 == 1:
        depth = t[S // 2 :: S, S // 2 :: S]
    else:
        depth, _, _ = _cast(scene, T_wc, K, np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return rgb, np.ascontiguousarray(depth, dtype=np.float32)


# ----------------------------------------------------------------------------
# Sequence writer (7-Scenes layout)
# ----------------------------------------------------------------------------
def render_sequence(
    out_dir,
    num_frames: int = 60,
    width: int = 640,
    height: int = 480,
    seed: int = 0,
    rot_deg_per_frame: float = 0.23,
    trans_m_per_frame: float = 0.005,
    grayscale: bool = False,
    image_ext: str = ".png",
    supersample: int = 2,
    progress: Callable[[int, int], None] | None = None,
    every: int = 1,
    *,
    trajectory: str | np.ndarray = "handheld",
    scene_options: dict | None = None,
) -> dict:
    """Render a sequence to ``out_dir`` in the 7-Scenes layout.

    Files (frame index i zero-padded to 6 digits):

    * ``frame-%06d.color<image_ext>``: the image (RGB written with cv2, i.e.
      as a BGR file, so ``cv2.imread`` gives BGR); single-channel if
      ``grayscale``.  ``image_ext`` is e.g. ".png" or ".jpg".
    * ``frame-%06d.depth.png``: uint16 z-depth in millimetres (rounded), 0 =
      invalid (never produced here; values above 65.535 m would be 0).
    * ``frame-%06d.pose.txt``: 4x4 camera-to-world ``T_wc``, "%.12e" values,
      whitespace separated, one row per line.
    * ``camera-intrinsics.txt``: the 3x3 K, same format.

    The scene is ``make_scene(seed, **scene_options)`` and K is
    ``default_intrinsics(width, height)``.  ``trajectory`` picks the poses:

    * ``"handheld"`` (default): ``handheld_trajectory(num_frames, seed,
      rot_deg_per_frame, trans_m_per_frame)``;
    * ``"driving"``: ``driving_trajectory(num_frames, seed)`` (at most 51
      frames), in ``make_scene(seed, clear_path=DRIVING_CORRIDOR,
      roadside=True)`` unless ``scene_options`` says otherwise; use a wide size such as KITTI's
      1226x370 or 613x185;
    * ``"wall"``: ``wall_trajectory(num_frames, seed)``, facing the far wall and closing in on it
      (planar views), in a room without furniture, ``make_scene(seed, clear_path=(0, 0, 6, 7))``,
      unless ``scene_options`` says otherwise;
    * an array of N 4x4 camera-to-world poses: rendered as given
      (``num_frames``, ``rot_deg_per_frame`` and ``trans_m_per_frame`` are
      then not used).

    ``progress``, if given, is called as ``progress(i, N)`` after frame i
    (0-based) is written.  ``every`` > 1 renders only frames 0, every, 2 *
    every, ... (keeping their indices in the names): what a pipeline run with
    ``--every`` reads of the full sequence.  Creates ``out_dir`` (and parents)
    if needed.

    Returns ``{"K": (3, 3) float64, "poses": (N, 4, 4) float64, "out_dir": str}``.
    """
    if isinstance(trajectory, str):
        if trajectory == "handheld":
            poses = handheld_trajectory(num_frames, seed, rot_deg_per_frame, trans_m_per_frame)
        elif trajectory == "driving":
            poses = driving_trajectory(num_frames, seed)
            if scene_options is None:
                scene_options = {"clear_path": DRIVING_CORRIDOR, "roadside": True}
        elif trajectory == "wall":
            poses = wall_trajectory(num_frames, seed)
            if scene_options is None:
                scene_options = {"clear_path": (0.0, 0.0, 6.0, 7.0)}
        else:
            raise ValueError(
                f"trajectory must be 'handheld', 'driving', 'wall' or an (N, 4, 4) array, not {trajectory!r}"
            )
    else:
        poses = np.array(trajectory, np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"a trajectory array must have shape (N, 4, 4), not {poses.shape}")
    scene = make_scene(seed, **(scene_options or {}))
    out = os.fspath(out_dir)
    os.makedirs(out, exist_ok=True)
    K = default_intrinsics(width, height)
    np.savetxt(os.path.join(out, "camera-intrinsics.txt"), K, fmt="%.12e")
    ext = image_ext if image_ext.startswith(".") else "." + image_ext
    for i in range(0, poses.shape[0], max(int(every), 1)):
        rgb, depth = render_frame(scene, poses[i], K, width, height, supersample)
        stem = os.path.join(out, f"frame-{i:06d}")
        if grayscale:
            img = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        else:
            img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(stem + ".color" + ext, img):
            raise OSError(f"could not write {stem}.color{ext}")
        dmm = np.round(depth.astype(np.float64) * 1000.0)
        dmm[~np.isfinite(dmm) | (dmm <= 0) | (dmm > 65535)] = 0
        if not cv2.imwrite(stem + ".depth.png", dmm.astype(np.uint16)):
            raise OSError(f"could not write {stem}.depth.png")
        np.savetxt(stem + ".pose.txt", poses[i], fmt="%.12e")
        if progress is not None:
            progress(i, poses.shape[0])
    return {"K": K, "poses": poses, "out_dir": out}
