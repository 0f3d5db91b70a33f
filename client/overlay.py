"""Pose overlays with OpenCV only (no torch): 3D bounding boxes, axes, keypoints, per-iteration traces.
The primitives (projection, box corners, colours, lines) are :mod:`crt6d.model.draw`, shared with
``crt6d show``; this module draws the client's responses with them.

Conventions: images are OpenCV BGR uint8 arrays; camera = OpenCV (x right, y down, z forward) with pixel
centres at integer coordinates, so a model point ``p`` lands at ``uv = (K (R p + t))[:2] / z`` -- the
same as ``cv2.projectPoints`` with zero distortion. Lines are drawn with 4 fractional bits
(``shift=4``) so sub-pixel projections are not rounded to the pixel grid before drawing.

Box corners are ``bbox_min + bits * bbox_size`` with corner ``i`` taking bits ``(i>>2&1, i>>1&1, i&1)``
for (x, y, z); :data:`BOX_EDGES` joins corners that differ in exactly one bit. Axes: x red, y green,
z blue, from the model origin, half the object's diameter long.

Traces: every returned iteration is drawn, earlier iterations fainter (alpha grows linearly from
``trace_alpha_min`` for iteration 0 to 1 for the final pose) and thinner.
"""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import cv2
import numpy as np

from crt6d.model.draw import (  # noqa: F401  (re-exported: the primitives are part of the overlay API)
    _SHIFT,
    BOX_EDGES,
    _pt,
    box_corners,
    color_for,
    draw_axes,
    draw_box,
    draw_keypoints,
    project,
)

from .types import Camera, EstimateResponse, ObjectInfo, PoseResult

__all__ = [
    "BOX_EDGES",
    "box_corners",
    "project",
    "color_for",
    "draw_box",
    "draw_axes",
    "draw_keypoints",
    "draw_pose",
    "draw_response",
]

def _blend(dst: np.ndarray, layer: np.ndarray, mask: np.ndarray, alpha: float) -> None:
    if alpha >= 1.0:
        dst[mask] = layer[mask]
    else:
        dst[mask] = (alpha * layer[mask] + (1.0 - alpha) * dst[mask]).round().astype(np.uint8)


def _draw_one(
    layer: np.ndarray, R, t, K, obj: ObjectInfo | None, color, thickness: int, axes: bool,
    keypoints: np.ndarray | None, default_axis_mm: float,
) -> None:  # fmt: skip
    if obj is not None:
        uv, z = project(box_corners(obj.bbox_min, obj.bbox_size), R, t, K)
        draw_box(layer, uv, color, thickness, z)
    if axes:
        length = 0.5 * obj.diameter if obj is not None and obj.diameter > 0 else default_axis_mm
        draw_axes(layer, R, t, K, length, thickness)
    if keypoints is not None:
        draw_keypoints(layer, keypoints, color, radius=max(1, thickness))


def draw_pose(
    img: np.ndarray,
    pose: PoseResult,
    K: np.ndarray,
    obj: ObjectInfo | None = None,
    *,
    color: tuple[int, int, int] | None = None,
    thickness: int = 2,
    axes: bool = True,
    keypoints: bool = True,
    trace: bool = True,
    label: bool = True,
    bbox_2d: bool = False,
    trace_alpha_min: float = 0.2,
    default_axis_mm: float = 50.0,
) -> np.ndarray:
    """Draw one pose result onto ``img`` (BGR uint8) in place and return it.

    The final pose is drawn opaque: the 3D box (needs ``obj`` for its extents), axes and, when the
    response carries them, the final iteration's keypoints. With ``trace`` every earlier iteration of
    ``pose.trace`` is drawn first, fainter and thinner. ``label`` writes ``name #id score`` above the
    detection box, and ``T<track id>`` for a tracked pose; ``bbox_2d`` also draws the detection box.
    """
    K = np.asarray(K, np.float64)
    color = color_for(pose.obj_id) if color is None else color
    steps = list(pose.trace) if trace else []
    final_kp = steps[-1].keypoints if steps and keypoints else None
    earlier = steps[:-1] if steps else []
    n = len(steps)
    for i, step in enumerate(earlier):
        alpha = trace_alpha_min + (1.0 - trace_alpha_min) * i / max(1, n - 1)
        layer = np.zeros_like(img)
        _draw_one(
            layer, step.R, step.t, K, obj, color, max(1, thickness - 1), axes,
            step.keypoints if keypoints else None, default_axis_mm,
        )  # fmt: skip
        _blend(img, layer, layer.any(axis=2), alpha)
    _draw_one(img, pose.R, pose.t, K, obj, color, thickness, axes, final_kp, default_axis_mm)
    x, y, w, h = pose.bbox
    if bbox_2d:
        cv2.rectangle(img, _pt((x, y)), _pt((x + w, y + h)), color, 1, cv2.LINE_AA, _SHIFT)
    if label:
        name = obj.name if obj is not None and obj.name else "obj"
        conf = getattr(pose, "confidence", None)  # the pose's own confidence, else the detector's score
        text = f"{name} #{pose.obj_id} " + (f"p={conf:.2f}" if conf is not None else f"{pose.score:.2f}")
        if getattr(pose, "track_id", 0):
            text += f" T{pose.track_id}"
        org = (int(round(x)), max(12, int(round(y)) - 4))
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    return img


def draw_response(
    img_bgr: np.ndarray,
    response: EstimateResponse | Iterable[PoseResult],
    camera: Camera | np.ndarray,
    objects: Mapping[int, ObjectInfo] | None = None,
    **kwargs,
) -> np.ndarray:
    """A copy of ``img_bgr`` with every pose of ``response`` drawn (see :func:`draw_pose` for kwargs).
    ``objects`` maps obj_id -> :class:`ObjectInfo` (``client.list_objects().by_id()``); objects absent
    from it get axes only (no extents to draw a box from)."""
    out = np.ascontiguousarray(img_bgr).copy()
    if out.ndim == 2:
        out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
    K = camera.K if isinstance(camera, Camera) else np.asarray(camera, np.float64)
    poses = response.poses if isinstance(response, EstimateResponse) else tuple(response)
    objects = objects or {}
    for pose in poses:
        draw_pose(out, pose, K, objects.get(pose.obj_id), **kwargs)
    return out
