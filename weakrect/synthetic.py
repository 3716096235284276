"""Exact-ground-truth synthetic handheld indoor sequences.

This module renders a textured box-shaped room with furniture-like boxes by
ray casting (pure numpy, no OpenGL), along a smooth random handheld camera
trajectory.  It is the source of exact poses, intrinsics and depth for the
project's tests, demo and benchmarks.

Conventions (the project contract)
----------------------------------
* Pixel coordinates are OpenCV's: the centre of the top-left pixel is
  ``(0, 0)``; pixel ``(u, v)`` maps to the ray ``inv(K) @ [u, v, 1]``.
* Camera frame: OpenCV (x right, y down, z forward).  ``K`` is a 3x3 pinhole
  matrix (its last row must be ``[0, 0, 1]``).
* Poses are 4x4 camera-to-world matrices ``T_wc`` (``X_w = T_wc @ X_c``).
  The relative pose of frame i to frame j is ``inv(T_wj) @ T_wi``, i.e.
  ``X_j = R @ X_i + t`` (see :func:`relative_pose`).
* Depth is z-depth (the camera-frame Z coordinate) in metres, not ray length.

World frame
-----------
Metres, Z up (gravity is -Z).  The room is the axis-aligned box
``ROOM_MIN = (0, 0, 0)`` .. ``ROOM_MAX = (6, 7, 3)``: 6 m wide (x), 7 m deep
(y), 3 m high (z); the floor is ``z = 0``.  Furniture boxes stand on the
floor, against the walls or free-standing.  Every trajectory from
:func:`handheld_trajectory` keeps the camera centre inside the box
``CAMERA_REGION_MIN`` .. ``CAMERA_REGION_MAX`` (around 1.4 m height in the
middle of the room); every furniture box keeps a horizontal distance of at
least ``CAMERA_CLEARANCE`` (1 m) from that box, whatever the scene seed,
and the walls are more than 2.5 m away from it.

Rendering
---------
Each surface (6 room faces + 6 faces per box) has its own precomputed,
deterministic, non-periodic texture (multi-octave coloured value noise plus
planks / posters / blobs / lines ...) with baked view-independent
(Lambertian) lighting, so brightness constancy holds exactly across views.
Per sub-pixel ray the nearest hit is found analytically (room planes + slab
test per box), the texture is sampled with trilinear mip-mapping (exact float
bilinear interpolation, no fixed-point coordinate rounding, mip level from the
analytic footprint of one sub-pixel sample) and ``S x S`` sub-pixel samples at
the exact sub-pixel positions are box-averaged.  Depth is the exact z-depth
of the ray through each pixel centre (not averaged across edges).

Command line::

    python -m weakrect.synthetic OUT_DIR [--frames N] [--width W] [--height H] [--seed S]
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Callable, Optional

import cv2
import numpy as np

__all__ = [
    "Scene",
    "make_scene",
    "handheld_trajectory",
    "default_intrinsics",
    "render_frame",
    "render_sequence",
    "relative_pose",
    "ROOM_MIN",
    "ROOM_MAX",
    "CAMERA_REGION_MIN",
    "CAMERA_REGION_MAX",
    "CAMERA_CLEARANCE",
    "TEXELS_PER_METRE",
    "main",
]

# ----------------------------------------------------------------------------
# Geometry constants (world frame, metres, Z up)
# ----------------------------------------------------------------------------
ROOM_MIN = np.array([0.0, 0.0, 0.0])
ROOM_MAX = np.array([6.0, 7.0, 3.0])
#: The camera centre of every :func:`handheld_trajectory` stays in this box.
CAMERA_REGION_MIN = np.array([2.5, 2.8, 1.26])
CAMERA_REGION_MAX = np.array([3.5, 4.2, 1.54])
#: Minimum horizontal distance (m) between any furniture box and the camera region.
CAMERA_CLEARANCE = 1.0
#: Texture resolution at mip level 0 (texels per metre: 2 per cm).
TEXELS_PER_METRE = 200.0
#: Number of mip levels stored per face (level l has 2**-l resolution).
NUM_MIP_LEVELS = 9

for _arr in (ROOM_MIN, ROOM_MAX, CAMERA_REGION_MIN, CAMERA_REGION_MAX):
    _arr.setflags(write=False)


# ----------------------------------------------------------------------------
# Scene
# ----------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Scene:
    """A textured indoor room (closed box) with axis-aligned furniture boxes.

    Build it with :func:`make_scene`; all arrays are read-only.

    Faces are numbered ``f = 2 * axis + side`` for the room (faces 0..5: the
    planes ``x = 0, x = 6, y = 0, y = 7, z = 0 (floor), z = 3 (ceiling)``) and
    ``f = 6 + 6 * m + 2 * axis + side`` for box ``m`` (``side`` 0 is the face
    at the box's minimum coordinate along ``axis``, 1 the maximum one).

    Attributes
    ----------
    seed : int
        The seed it was built from.
    room_min, room_max : (3,) float64
        Opposite corners of the room (metres, world frame, Z up).
    boxes : (M, 2, 3) float64
        ``boxes[m, 0]`` / ``boxes[m, 1]``: min / max corner of furniture box m.
    box_kinds : tuple of str
        A label per box ("table", "cabinet", "shelf", "crate", "sofa", ...).
    texel_density : float
        Level-0 texels per metre on every face.
    face_axis : (F,) int64
        Axis (0=x, 1=y, 2=z) of each face's normal.
    face_plane : (F,) float64
        Coordinate of each face's plane along ``face_axis``.
    face_normal : (F, 3) float64
        Unit normal pointing to the side the face is seen from (into the room
        for room faces, outwards for box faces).
    face_uv_axes : (F, 2) int64
        The two world axes spanned by the face: texture column (u) and row (v)
        directions, in increasing axis order.
    face_origin : (F, 2) float64
        World coordinates (along ``face_uv_axes``) of the face's minimum corner.
    face_size : (F, 2) float64
        Face extent in metres along ``face_uv_axes``.
    level_shape : (F, L, 2) int64
        ``(height, width)`` in texels of mip level l of face f.
    level_offset : (F, L) int64
        Start of mip level l of face f in ``atlas``.  Each level is stored
        padded to ``(h + 3, w + 3)`` texels (1 replicated texel above / left,
        2 below / right); use :meth:`texture` for the unpadded view.
    atlas : (T,) uint32
        All mip levels of all face textures, row-major, each texel packed as
        little-endian RGBA bytes (A unused).  Level 0 texel ``(r, c)`` of face
        f covers world point ``origin + ((c + 0.5) / density, (r + 0.5) /
        density)``; level l is ``cv2.pyrDown`` of level l-1, so level-l texel
        coordinates are level-0 texel coordinates times ``2**-l``.
    """

    seed: int
    room_min: np.ndarray
    room_max: np.ndarray
    boxes: np.ndarray
    box_kinds: tuple
    texel_density: float
    face_axis: np.ndarray
    face_plane: np.ndarray
    face_normal: np.ndarray
    face_uv_axes: np.ndarray
    face_origin: np.ndarray
    face_size: np.ndarray
    level_shape: np.ndarray
    level_offset: np.ndarray
    atlas: np.ndarray

    @property
    def num_faces(self) -> int:
        """Number of faces F (6 + 6 * number of boxes)."""
        return int(self.face_axis.shape[0])

    @property
    def num_levels(self) -> int:
        """Number of mip levels L stored per face."""
        return int(self.level_offset.shape[1])

    def texture(self, face: int, level: int = 0) -> np.ndarray:
        """Read-only (h, w, 3) uint8 RGB view of one face's mip level."""
        h, w = (int(x) for x in self.level_shape[face, level])
        off = int(self.level_offset[face, level])
        blk = self.atlas[off:off + (h + 3) * (w + 3)].view(np.uint8).reshape(h + 3, w + 3, 4)
        return blk[1:h + 1, 1:w + 1, :3]


# ----------------------------------------------------------------------------
# Texture synthesis helpers (all deterministic given the rng)
# ----------------------------------------------------------------------------
def _value_noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Zero-mean, unit-ish variance smooth noise with feature size ~cell texels."""
    if cell <= 1.0:
        return rng.standard_normal((h, w), dtype=np.float32)
    gh = int(math.ceil(h / cell)) + 4
    gw = int(math.ceil(w / cell)) + 4
    g = rng.standard_normal((gh, gw), dtype=np.float32)
    big = cv2.resize(g, (int(round(gw * cell)), int(round(gh * cell))),
                     interpolation=cv2.INTER_CUBIC)
    oy = int(rng.integers(0, max(1, big.shape[0] - h - int(cell)))) + int(cell) // 2
    ox = int(rng.integers(0, max(1, big.shape[1] - w - int(cell)))) + int(cell) // 2
    oy = min(oy, big.shape[0] - h)
    ox = min(ox, big.shape[1] - w)
    return big[oy:oy + h, ox:ox + w]


def _fractal(rng: np.random.Generator, h: int, w: int, base_cell: float,
             gain: float = 0.62, min_cell: float = 1.0) -> np.ndarray:
    """Multi-octave value noise from base_cell texels down to min_cell, ~unit std."""
    out = np.zeros((h, w), np.float32)
    amp, cell, tot = 1.0, float(base_cell), 0.0
    while cell >= min_cell * 0.999:
        out += np.float32(amp) * _value_noise(rng, h, w, cell)
        tot += amp * amp
        amp *= gain
        cell /= 2.0
    out *= np.float32(1.0 / math.sqrt(tot))
    return out


def _coloured_noise(rng, h, w, cell, strength):
    """(h, w, 3) smooth chroma noise (cheap: made at low resolution)."""
    sh, sw = max(2, int(h / max(cell / 4, 1))), max(2, int(w / max(cell / 4, 1)))
    c = np.stack([_fractal(rng, sh, sw, 4.0) for _ in range(3)], axis=-1)
    return cv2.resize(c, (w, h), interpolation=cv2.INTER_LINEAR) * np.float32(strength)


def _hsv(h, s, v):
    """HSV (all in [0, 1]) -> RGB float tuple in [0, 1]."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]


def _rand_colour(rng, sat=(0.3, 0.9), val=(0.3, 0.95)):
    return np.array(_hsv(rng.random(), rng.uniform(*sat), rng.uniform(*val)), np.float32)


def _to_u8(img: np.ndarray) -> np.ndarray:
    out = img * np.float32(255.0)
    out += np.float32(0.5)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8)


def _col255(c) -> tuple:
    return tuple(int(min(255.0, max(0.0, float(x) * 255.0))) for x in c)


def _rand_col255(rng, sat=(0.3, 0.9), val=(0.3, 0.95)) -> tuple:
    """Random colour as a cv2 drawing tuple (0..255)."""
    return _col255(_hsv(rng.random(), rng.uniform(*sat), rng.uniform(*val)))


def _scatter_marks(rng, img8: np.ndarray, dens: float, count: int, max_size_m: float = 0.05):
    """Draw `count` random small blobs / dots / strokes / rings (in place, uint8)."""
    h, w = img8.shape[:2]
    for _ in range(count):
        kind = rng.integers(0, 4)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        col = _rand_col255(rng, sat=(0.0, 1.0), val=(0.05, 1.0))
        r = max(1, int(rng.uniform(0.004, max_size_m) * dens))
        if kind == 0:
            ax2 = max(1, int(r * rng.uniform(0.3, 1.0)))
            cv2.ellipse(img8, (x, y), (r, ax2), float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.circle(img8, (x, y), r, col, int(rng.integers(1, 3)), cv2.LINE_AA)
        elif kind == 2:
            L = r * rng.uniform(1.5, 5.0)
            a = rng.uniform(0, np.pi)
            p2 = (int(x + L * math.cos(a)), int(y + L * math.sin(a)))
            cv2.line(img8, (x, y), p2, col, int(rng.integers(1, 4)), cv2.LINE_AA)
        else:
            s2 = max(1, int(r * rng.uniform(0.4, 1.0)))
            cv2.rectangle(img8, (x - r, y - s2), (x + r, y + s2), col, -1, cv2.LINE_AA)


def _poster(rng, ph: int, pw: int, dens: float) -> np.ndarray:
    """A colourful, busy, non-periodic rectangle (uint8 RGB)."""
    bg = _rand_colour(rng, sat=(0.2, 1.0), val=(0.3, 1.0))
    lum = _fractal(rng, ph, pw, rng.uniform(0.05, 0.25) * dens)
    img = bg[None, None, :] * (1.0 + 0.35 * lum[..., None])
    img += _coloured_noise(rng, ph, pw, 0.1 * dens, 0.25)
    img8 = _to_u8(img)
    area = ph * pw / dens ** 2
    for _ in range(int(rng.integers(4, 12) + 40 * area)):
        kind = rng.integers(0, 4)
        col = _rand_col255(rng, sat=(0.0, 1.0), val=(0.0, 1.0))
        x, y = int(rng.integers(0, pw)), int(rng.integers(0, ph))
        s = int(rng.uniform(0.01, 0.15) * dens) + 1
        if kind == 0:
            cv2.circle(img8, (x, y), s, col, -1 if rng.random() < 0.6 else int(rng.integers(1, 4)), cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img8, (x, y), (x + int(s * rng.uniform(0.5, 3)), y + s), col,
                          -1 if rng.random() < 0.5 else 2, cv2.LINE_AA)
        elif kind == 2:
            pts = rng.integers(-s, s + 1, size=(int(rng.integers(3, 7)), 2)) + np.array([x, y])
            cv2.fillPoly(img8, [pts.astype(np.int32)], col, cv2.LINE_AA)
        else:
            cv2.line(img8, (x, y), (int(rng.integers(0, pw)), int(rng.integers(0, ph))), col,
                     int(rng.integers(1, 4)), cv2.LINE_AA)
    # "text" lines
    for _ in range(int(rng.integers(0, 6))):
        y = int(rng.integers(0, ph))
        x = int(rng.integers(0, pw))
        col = _rand_col255(rng, sat=(0, 0.5), val=(0.0, 0.3))
        th = int(rng.integers(2, 5))
        while x < pw:
            L = int(rng.integers(3, 14))
            cv2.line(img8, (x, y), (x + L, y), col, th, cv2.LINE_AA)
            x += L + int(rng.integers(3, 8))
            if rng.random() < 0.1:
                break
    cv2.rectangle(img8, (0, 0), (pw - 1, ph - 1), _rand_col255(rng, val=(0, 0.5)), 2)
    return img8


def _fine_detail(rng, img: np.ndarray, dens: float, amp: float = 0.07):
    """Add per-texel + few-texel luminance noise (guarantees high frequencies)."""
    h, w = img.shape[:2]
    n = 0.6 * rng.standard_normal((h, w), dtype=np.float32) + 0.8 * _value_noise(rng, h, w, 2.5)
    img *= (1.0 + np.float32(amp) * n)[..., None]
    return img


def _tex_plaster(rng, h, w, dens):
    base = np.array(_hsv(rng.random(), rng.uniform(0.1, 0.35), rng.uniform(0.6, 0.85)), np.float32)
    lum = _fractal(rng, h, w, 0.6 * dens)
    img = base[None, None, :] * (1.0 + 0.22 * lum[..., None])
    img += _coloured_noise(rng, h, w, 0.5 * dens, 0.06)
    img = _fine_detail(rng, img, dens, 0.10)
    img8 = _to_u8(img)
    _scatter_marks(rng, img8, dens, int(h * w / dens ** 2 * 60))
    # posters / pictures / boards
    for _ in range(int(rng.integers(3, 8))):
        pw = int(rng.uniform(0.3, 1.3) * dens)
        ph = int(rng.uniform(0.3, 1.0) * dens)
        pw, ph = min(pw, w - 2), min(ph, h - 2)
        if pw < 8 or ph < 8:
            continue
        x = int(rng.integers(0, w - pw))
        y = int(rng.integers(0, h - ph))
        img8[y:y + ph, x:x + pw] = _poster(rng, ph, pw, dens)
    # a few long lines (cables, cracks, skirting)
    for _ in range(int(rng.integers(2, 6))):
        p1 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p2 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.line(img8, p1, p2, _rand_col255(rng, val=(0.05, 0.6)), int(rng.integers(1, 3)), cv2.LINE_AA)
    return img8


def _tex_planks(rng, h, w, dens, plank_w=(0.10, 0.22), seg_len=(0.5, 2.0), base=None,
                along_u=True, seams=True):
    """Wooden planks running along u (columns) if along_u else along v."""
    if not along_u:
        return np.ascontiguousarray(
            _tex_planks(rng, w, h, dens, plank_w, seg_len, base, True, seams).transpose(1, 0, 2))
    if base is None:
        base = np.array(_hsv(rng.uniform(0.04, 0.11), rng.uniform(0.4, 0.75), rng.uniform(0.35, 0.75)), np.float32)
    img = np.empty((h, w, 3), np.float32)
    # grain: noise stretched along the plank direction
    gw = max(2, w // 30 + 2)
    grain = cv2.resize(rng.standard_normal((h, gw), dtype=np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    grain2 = cv2.resize(rng.standard_normal((h // 3 + 2, gw * 3), dtype=np.float32), (w, h),
                        interpolation=cv2.INTER_CUBIC)
    lum = _fractal(rng, h, w, 0.3 * dens)
    y = 0
    seam_rows, seam_cols = [], []
    while y < h:
        ph = max(3, int(rng.uniform(*plank_w) * dens))
        x = -int(rng.uniform(0, seg_len[1]) * dens)
        while x < w:
            L = max(4, int(rng.uniform(*seg_len) * dens))
            x0, x1 = max(x, 0), min(x + L, w)
            tone = base * np.array(rng.uniform(0.75, 1.25, 3), np.float32) ** np.float32(0.4) * np.float32(rng.uniform(0.75, 1.25))
            img[y:y + ph, x0:x1] = tone
            if x1 < w:
                seam_cols.append((x1, y, y + ph))
            x += L
        seam_rows.append(y)
        y += ph
    img *= (1.0 + 0.18 * grain + 0.10 * grain2 + 0.12 * lum)[..., None]
    img = _fine_detail(rng, img, dens, 0.08)
    img8 = _to_u8(img)
    if seams:
        dark = _col255(base * 0.35)
        for r in seam_rows:
            cv2.line(img8, (0, r), (w - 1, r), dark, 1)
        for c, r0, r1 in seam_cols:
            cv2.line(img8, (c, r0), (c, r1), dark, 1)
    # knots
    for _ in range(int(h * w / dens ** 2 * 8)):
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        a = int(rng.uniform(0.01, 0.04) * dens) + 1
        cv2.ellipse(img8, (cx, cy), (a * 2, a), 0, 0, 360, _col255(base * rng.uniform(0.3, 0.6)), -1, cv2.LINE_AA)
    return img8


def _tex_floor(rng, h, w, dens):
    img8 = _tex_planks(rng, h, w, dens, along_u=bool(rng.random() < 0.5))
    # rugs / mats
    for _ in range(int(rng.integers(1, 3))):
        rw, rh = int(rng.uniform(0.8, 2.0) * dens), int(rng.uniform(0.6, 1.5) * dens)
        rw, rh = min(rw, w - 2), min(rh, h - 2)
        x, y = int(rng.integers(0, w - rw)), int(rng.integers(0, h - rh))
        img8[y:y + rh, x:x + rw] = _poster(rng, rh, rw, dens)
    _scatter_marks(rng, img8, dens, int(h * w / dens ** 2 * 30), 0.03)
    return img8


def _tex_ceiling(rng, h, w, dens):
    base = np.array(_hsv(rng.random(), rng.uniform(0.0, 0.12), rng.uniform(0.75, 0.9)), np.float32)
    lum = _fractal(rng, h, w, 0.4 * dens)
    img = base[None, None, :] * (1.0 + 0.18 * lum[..., None])
    img += _coloured_noise(rng, h, w, 0.4 * dens, 0.05)
    img = _fine_detail(rng, img, dens, 0.10)
    img8 = _to_u8(img)
    _scatter_marks(rng, img8, dens, int(h * w / dens ** 2 * 50))
    for _ in range(int(rng.integers(3, 7))):  # lamps, vents, panels
        pw, ph = int(rng.uniform(0.2, 1.0) * dens), int(rng.uniform(0.2, 0.8) * dens)
        x, y = int(rng.integers(0, w - pw)), int(rng.integers(0, h - ph))
        img8[y:y + ph, x:x + pw] = _poster(rng, ph, pw, dens)
    return img8


def _tex_painted(rng, h, w, dens, colour):
    lum = _fractal(rng, h, w, 0.3 * dens)
    img = colour[None, None, :] * (1.0 + 0.25 * lum[..., None])
    img += _coloured_noise(rng, h, w, 0.2 * dens, 0.08)
    img = _fine_detail(rng, img, dens, 0.10)
    img8 = _to_u8(img)
    # doors / drawers with handles
    nd = int(rng.integers(1, 4))
    for i in range(nd):
        x0 = int(w * i / nd) + 4
        x1 = int(w * (i + 1) / nd) - 4
        if x1 - x0 < 6 or h < 12:
            continue
        cv2.rectangle(img8, (x0, 4), (x1, h - 5), _col255(colour * 0.4), 2, cv2.LINE_AA)
        hx, hy = (x0 + x1) // 2, int(h * rng.uniform(0.3, 0.7))
        cv2.rectangle(img8, (hx - 4, hy - 10), (hx + 4, hy + 10), _rand_col255(rng, sat=(0, 0.3)), -1, cv2.LINE_AA)
    _scatter_marks(rng, img8, dens, int(h * w / dens ** 2 * 80) + 10)
    for _ in range(int(rng.integers(0, 3))):  # stickers / labels
        pw, ph = int(rng.uniform(0.08, 0.3) * dens), int(rng.uniform(0.06, 0.25) * dens)
        if pw >= w - 2 or ph >= h - 2:
            continue
        x, y = int(rng.integers(0, w - pw)), int(rng.integers(0, h - ph))
        img8[y:y + ph, x:x + pw] = _poster(rng, ph, pw, dens)
    return img8


def _tex_fabric(rng, h, w, dens, colour):
    lum = _fractal(rng, h, w, 0.15 * dens)
    img = colour[None, None, :] * (1.0 + 0.3 * lum[..., None])
    img += _coloured_noise(rng, h, w, 0.1 * dens, 0.12)
    img = _fine_detail(rng, img, dens, 0.14)
    img8 = _to_u8(img)
    _scatter_marks(rng, img8, dens, int(h * w / dens ** 2 * 150) + 10, 0.06)
    return img8


def _box_face_texture(rng, kind, h, w, dens, material):
    if kind in ("table", "crate"):
        img8 = _tex_planks(rng, h, w, dens, plank_w=(0.08, 0.18) if kind == "crate" else (0.12, 0.3),
                           seg_len=(0.3, 1.2), base=material * np.float32(rng.uniform(0.85, 1.15)),
                           along_u=bool(rng.random() < 0.7))
        _scatter_marks(rng, img8, dens, int(h * w / dens ** 2 * 60) + 5)
        if kind == "crate" and min(h, w) > 30 and rng.random() < 0.8:  # stencil label
            ph, pw = int(h * rng.uniform(0.2, 0.5)), int(w * rng.uniform(0.3, 0.7))
            x, y = int(rng.integers(0, w - pw)), int(rng.integers(0, h - ph))
            img8[y:y + ph, x:x + pw] = _poster(rng, ph, pw, dens)
        return img8
    if kind == "sofa":
        return _tex_fabric(rng, h, w, dens, material)
    return _tex_painted(rng, h, w, dens, material)


# ----------------------------------------------------------------------------
# Scene construction
# ----------------------------------------------------------------------------
_BOX_KINDS = {
    # kind: (width along wall, depth from wall, height) ranges in metres
    "table": ((0.8, 1.6), (0.6, 0.9), (0.70, 0.80)),
    "cabinet": ((0.5, 1.2), (0.4, 0.6), (1.1, 2.1)),
    "shelf": ((0.7, 1.3), (0.3, 0.45), (1.5, 2.0)),
    "crate": ((0.4, 0.8), (0.4, 0.8), (0.35, 0.8)),
    "sofa": ((1.4, 2.0), (0.7, 0.9), (0.40, 0.55)),
    "desk": ((1.0, 1.6), (0.6, 0.8), (0.72, 0.78)),
}


def _place_boxes(rng: np.random.Generator):
    """6-8 boxes standing on the floor: first one against each wall (mostly tall
    cabinets / shelves), then 2-4 free-standing pieces, each beside a different
    side of the camera's keep-out zone (CAMERA_CLEARANCE + 0-0.3 m from the
    camera region), so there is near and far 3D structure in most viewing
    directions.  Boxes are >= 5 cm apart and >= CAMERA_CLEARANCE
    (horizontally) from the camera region."""
    n_free = int(rng.integers(2, 5))
    kinds = list(_BOX_KINDS)
    tall_kinds = ["cabinet", "shelf"]
    free_kinds = ["table", "crate", "desk", "sofa", "crate", "cabinet", "shelf"]
    keep_lo = CAMERA_REGION_MIN[:2] - CAMERA_CLEARANCE
    keep_hi = CAMERA_REGION_MAX[:2] + CAMERA_CLEARANCE
    walls = [int(w) for w in rng.permutation(4)]
    sides = [int(w) for w in rng.permutation(4)][:n_free]
    plan = [("wall", w) for w in walls] + [("free", sd) for sd in sides]
    boxes, labels = [], []
    for where, which in plan:
        for _ in range(200):
            if where == "wall":
                pool = tall_kinds if rng.random() < 0.75 else kinds
            else:
                pool = free_kinds
            kind = pool[int(rng.integers(0, len(pool)))]
            (w0, w1), (d0, d1), (h0, h1) = _BOX_KINDS[kind]
            bw, bd, bh = rng.uniform(w0, w1), rng.uniform(d0, d1), rng.uniform(h0, h1)
            lo = np.zeros(3)
            hi = np.zeros(3)
            if where == "free":
                ax = which // 2                    # 0: beside the zone in x, 1: in y
                ext = np.array([bd, bw]) if ax == 0 else np.array([bw, bd])
                g = rng.uniform(0.0, 0.3)
                if which % 2 == 0:
                    lo[ax] = keep_lo[ax] - g - ext[ax]
                else:
                    lo[ax] = keep_hi[ax] + g
                o_ = 1 - ax
                lo[o_] = rng.uniform(keep_lo[o_] - 0.5 * ext[o_], keep_hi[o_] - 0.5 * ext[o_])
                lo[:2] = np.clip(lo[:2], 0.1, ROOM_MAX[:2] - 0.1 - ext)
                hi[:2] = lo[:2] + ext
            else:
                wall = which                          # 0: x=0, 1: x=max, 2: y=0, 3: y=max
                gap = rng.uniform(0.0, 0.25) if rng.random() < 0.6 else 0.0
                along = 1 if wall < 2 else 0          # axis running along the wall
                across = 1 - along
                s0 = rng.uniform(0.0, ROOM_MAX[along] - bw)
                lo[along], hi[along] = s0, s0 + bw
                if wall % 2 == 0:
                    lo[across], hi[across] = gap, gap + bd
                else:
                    hi[across] = ROOM_MAX[across] - gap
                    lo[across] = hi[across] - bd
            lo[2], hi[2] = 0.0, bh
            if np.all(lo[:2] < keep_hi) and np.all(keep_lo < hi[:2]):
                continue   # too close to where the camera goes
            if any(np.all(lo[:2] < b[1][:2] + 0.05) and np.all(b[0][:2] < hi[:2] + 0.05) for b in boxes):
                continue   # overlaps / touches another box
            boxes.append((lo, hi))
            labels.append(kind)
            break
    return np.array([[lo, hi] for lo, hi in boxes], np.float64).reshape(-1, 2, 3), tuple(labels)


def _bake_lighting(img8: np.ndarray, origin_w: np.ndarray, u_dir: np.ndarray, v_dir: np.ndarray,
                   normal: np.ndarray, dens: float) -> np.ndarray:
    """Multiply a face texture by view-independent Lambertian lighting.

    Lighting = ambient + directional (window-like) + point lamp near the
    ceiling, all Lambertian, no shadows; computed on a coarse grid and
    interpolated (it is smooth).
    """
    h, w = img8.shape[:2]
    sh, sw = max(2, h // 16 + 2), max(2, w // 16 + 2)
    cu = (np.arange(sw) + 0.5) * (w / sw)
    cv = (np.arange(sh) + 0.5) * (h / sh)
    P = (origin_w[None, None, :] + (cu[None, :, None] * u_dir[None, None, :]
                                    + cv[:, None, None] * v_dir[None, None, :]) / dens)
    ldir = np.array([0.45, -0.35, 0.82])
    ldir /= np.linalg.norm(ldir)
    shade = 0.58 + 0.22 * max(0.0, float(normal @ ldir))
    lamp = np.array([3.0, 3.5, 2.7])
    dvec = lamp[None, None, :] - P
    dist = np.linalg.norm(dvec, axis=-1)
    cosang = np.clip((dvec @ normal) / dist, 0.0, None)
    shade = shade + 0.9 * cosang / (1.0 + (dist / 2.0) ** 2)
    shade = np.clip(shade, 0.3, 1.25).astype(np.float32)
    shade = cv2.resize(shade, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.clip(img8.astype(np.float32) * shade[..., None] + 0.5, 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=4)
def make_scene(seed: int = 0) -> Scene:
    """Build the textured room for ``seed`` (deterministic; cached, read-only).

    A closed box room 6 m (x) x 7 m (y) x 3 m (z, height), Z up, floor at
    z = 0, plus 4-8 axis-aligned furniture boxes (tables, desks, cabinets,
    shelves, crates, sofas) standing on the floor against / near the walls, so
    that from the camera region depth varies between about 1 and 5 m.  Every
    face gets its own non-periodic, high-frequency-rich texture at
    ``TEXELS_PER_METRE`` (2 texels per cm) with ``NUM_MIP_LEVELS`` mip levels.
    Takes about a second; results are cached per seed (the returned arrays
    are read-only, so sharing is safe).
    """
    rng = np.random.default_rng([int(seed), 0x5CE7E])
    dens = float(TEXELS_PER_METRE)
    boxes, kinds = _place_boxes(rng)

    # --- face geometry ----------------------------------------------------
    face_axis, face_plane, face_normal, face_uv, face_origin, face_size, face_kind = [], [], [], [], [], [], []
    for a in range(3):
        for side in range(2):
            uv = [k for k in range(3) if k != a]
            n = np.zeros(3)
            n[a] = 1.0 if side == 0 else -1.0      # room normals point inwards
            face_axis.append(a)
            face_plane.append(ROOM_MIN[a] if side == 0 else ROOM_MAX[a])
            face_normal.append(n)
            face_uv.append(uv)
            face_origin.append([ROOM_MIN[uv[0]], ROOM_MIN[uv[1]]])
            face_size.append([ROOM_MAX[uv[0]] - ROOM_MIN[uv[0]], ROOM_MAX[uv[1]] - ROOM_MIN[uv[1]]])
            face_kind.append(("room", "floor" if (a == 2 and side == 0) else
                              "ceiling" if a == 2 else "wall"))
    for m in range(boxes.shape[0]):
        lo, hi = boxes[m]
        for a in range(3):
            for side in range(2):
                uv = [k for k in range(3) if k != a]
                n = np.zeros(3)
                n[a] = -1.0 if side == 0 else 1.0  # box normals point outwards
                face_axis.append(a)
                face_plane.append(lo[a] if side == 0 else hi[a])
                face_normal.append(n)
                face_uv.append(uv)
                face_origin.append([lo[uv[0]], lo[uv[1]]])
                face_size.append([hi[uv[0]] - lo[uv[0]], hi[uv[1]] - lo[uv[1]]])
                face_kind.append(("box", m))

    # --- textures + mip pyramids, packed into one atlas --------------------
    box_material = []
    for m, kind in enumerate(kinds):
        if kind in ("table", "desk") and rng.random() < 0.5:
            kinds_m = "table"
        else:
            kinds_m = kind
        if kinds_m in ("table", "crate"):
            mat = np.array(_hsv(rng.uniform(0.03, 0.12), rng.uniform(0.35, 0.8), rng.uniform(0.4, 0.85)), np.float32)
        else:
            mat = _rand_colour(rng, sat=(0.2, 0.8), val=(0.35, 0.85))
        box_material.append((kinds_m, mat))

    F = len(face_axis)
    Lv = NUM_MIP_LEVELS
    level_shape = np.zeros((F, Lv, 2), np.int64)
    level_offset = np.zeros((F, Lv), np.int64)
    chunks = []
    total = 0
    for f in range(F):
        w = max(2, int(round(face_size[f][0] * dens)))
        h = max(2, int(round(face_size[f][1] * dens)))
        frng = np.random.default_rng([int(seed), 0x7E1, f])
        kind = face_kind[f]
        if kind[0] == "room":
            if kind[1] == "floor":
                img8 = _tex_floor(frng, h, w, dens)
            elif kind[1] == "ceiling":
                img8 = _tex_ceiling(frng, h, w, dens)
            else:
                img8 = _tex_plaster(frng, h, w, dens)
        else:
            bkind, mat = box_material[kind[1]]
            if face_axis[f] == 2 and bkind in ("cabinet", "shelf", "sofa", "crate"):
                # tops: plain-ish painted / wood surfaces still full of detail
                img8 = _tex_painted(frng, h, w, dens, mat * np.float32(1.1)) if bkind != "crate" \
                    else _box_face_texture(frng, bkind, h, w, dens, mat)
            else:
                img8 = _box_face_texture(frng, bkind, h, w, dens, mat)
        uv = face_uv[f]
        u_dir = np.eye(3)[uv[0]]
        v_dir = np.eye(3)[uv[1]]
        origin_w = np.zeros(3)
        origin_w[face_axis[f]] = face_plane[f]
        origin_w[uv[0]] = face_origin[f][0]
        origin_w[uv[1]] = face_origin[f][1]
        img8 = _bake_lighting(img8, origin_w, u_dir, v_dir, np.asarray(face_normal[f]), dens)
        lvl = img8
        for l in range(Lv):
            hh, ww = lvl.shape[:2]
            # pad 1 texel top/left and 2 bottom/right (edge replicate) so the
            # renderer can read bilinear neighbours without per-sample clamps
            pad = cv2.copyMakeBorder(lvl, 1, 2, 1, 2, cv2.BORDER_REPLICATE)
            rgba = np.empty((hh + 3, ww + 3, 4), np.uint8)
            rgba[..., :3] = pad
            rgba[..., 3] = 255
            chunks.append(rgba.reshape(-1).view(np.uint32))
            level_shape[f, l] = (hh, ww)
            level_offset[f, l] = total
            total += (hh + 3) * (ww + 3)
            if l + 1 < Lv:
                lvl = cv2.pyrDown(lvl, dstsize=((ww + 1) // 2, (hh + 1) // 2))
                lvl = lvl.reshape((hh + 1) // 2, (ww + 1) // 2, 3)
    atlas = np.concatenate(chunks)

    def ro(x, dtype=None):
        x = np.array(x, dtype=dtype)
        x.setflags(write=False)
        return x

    boxes.setflags(write=False)
    return Scene(
        seed=int(seed),
        room_min=ro(ROOM_MIN, np.float64),
        room_max=ro(ROOM_MAX, np.float64),
        boxes=boxes,
        box_kinds=kinds,
        texel_density=dens,
        face_axis=ro(face_axis, np.int64),
        face_plane=ro(face_plane, np.float64),
        face_normal=ro(face_normal, np.float64),
        face_uv_axes=ro(face_uv, np.int64),
        face_origin=ro(face_origin, np.float64),
        face_size=ro(face_size, np.float64),
        level_shape=ro(level_shape),
        level_offset=ro(level_offset),
        atlas=ro(atlas),
    )


# ----------------------------------------------------------------------------
# Intrinsics, poses
# ----------------------------------------------------------------------------
def default_intrinsics(width: int = 640, height: int = 480) -> np.ndarray:
    """3x3 float64 pinhole K: fx = 0.90625 * width, fy = fx + 0.1 % (slightly
    non-square), cx = (width - 1) / 2 + 0.3, cy = (height - 1) / 2 - 0.2 (so
    580.0 / 580.58 / 319.8 / 239.3 at 640x480).  Deliberately not a
    "round" principal point, so half-pixel convention errors show up in tests.
    """
    fx = 0.90625 * width
    fy = fx * 1.001
    return np.array([[fx, 0.0, (width - 1) / 2.0 + 0.3],
                     [0.0, fy, (height - 1) / 2.0 - 0.2],
                     [0.0, 0.0, 1.0]], np.float64)


def relative_pose(T_wi: np.ndarray, T_wj: np.ndarray):
    """Relative pose of frame i to frame j.

    Returns ``(R, t)`` (3x3, (3,) float64) with ``X_j = R @ X_i + t``, taken
    from ``inv(T_wj) @ T_wi`` (both 4x4 camera-to-world).
    """
    T_wi = np.asarray(T_wi, np.float64)
    T_wj = np.asarray(T_wj, np.float64)
    Rj, tj = T_wj[:3, :3], T_wj[:3, 3]
    Ri, ti = T_wi[:3, :3], T_wi[:3, 3]
    R = Rj.T @ Ri
    t = Rj.T @ (ti - tj)
    return R, t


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
    R0 = np.stack([np.stack([s, z, c], -1),
                   np.stack([-c, z, s], -1),
                   np.stack([z, z - 1.0, z], -1)], -2)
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
        return self.c0 + self.c1 * tau + np.sum(
            self.A * np.sin(tau[..., None] * self.w + self.p), axis=-1)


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
        arc_steps = speed_fn(tau)                       # (len-1,)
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


def handheld_trajectory(num_frames: int, seed: int = 0, rot_deg_per_frame: float = 0.23,
                        trans_m_per_frame: float = 0.005) -> np.ndarray:
    """Smooth random handheld-like camera trajectory inside the room.

    Returns ``(num_frames, 4, 4)`` float64 camera-to-world poses ``T_wc``.

    Models a 30 Hz handheld indoor video: the camera centre wanders smoothly
    (sum of incommensurate sinusoids with random phases, i.e. a bounded
    Lissajous-like curve) inside ``CAMERA_REGION_MIN .. CAMERA_REGION_MAX``
    (x 2.5-3.5, y 2.8-4.2, z 1.26-1.54 m), so it stays in the room for
    any length and is always > 2.5 m from the walls and >= 1 m
    (horizontally) from the furniture of any scene.  Orientation: looking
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
        s = np.linalg.norm(np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                                     rel[:, 1, 0] - rel[:, 0, 1]], -1), axis=-1) / 2.0
        return np.arctan2(s, c)

    centre = (CAMERA_REGION_MIN + CAMERA_REGION_MAX) / 2.0
    half = (CAMERA_REGION_MAX - CAMERA_REGION_MIN) / 2.0
    pos_f = []
    for a, (shares, fmin, fmax) in enumerate([([0.55, 0.3, 0.15], 1.0, 5.0),
                                             ([0.55, 0.3, 0.15], 1.0, 5.0),
                                             ([0.6, 0.4], 1.5, 6.0)]):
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


# ----------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------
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
    kf = np.maximum(np.abs(scene.face_plane - o[fax]), 1e-6)          # plane distances
    pix_norm = footprint_px / min(K[0, 0], K[1, 1])
    # rho^2 = (t^2 |d| dens pix_norm / k_f)^2 : squared level-0 texels per pixel (upper bound)
    coef2 = ((dens * pix_norm / kf) ** 2).astype(_F32)
    scale = 2.0 ** -np.arange(Lv)                                        # (L,)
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
    return dict(fax=fax.astype(np.int8), coef2=coef2, A=A, Bx=Bx, By=By, Xmax=Xmax, Ymax=Ymax,
                ws=ws, off=off, Lv=Lv)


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
        c00 += c01          # top row
        c11 -= c10
        c11 *= wx
        c10 += c11          # bottom row
        c10 -= c00
        c10 *= wy
        c00 += c10          # bilinear
        if dl == 0:
            out = c00
            out *= (_F32(1.0) - fr)
        else:
            c00 *= fr
            out += c00
    return out


def render_frame(scene: Scene, T_wc: np.ndarray, K: np.ndarray, width: int, height: int,
                 supersample: int = 2, lod_bias: float = 0.0):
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
        col = _shade_block(scene, tab, o, t[sl].reshape(-1), face[sl].reshape(-1),
                           [dk[sl].reshape(-1) for dk in d], dn2_full[sl].reshape(-1), lod_bias)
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
        depth = t[S // 2::S, S // 2::S]
    else:
        depth, _, _ = _cast(scene, T_wc, K, np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return rgb, np.ascontiguousarray(depth, dtype=np.float32)


# ----------------------------------------------------------------------------
# Sequence writer (7-Scenes layout)
# ----------------------------------------------------------------------------
def render_sequence(out_dir, num_frames: int = 60, width: int = 640, height: int = 480, seed: int = 0,
                    rot_deg_per_frame: float = 0.23, trans_m_per_frame: float = 0.005,
                    grayscale: bool = False, image_ext: str = ".png", supersample: int = 2,
                    progress: Optional[Callable[[int, int], None]] = None, every: int = 1) -> dict:
    """Render a handheld sequence to ``out_dir`` in the 7-Scenes layout.

    Files (frame index i zero-padded to 6 digits):

    * ``frame-%06d.color<image_ext>``: the image (RGB written with cv2, i.e.
      as a BGR file, so ``cv2.imread`` gives BGR); single-channel if
      ``grayscale``.  ``image_ext`` is e.g. ".png" or ".jpg".
    * ``frame-%06d.depth.png``: uint16 z-depth in millimetres (rounded), 0 =
      invalid (never produced here; values above 65.535 m would be 0).
    * ``frame-%06d.pose.txt``: 4x4 camera-to-world ``T_wc``, "%.12e" values,
      whitespace separated, one row per line.
    * ``camera-intrinsics.txt``: the 3x3 K, same format.

    ``make_scene(seed)`` and ``handheld_trajectory(num_frames, seed, ...)``
    are used; K is ``default_intrinsics(width, height)``.  ``progress``, if
    given, is called as ``progress(i, num_frames)`` after frame i (0-based)
    is written.  ``every`` > 1 renders only frames 0, every, 2 * every, ... (keeping their
    indices in the names): what a pipeline run with ``--every`` reads of the full sequence.
    Creates ``out_dir`` (and parents) if needed.

    Returns ``{"K": (3, 3) float64, "poses": (N, 4, 4) float64, "out_dir": str}``.
    """
    out = os.fspath(out_dir)
    os.makedirs(out, exist_ok=True)
    scene = make_scene(seed)
    K = default_intrinsics(width, height)
    poses = handheld_trajectory(num_frames, seed, rot_deg_per_frame, trans_m_per_frame)
    np.savetxt(os.path.join(out, "camera-intrinsics.txt"), K, fmt="%.12e")
    ext = image_ext if image_ext.startswith(".") else "." + image_ext
    for i in range(0, poses.shape[0], max(int(every), 1)):
        rgb, depth = render_frame(scene, poses[i], K, width, height, supersample)
        stem = os.path.join(out, "frame-%06d" % i)
        if grayscale:
            img = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        else:
            img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(stem + ".color" + ext, img):
            raise IOError(f"could not write {stem}.color{ext}")
        dmm = np.round(depth.astype(np.float64) * 1000.0)
        dmm[~np.isfinite(dmm) | (dmm <= 0) | (dmm > 65535)] = 0
        if not cv2.imwrite(stem + ".depth.png", dmm.astype(np.uint16)):
            raise IOError(f"could not write {stem}.depth.png")
        np.savetxt(stem + ".pose.txt", poses[i], fmt="%.12e")
        if progress is not None:
            progress(i, poses.shape[0])
    return {"K": K, "poses": poses, "out_dir": out}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m weakrect.synthetic",
                                description="Render a synthetic handheld indoor sequence (7-Scenes layout).")
    p.add_argument("out_dir")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--supersample", type=int, default=2)
    p.add_argument("--grayscale", action="store_true")
    a = p.parse_args(argv)
    t0 = time.time()

    def prog(i, n):
        if (i + 1) % 10 == 0 or i + 1 == n:
            print(f"\r{i + 1}/{n} frames", end="", file=sys.stderr, flush=True)

    res = render_sequence(a.out_dir, a.frames, a.width, a.height, a.seed, grayscale=a.grayscale,
                          supersample=a.supersample, progress=prog)
    print(f"\nwrote {a.frames} frames to {res['out_dir']} in {time.time() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
