"""Drawing primitives with numpy and OpenCV only (no torch, no client types): the projection, box
corners, colours, boxes, axes and keypoints that ``crt6d show`` (ground truth) and the client's pose
overlays (:mod:`crt6d.client.overlay`) both draw with.

It lives in the model package, whose root imports nothing heavy, so the data tools need nothing from
the client and the client (which must import without torch) can use it as well.

Conventions (docs/architecture.md#conventions): images are OpenCV BGR uint8 arrays; camera = OpenCV
(x right, y down, z forward) with pixel centres at integer coordinates, so a model point ``p`` lands at
``uv = (K (R p + t))[:2] / z`` -- the same as ``cv2.projectPoints`` with zero distortion. Lines are
drawn with 4 fractional bits (``shift=4``) so sub-pixel projections are not rounded to the pixel grid.

Box corners are ``bbox_min + bits * bbox_size`` with corner ``i`` taking bits ``(i>>2&1, i>>1&1, i&1)``
for (x, y, z); :data:`BOX_EDGES` joins corners that differ in exactly one bit. Axes: x red, y green,
z blue, from the model origin.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["BOX_EDGES", "AXIS_COLORS", "box_corners", "project", "color_for", "draw_box", "draw_axes",
           "draw_keypoints"]


def box_corners(bbox_min: Sequence[float], bbox_size: Sequence[float]) -> np.ndarray:
    """(8, 3) model-frame corners of the box ``[bbox_min, bbox_min + bbox_size]`` (mm); corner i has
    bits (x, y, z) = (i >> 2 & 1, i >> 1 & 1, i & 1) of min/max. The one corner order of the project."""
    bits = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=np.float64)
    return np.asarray(bbox_min, dtype=np.float64) + bits * np.asarray(bbox_size, dtype=np.float64)


BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, i | bit) for i in range(8) for bit in (4, 2, 1) if not i & bit
)

_SHIFT = 4
_SCALE = 1 << _SHIFT

# BGR
AXIS_COLORS = ((0, 0, 255), (0, 200, 0), (255, 64, 0))
_PALETTE = (
    (255, 170, 0), (0, 200, 255), (180, 0, 255), (0, 255, 120), (255, 60, 160), (60, 255, 255),
    (0, 140, 255), (255, 255, 0), (140, 255, 0), (255, 100, 100),
)  # fmt: skip


def color_for(obj_id: int) -> tuple[int, int, int]:
    """A stable BGR colour per object id."""
    return _PALETTE[int(obj_id) % len(_PALETTE)]


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project model points (N, 3) mm with pose (R, t) and intrinsics K -> (uv (N, 2) px, z (N,) mm)."""
    cam = np.asarray(points, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)  # [N,3]
    z = cam[:, 2]
    uvw = cam @ np.asarray(K, np.float64).T  # [N,3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def _pt(uv: np.ndarray) -> tuple[int, int]:
    return int(round(float(uv[0]) * _SCALE)), int(round(float(uv[1]) * _SCALE))


def _line(img: np.ndarray, a: np.ndarray, b: np.ndarray, color, thickness: int) -> None:
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return
    # keep fixed-point coordinates inside int32 for points far outside the image
    lim = 1e5
    if np.any(np.abs(a) > lim) or np.any(np.abs(b) > lim):
        return
    cv2.line(img, _pt(a), _pt(b), color, thickness, cv2.LINE_AA, _SHIFT)


def draw_box(
    img: np.ndarray, uv: np.ndarray, color, thickness: int = 2, z: np.ndarray | None = None
) -> np.ndarray:
    """Draw the 12 edges of a projected box (``uv`` (8, 2) in :func:`box_corners` order) in place.
    Edges with a corner behind the camera (``z <= 0``) are skipped."""
    for i, j in BOX_EDGES:
        if z is not None and (z[i] <= 0 or z[j] <= 0):
            continue
        _line(img, uv[i], uv[j], color, thickness)
    return img


def draw_axes(
    img: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, length: float, thickness: int = 2,
    colors: Sequence[tuple[int, int, int]] = AXIS_COLORS,
) -> np.ndarray:  # fmt: skip
    """Draw the model x/y/z axes (``length`` mm) from the model origin, in place."""
    pts = np.vstack([np.zeros(3), np.eye(3) * length])
    uv, z = project(pts, R, t, K)
    if z[0] <= 0:
        return img
    for k in range(3):
        if z[k + 1] > 0:
            _line(img, uv[0], uv[k + 1], colors[k], thickness)
    return img


def draw_keypoints(img: np.ndarray, keypoints: np.ndarray, color, radius: int = 2) -> np.ndarray:
    """Draw (K, 2) image keypoints as small filled circles, in place."""
    for p in np.asarray(keypoints, np.float64).reshape(-1, 2):
        if np.all(np.isfinite(p)) and np.all(np.abs(p) < 1e5):
            cv2.circle(img, _pt(p), radius * _SCALE, color, -1, cv2.LINE_AA, _SHIFT)
    return img
