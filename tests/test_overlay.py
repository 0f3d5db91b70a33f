"""Overlays draw where the projection says: drawn pixels vs cv2.projectPoints of the box corners."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from crt6d.client.overlay import BOX_EDGES, box_corners, draw_pose, draw_response, project
from crt6d.client.types import Camera, EstimateResponse, ObjectInfo, PoseResult, TraceStep

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
OBJ = ObjectInfo(obj_id=5, name="can", diameter=180.0, bbox_min=[-50, -40, -30], bbox_size=[100, 80, 60])


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))
    return R


def _pose(R, t, trace=()) -> PoseResult:
    return PoseResult(obj_id=5, bbox=(250, 170, 150, 140), R=R, t=t, score=0.9, iterations_run=3, trace=trace)


def _cv2_corners(R, t) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(R)
    uv, _ = cv2.projectPoints(box_corners(OBJ.bbox_min, OBJ.bbox_size), rvec, np.asarray(t, float), K, None)
    return uv.reshape(-1, 2)


def _dist_to_segments(pts: np.ndarray, segs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    best = np.full(len(pts), np.inf)
    for a, b in segs:
        ab = b - a
        s = np.clip(((pts - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
        d = np.linalg.norm(pts - (a + s[:, None] * ab), axis=1)
        best = np.minimum(best, d)
    return best


@pytest.mark.parametrize(
    "R,t",
    [
        (_rot(0.3, -0.5, 0.2), [15.0, -10.0, 700.0]),
        (_rot(2.0, 0.4, -1.1), [-40.0, 25.0, 520.0]),
        (np.eye(3), [0.3, 0.7, 900.0]),  # sub-pixel offsets
    ],
)
def test_box_is_drawn_where_cv2_projects_it(R, t):
    img = np.zeros((480, 640, 3), np.uint8)
    draw_pose(img, _pose(R, t), K, OBJ, color=(255, 255, 255), thickness=1, axes=False, label=False)
    corners = _cv2_corners(R, t)
    # our own projection agrees with OpenCV's
    uv, z = project(box_corners(OBJ.bbox_min, OBJ.bbox_size), R, t, K)
    np.testing.assert_allclose(uv, corners, atol=1e-6)
    assert np.all(z > 0)

    ys, xs = np.nonzero(img.max(axis=2) > 60)
    drawn = np.stack([xs, ys], axis=1).astype(np.float64)
    assert len(drawn) > 100
    segs = [(corners[i], corners[j]) for i, j in BOX_EDGES]
    # every drawn pixel lies on a projected edge (anti-aliasing spreads a 1-px line over ~1.5 px)
    assert _dist_to_segments(drawn, segs).max() < 1.6
    # every projected edge is covered by drawn pixels
    for a, b in segs:
        for s in np.linspace(0.0, 1.0, 25):
            p = a + s * (b - a)
            if 0 <= p[0] < 640 and 0 <= p[1] < 480:
                assert np.min(np.linalg.norm(drawn - p, axis=1)) < 1.0, (a, b, s)
    # corners are hit within a pixel
    for c in corners:
        assert np.min(np.linalg.norm(drawn - c, axis=1)) < 1.0


def test_trace_draws_earlier_iterations_fainter():
    R1, t1 = _rot(0.3, -0.5, 0.2), np.array([15.0, -10.0, 700.0])
    R0, t0 = R1, t1 + np.array([120.0, 0.0, 0.0])  # iteration 0 shifted right, no overlap
    trace = (TraceStep(0, R0, t0), TraceStep(1, R1, t1))
    img = np.zeros((480, 640, 3), np.uint8)
    draw_pose(img, _pose(R1, t1, trace), K, OBJ, color=(255, 255, 255), thickness=2, axes=False, label=False)
    g = img.max(axis=2).astype(np.float64)

    def peak_near(c0):
        uv = _cv2_corners(*c0)
        vals = [g[int(round(v)), int(round(u))] for u, v in uv if 0 <= u < 640 and 0 <= v < 480]
        return max(vals)

    final, earlier = peak_near((R1, t1)), peak_near((R0, t0))
    assert final >= 200
    assert 20 < earlier < 0.6 * final


def test_keypoints_and_axes_and_behind_camera():
    R, t = _rot(0.1, 0.2, 0.3), np.array([0.0, 0.0, 600.0])
    kp = np.array([[100.5, 200.25], [400.0, 300.0]])
    trace = (TraceStep(0, R, t), TraceStep(1, R, t, keypoints=kp))
    resp = EstimateResponse(poses=(_pose(R, t, trace),))
    out = draw_response(np.zeros((480, 640, 3), np.uint8), resp, Camera(K), {5: OBJ})
    assert out[200, 100].max() > 100 and out[300, 400].max() > 100
    # x axis (red in BGR) ends half a diameter along +x
    uv, _ = project(np.array([[OBJ.diameter / 2, 0, 0]]), R, t, K)
    u, v = np.round(uv[0]).astype(int)
    patch = out[v - 2 : v + 3, u - 2 : u + 3]
    assert patch[..., 2].max() > 150
    # a pose behind the camera draws nothing but the label
    blank = draw_response(
        np.zeros((480, 640, 3), np.uint8), [_pose(R, [0.0, 0.0, -600.0])], K, {5: OBJ}, label=False
    )
    assert blank.max() == 0


def test_unknown_object_gets_axes_only():
    R, t = np.eye(3), np.array([0.0, 0.0, 600.0])
    out = draw_response(np.zeros((480, 640, 3), np.uint8), [_pose(R, t)], K, {}, label=False)
    assert out.any()
