"""The tracker's motion model (service/motion.py) against an independent renderer: a textured plane
drawn by OpenCV's warpPerspective with the exact homography of each pose."""

import types

import cv2
import numpy as np
import pytest

from crt6d.service.motion import occluder_masks, propagate_pose, to_gray
from crt6d.service.tracking import TrackSet

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
SIDE = 120.0  # mm, the plane's side; the model frame's origin is its centre, z = 0 on it
TEX = 256  # texture px


def _texture(seed=0):
    rng = np.random.default_rng(seed)
    tex = cv2.resize(rng.integers(0, 256, (32, 32), dtype=np.uint8), (TEX, TEX), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(tex, (0, 0), 1.5)


def _render(tex, R, t, background=30):
    """The plane at pose (R, t) with K: texture px (u, v) -> model (x, y, 0) -> image."""
    A = np.array([[SIDE / TEX, 0, -SIDE / 2], [0, SIDE / TEX, -SIDE / 2], [0, 0, 1]])  # texture -> plane mm
    H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
    img = cv2.warpPerspective(tex, H, (640, 480), flags=cv2.INTER_LINEAR, borderValue=background)
    return img


def _points(n=1000, seed=1):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-SIDE / 2, SIDE / 2, (n, 2)), np.zeros(n)])


def _rot(axis, deg):
    r, _ = cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * np.radians(deg))
    return r


def _err(R, t, R_gt, t_gt, pts):
    return float(np.linalg.norm((pts @ R.T + t) - (pts @ R_gt.T + t_gt), axis=1).mean())


R0 = _rot([1, 0, 0], 160)  # facing the camera, tilted
t0 = np.array([10.0, -5.0, 600.0])


def test_flow_carries_a_pose_into_the_next_frame():
    tex, pts = _texture(), _points()
    R1, t1 = _rot([0.3, 1, 0.2], 2.0) @ R0, t0 + np.array([4.0, -3.0, 8.0])
    m = propagate_pose(_render(tex, R0, t0), _render(tex, R1, t1), K, K, pts, R0, t0, diameter=SIDE * np.sqrt(2))
    assert m is not None and m.n_inliers >= 12
    static = _err(R0, t0, R1, t1, pts)
    assert static > 6.0  # the object moved
    assert _err(m.R, m.t, R1, t1, pts) < 0.1 * static  # and the flow followed it


def test_a_textureless_object_gives_no_motion():
    flat = np.full((TEX, TEX), 128, np.uint8)
    R1, t1 = R0, t0 + np.array([3.0, 0, 0])
    assert propagate_pose(_render(flat, R0, t0), _render(flat, R1, t1), K, K, _points(), R0, t0, 170.0) is None


def test_frames_of_other_sizes_give_no_motion():
    tex = _texture()
    a = _render(tex, R0, t0)
    assert propagate_pose(a, a[:240], K, K, _points(), R0, t0, 170.0) is None


def test_an_occluder_masks_the_object_behind_it():
    pts = _points()
    near = (R0, t0 - np.array([0, 0, 100.0]))
    masks = occluder_masks([pts, pts], [(R0, t0), near], K, 640, 480)
    assert masks[0][240, 320] and not masks[1][240, 320]  # the far plane is hidden at the centre, the near one not
    assert not masks[0][5, 5]


def test_to_gray_matches_opencv():
    rgb = np.random.default_rng(0).integers(0, 256, (8, 9, 3), dtype=np.uint8)
    np.testing.assert_array_equal(to_gray(rgb), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    assert to_gray(rgb[..., 0]) is not None


@pytest.mark.parametrize("motion", ["flow", "none"])
def test_trackset_predicts_only_with_flow_and_a_previous_frame(motion):
    from crt6d.service.tracking import Track

    objects = types.SimpleNamespace(model_points=np.stack([_points()]), diameters=np.array([170.0]),
                                    obj_ids=np.array([1]))
    ts = TrackSet(objects, 4, motion=motion)
    ts.tracks[1] = Track(1, 0, 1, R0, t0, np.zeros(4), 1.0, None)
    tex = _texture()
    R1, t1 = R0, t0 + np.array([5.0, 2.0, 0.0])
    assert ts.predict(_render(tex, R1, t1), K) == {}  # no previous frame yet
    ts.prev_gray, ts.prev_K = _render(tex, R0, t0), K
    got = ts.predict(_render(tex, R1, t1), K)
    if motion == "none":
        assert got == {}
    else:
        assert np.linalg.norm(got[1].t - t1) < 1.0 and got[1].points is not None and ts.tracks[1].t is t0  # the track itself is unchanged
    with pytest.raises(ValueError, match="motion"):
        TrackSet(objects, 4, motion="kalman")


def test_plan_starts_a_tracked_pose_from_its_prediction():
    from crt6d.service.tracking import Track

    objects = types.SimpleNamespace(model_points=np.stack([_points()]), diameters=np.array([170.0]),
                                    obj_ids=np.array([1]))
    ts = TrackSet(objects, 4, motion="flow")
    ts.tracks[1] = Track(1, 0, 1, R0, t0, np.zeros(4), 1.0, None)
    none = types.SimpleNamespace(obj_idx=[], bboxes=[], scores=[], init=[])
    moved = t0 + np.array([30.0, 0, 0])
    from crt6d.service.motion import Motion

    plan = ts.plan(none, K, 640, 480, {1: Motion(R0, moved, 20, 20, 0.1)})
    (crop,) = plan.tracked
    np.testing.assert_allclose(crop.init.t, moved)
    assert crop.bbox[0] == pytest.approx(ts.plan(none, K, 640, 480).tracked[0].bbox[0] + 30.0 * 600 / 600, abs=1.0)


def test_followed_points_carry_a_pose_over_frames():
    tex, pts = _texture(3), _points()
    poses = [(_rot([0.2, 1, 0.1], 1.5 * i) @ R0, t0 + i * np.array([3.0, -2.0, 5.0])) for i in range(8)]
    frames = [_render(tex, R, t) for R, t in poses]
    R, t = poses[0]
    followed, seeded = None, 0
    for i in range(1, len(frames)):
        m = propagate_pose(frames[i - 1], frames[i], K, K, pts, R, t, SIDE * np.sqrt(2), followed=followed)
        assert m is not None
        seeded += followed is None
        R, t, followed = m.R, m.t, m.points
    assert seeded == 1  # the points seeded once are followed to the end
    assert _err(R, t, *poses[-1], pts) < 0.05 * _err(*poses[0], *poses[-1], pts)


def test_a_degenerate_frame_gives_no_motion_and_no_error():
    from crt6d.service.tracking import Track

    objects = types.SimpleNamespace(model_points=np.stack([_points()]), diameters=np.array([170.0]),
                                    obj_ids=np.array([1]))
    ts = TrackSet(objects, 4, motion="flow")
    ts.tracks[1] = Track(1, 0, 1, R0, t0, np.zeros(4), 1.0, None)
    ts.prev_gray, ts.prev_K = np.zeros((2, 2), np.uint8), K
    assert ts.predict(np.zeros((2, 2), np.uint8), K) == {}  # a 2 x 2 frame
    ts.prev_gray = _render(_texture(), R0, t0)
    behind = Track(2, 0, 1, R0, -t0, np.zeros(4), 1.0, None)  # a pose behind the camera
    ts.tracks = {2: behind}
    assert ts.predict(_render(_texture(), R0, t0), K) == {}
