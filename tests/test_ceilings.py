"""error_ceilings: ADD(-S)@0.1d with one part of the pose replaced by the truth, on hand-made poses
whose failing part is known; distances checked by a plain loop over the points."""

import math

import numpy as np
import pytest

from crt6d.model.eval.bop_ar import Estimate, GtPose
from crt6d.model.eval.scoring import error_ceilings
from crt6d.model.eval.types import ObjectData

RNG = np.random.default_rng(3)
PTS = RNG.uniform(-50.0, 50.0, (300, 3))  # a 100 mm box of points


def _rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _add_loop(R, t, Rg, tg) -> float:
    total = 0.0
    for p in PTS:
        total += float(np.linalg.norm((R @ p + t) - (Rg @ p + tg)))
    return total / len(PTS)


def _pair(gt_id: int, R, t):
    Rg, tg = _rot_z(10.0), np.array([30.0, -20.0, 900.0])
    g = GtPose(scene_id=1, im_id=1, gt_id=gt_id, obj_id=1, R=Rg, t=tg)
    if R is None:
        return g, None, math.inf
    e = Estimate(scene_id=1, im_id=1, obj_id=1, score=1.0, R=R, t=np.asarray(t, np.float64))
    return g, e, _add_loop(R, e.t, Rg, tg)


@pytest.fixture()
def objs():
    diam = float(np.max(np.linalg.norm(PTS[:, None] - PTS[None], axis=-1)))
    return {1: ObjectData(obj_id=1, name="box", diameter=diam, points=PTS, symmetries=np.eye(4)[None])}


def test_each_ceiling_names_the_part_that_fails(objs):
    tg = np.array([30.0, -20.0, 900.0])
    pairs = [
        _pair(0, _rot_z(10.0), tg * 1.15),                 # depth 15 % off along the true ray
        _pair(1, _rot_z(100.0), tg),                       # rotation 90 deg off, translation exact
        _pair(2, _rot_z(10.0), tg + [25.0, 0.0, 0.0]),     # sideways 25 mm off, depth exact
        _pair(3, _rot_z(10.0), tg),                        # exact
        _pair(4, None, None),                              # no estimate: a miss everywhere
    ]
    c = error_ceilings(pairs, objs)
    lim = 0.1 * objs[1].diameter
    assert [p[2] < lim for p in pairs] == [False, False, False, True, False]  # the loop's verdicts
    assert c["n"] == 5
    assert c["as_estimated"] == pytest.approx(20.0)        # the exact one
    assert c["true_depth"] == pytest.approx(40.0)          # + the depth one (its ray is the true one)
    assert c["true_translation"] == pytest.approx(60.0)    # + the depth and the sideways ones
    assert c["true_rotation"] == pytest.approx(40.0)       # + the rotation one
    assert c["depth_within"] == pytest.approx(60.0)        # all but the depth one and the missing one
    assert c["median_depth_error"] == pytest.approx(0.0)   # errors 15, 0, 0, 0 %


def test_true_depth_keeps_the_estimated_ray(objs):
    """A sideways error is not fixed by the true depth: the point stays on the estimated ray."""
    tg = np.array([30.0, -20.0, 900.0])
    off = tg + [25.0, 0.0, 0.0]
    c = error_ceilings([_pair(0, _rot_z(10.0), off * 1.2)], objs)
    assert c["true_depth"] == 0.0 and c["true_translation"] == 100.0
    ratio = tg[2] / (off[2] * 1.2)
    assert _add_loop(_rot_z(10.0), off * 1.2 * ratio, _rot_z(10.0), tg) > 0.1 * objs[1].diameter
    assert c["median_depth_error"] == pytest.approx(20.0)
