"""Pose metrics, BOP'19 AR scoring and the BOP results CSV (crt6d.model.eval)."""

from __future__ import annotations

import numpy as np
import pytest

from crt6d.model.eval import bop_ar, metrics, results
from crt6d.model.eval.bop_ar import Estimate, GtPose, Target


def rot(axis, deg) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.radians(deg)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


@pytest.fixture
def box_pts() -> np.ndarray:
    """Points on a 100 x 60 x 40 mm box surface, closed under the box's 180 deg turn about z."""
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (800, 3)) * np.array([50, 30, 20])
    face = rng.integers(0, 3, 800)
    p[np.arange(800), face] = np.sign(p[np.arange(800), face]) * np.array([50, 30, 20])[face]
    return np.concatenate([p, p * [-1.0, -1.0, 1.0]])  # the sample set itself is symmetric about z


@pytest.fixture
def cylinder_pts() -> np.ndarray:
    """A cylinder around z (radius 30 mm, height 80 mm): continuous symmetry about z."""
    th = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    z = np.linspace(-40, 40, 9)
    T, Z = np.meshgrid(th, z)
    return np.stack([30 * np.cos(T).ravel(), 30 * np.sin(T).ravel(), Z.ravel()], 1)


R0 = rot([1, 2, 3], 40.0)
T0 = np.array([20.0, -10.0, 800.0])
K0 = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])


# ------------------------------------------------------------------------------- point metrics
def test_add_translation_offset_is_the_offset(box_pts):
    assert metrics.add(R0, T0 + [10.0, 0, 0], R0, T0, box_pts) == pytest.approx(10.0)
    assert metrics.add(R0, T0 + [0, 6.0, 8.0], R0, T0, box_pts) == pytest.approx(10.0)
    assert metrics.add(R0, T0, R0, T0, box_pts) == pytest.approx(0.0, abs=1e-9)


def test_adi_zero_under_declared_symmetry_while_add_is_not(cylinder_pts):
    R_sym = R0 @ rot([0, 0, 1], 37.0)  # rotate about the symmetry axis (model frame)
    assert metrics.add(R_sym, T0, R0, T0, cylinder_pts) > 5.0
    assert metrics.adi(R_sym, T0, R0, T0, cylinder_pts) < 0.5  # 1 deg sampling of the points
    sym = metrics.symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    assert metrics.mssd(R_sym, T0, R0, T0, cylinder_pts, sym) < 0.6  # 0.02 rad steps at r = 30 mm
    # without declaring the symmetry MSSD sees the rotation
    assert metrics.mssd(R_sym, T0, R0, T0, cylinder_pts, None) > 5.0
    assert metrics.add_s_auto(R_sym, T0, R0, T0, cylinder_pts, symmetric=True) < 0.5
    assert metrics.add_s_auto(R_sym, T0, R0, T0, cylinder_pts, symmetric=False) > 5.0


def test_discrete_symmetry_gives_exact_zero_mssd_and_adi(box_pts):
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about z: a symmetry of the box
    R_est = R0 @ flip[:3, :3]
    syms = metrics.symmetry_transforms({"symmetries_discrete": [flip.ravel().tolist()]})
    assert syms.shape == (2, 4, 4) and np.allclose(syms[0], np.eye(4))
    assert metrics.mssd(R_est, T0, R0, T0, box_pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert metrics.mspd(R_est, T0, R0, T0, K0, box_pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert metrics.adi(R_est, T0, R0, T0, box_pts) == pytest.approx(0.0, abs=1e-9)
    assert metrics.add(R_est, T0, R0, T0, box_pts) > 20.0
    assert metrics.mssd(R_est, T0, R0, T0, box_pts, syms[:1]) > 50.0


def test_mssd_is_max_distance(box_pts):
    # a rotation about the model origin: the farthest point moves most
    R_est = R0 @ rot([0, 0, 1], 10.0)
    d = np.linalg.norm(metrics.transform_points(box_pts, R_est, T0) - metrics.transform_points(box_pts, R0, T0), axis=1)
    assert metrics.mssd(R_est, T0, R0, T0, box_pts, None) == pytest.approx(d.max())


def test_mspd_known_pixel_shift(box_pts):
    # shifting t by dx at depth z moves every point with depth z by fx*dx/z pixels; use a planar object
    plane = box_pts.copy()
    plane[:, 2] = 0.0
    R = np.eye(3)
    t = np.array([0.0, 0.0, 1000.0])
    e = metrics.mspd(R, t + [5.0, 0, 0], R, t, K0, plane, None)
    assert e == pytest.approx(600.0 * 5.0 / 1000.0)  # 3 px
    # projection agrees with OpenCV
    import cv2

    uv_cv, _ = cv2.projectPoints(box_pts, cv2.Rodrigues(R0)[0], T0, K0, None)
    assert np.allclose(metrics.project_points(box_pts, K0, R0, T0), uv_cv[:, 0], atol=1e-6)


def test_re_te_known_rotations():
    assert metrics.re(R0, R0) == pytest.approx(0.0, abs=1e-5)
    for deg in (1.0, 30.0, 90.0, 179.0):
        assert metrics.re(R0 @ rot([0.3, -1, 2], deg), R0) == pytest.approx(deg, abs=1e-6)
    assert metrics.re(rot([1, 0, 0], 180.0), np.eye(3)) == pytest.approx(180.0)
    # clipping: a rotation slightly off orthonormal must not give nan
    assert np.isfinite(metrics.re(np.eye(3) * (1 + 1e-9), np.eye(3)))
    assert metrics.te([1.0, 2.0, 3.0], [4.0, 6.0, 3.0]) == pytest.approx(5.0)
    assert metrics.n_deg_n_cm(R0 @ rot([0, 0, 1], 1.9), T0 + [19.0, 0, 0], R0, T0, 2, 2)
    assert not metrics.n_deg_n_cm(R0 @ rot([0, 0, 1], 2.1), T0, R0, T0, 2, 2)
    assert not metrics.n_deg_n_cm(R0, T0 + [0, 0, 20.0], R0, T0, 2, 2)  # strict <


def test_auc_posecnn_reference_value():
    assert metrics.auc_posecnn([10.0, 20.0, 30.0, np.inf], max_error=100.0) == pytest.approx(0.675)
    # order does not matter; misses beyond the max behave like inf
    assert metrics.auc_posecnn([30.0, 150.0, 10.0, 20.0], 100.0) == pytest.approx(0.675)
    assert metrics.auc_posecnn([0.0, 0.0], 100.0) == pytest.approx(1.0)
    assert metrics.auc_posecnn([np.inf], 100.0) == 0.0
    assert metrics.auc_posecnn([], 100.0) == 0.0
    # differs from the mean accuracy over 10 thresholds (that would be 0.7 here)
    acc10 = np.mean([np.mean(np.array([10, 20, 30, np.inf]) < th) for th in range(10, 101, 10)])
    assert acc10 != pytest.approx(0.675)


def test_continuous_symmetry_discretisation():
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
            "symmetries_discrete": [np.diag([1.0, -1, -1, 1]).ravel().tolist()]}
    s = metrics.symmetry_transforms(info, max_sym_disc_step=0.01)
    assert s.shape == (2 * 315, 4, 4)
    assert np.allclose(s[0], np.eye(4))
    assert np.allclose(np.einsum("sij,skj->sik", s[:, :3, :3], s[:, :3, :3]), np.eye(3), atol=1e-9)
    # offset: rotation about an axis through the offset point keeps that point fixed
    s2 = metrics.symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [5, 0, 0]}]})
    assert np.allclose(s2[:, :3, :3] @ [5.0, 0, 0] + s2[:, :3, 3], [5.0, 0, 0])
    assert metrics.as_symmetry_array([{"R": np.eye(3), "t": [0, 0, 1]}])[0, 2, 3] == 1.0


# ------------------------------------------------------------------------------------------ VSD
def _square_renderer(size_px: int = 20, h: int = 60, w: int = 80):
    """A fake renderer: a fronto-parallel square centred at the projection of t, depth = t_z."""
    def render(R, t):
        d = np.zeros((h, w))
        u = int(round(K_small[0, 0] * t[0] / t[2] + K_small[0, 2]))
        v = int(round(K_small[1, 1] * t[1] / t[2] + K_small[1, 2]))
        d[max(v - size_px // 2, 0): v + size_px // 2, max(u - size_px // 2, 0): u + size_px // 2] = t[2]
        return d
    return render


K_small = np.array([[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]])


def test_vsd_step_cost():
    render = _square_renderer()
    t = np.array([0.0, 0.0, 500.0])
    depth_test = render(np.eye(3), t)
    taus = [0.05, 0.2]
    e = metrics.vsd(np.eye(3), t, np.eye(3), t, depth_test, K_small, render, 15.0, taus, True, 100.0)
    assert e == [0.0, 0.0]
    # estimate 10 mm deeper: same pixels, |diff| ~ 10 mm = 0.1 d -> wrong at tau 0.05, right at 0.2
    e = metrics.vsd(np.eye(3), t + [0, 0, 10.0], np.eye(3), t, depth_test, K_small, render, 15.0, taus, True, 100.0)
    assert e[0] == pytest.approx(1.0) and e[1] == pytest.approx(0.0)
    # shifted by half the square in x (10 px): 400 px each, overlap 200, union 600 -> 400/600 wrong
    e = metrics.vsd(np.eye(3), t + [50.0, 0, 0], np.eye(3), t, depth_test, K_small, render, 15.0, taus, True, 100.0)
    assert e[1] == pytest.approx(400 / 600, abs=1e-9)
    # an estimate hidden behind the test surface by more than delta is invisible where they overlap
    e = metrics.vsd(np.eye(3), t + [0, 0, 40.0], np.eye(3), t, depth_test, K_small, render, 15.0, taus, True, 100.0)
    assert e == [1.0, 1.0]


# ------------------------------------------------------------------------------------- BOP AR
def _gt(im, gid, obj, vis=1.0):
    return GtPose(1, im, gid, obj, np.eye(3), np.zeros(3), vis)


def _est(im, obj, score, x):
    return Estimate(1, im, obj, score, np.eye(3), np.array([x, 0.0, 0.0]))


def test_ar_pooling_and_inst_count_selection():
    """Image 1: obj 5 has 2 GT (inst_count 2) and 3 estimates; the lowest-scored one is the only good
    one for GT 1 and must be dropped. Image 2: obj 5 one GT, a perfect estimate. Obj 7: one GT and no
    estimate. Errors: |x - gt_x| where GT 0 sits at 0 and GT 1 at 100."""
    gts = [_gt(1, 0, 5), _gt(1, 1, 5), _gt(2, 0, 5), _gt(2, 1, 7)]
    gt_x = {(1, 0): 0.0, (1, 1): 100.0, (2, 0): 0.0, (2, 1): 0.0}
    targets = [Target(1, 1, 5, 2), Target(1, 2, 5, 1), Target(1, 2, 7, 1)]
    ests = [_est(1, 5, 0.9, 1.0), _est(1, 5, 0.8, 2.0), _est(1, 5, 0.1, 100.0), _est(2, 5, 0.5, 0.0),
            _est(2, 9, 1.0, 0.0)]  # obj 9 is no target -> ignored

    def err(e, g):
        d = abs(float(e.t[0]) - gt_x[(g.im_id, g.gt_id)])
        return {"mssd": d, "mspd": d}

    top = bop_ar.select_top(ests, targets)
    assert [e.score for e in top[(1, 1, 5)]] == [0.9, 0.8]
    groups = bop_ar.build_groups(ests, gts, targets, {5: 100.0, 7: 100.0}, err)
    assert len(groups) == 3
    # MSSD threshold 0.05 * 100 = 5 mm: image 1 -> est 0.9 takes GT 0 (err 1), est 0.8 has err 2 to
    # GT 0 (taken) and 98 to GT 1 -> no match. image 2 -> hit. obj 7 -> miss. Pooled: 2 of 4.
    hits, totals = bop_ar.recall(groups, "mssd", 0.05, relative_to_diameter=True)
    assert hits == {5: 2} and totals == {5: 3, 7: 1}
    ar = bop_ar.average_recalls(groups)
    assert ar["mssd"]["overall"] == pytest.approx(0.5)  # same at every threshold up to 0.5 d
    assert ar["mssd"]["per_object"] == {5: pytest.approx(2 / 3), 7: 0.0}
    # MSPD: thresholds 5..50 px all see errors 1 (hit), 2 (taken), 0 (hit) -> 0.5
    assert ar["mspd"]["overall"] == pytest.approx(0.5)
    assert "ar" not in ar  # no VSD -> no combined score
    # strict <: error exactly at the threshold is a miss
    assert bop_ar.greedy_match(np.array([[5.0]]), 5.0)[0] == -1
    # greedy by score: the higher-scored estimate takes the GT it fits best
    assert list(bop_ar.greedy_match(np.array([[1.0, 0.5], [0.2, 3.0]]), 4.0)) == [1, 0]


def test_invalid_gt_absorbs_but_does_not_count():
    # two GT of obj 3, inst_count 1 -> only the most visible (gt 1) is valid
    gts = [_gt(1, 0, 3, vis=0.05), _gt(1, 1, 3, vis=0.9)]
    mask = bop_ar.valid_gt_mask(gts, 1)
    assert list(mask) == [False, True]
    groups = bop_ar.build_groups([_est(1, 3, 1.0, 0.0)], gts, [Target(1, 1, 3, 1)], {3: 100.0},
                                 lambda e, g: {"mssd": 0.0 if g.gt_id == 0 else 1e3})
    hits, totals = bop_ar.recall(groups, "mssd", 0.1, relative_to_diameter=True)
    assert hits.get(3, 0) == 0 and totals == {3: 1}


def test_vsd_ar_averages_taus_and_thresholds():
    gts = [_gt(1, 0, 1)]
    # VSD error 0.22 at every tau -> correct for thresholds 0.25..0.5 (6 of 10) at each of 2 taus
    groups = bop_ar.build_groups([_est(1, 1, 1.0, 0.0)], gts, [Target(1, 1, 1, 1)], {1: 10.0},
                                 lambda e, g: {"mssd": 0.0, "mspd": 0.0, "vsd": [0.22, 0.22]})
    ar = bop_ar.average_recalls(groups)
    assert ar["vsd"]["overall"] == pytest.approx(0.6)
    assert ar["ar"]["overall"] == pytest.approx((1.0 + 1.0 + 0.6) / 3)


def test_targets_from_gt_counts_visible_instances():
    gts = [_gt(1, 0, 5, 0.5), _gt(1, 1, 5, 0.05), _gt(1, 2, 6, None)]
    assert bop_ar.targets_from_gt(gts) == [Target(1, 1, 5, 1), Target(1, 1, 6, 1)]


# ------------------------------------------------------------------------------------ results CSV
def test_results_csv_round_trip(tmp_path):
    ests = [Estimate(2, 3, 1, 0.75, R0, T0, 0.0345), Estimate(2, 3, 5, 1.0, np.eye(3), np.array([1.5, -2, 900]), 0.0345),
            Estimate(2, 4, 1, 0.5, R0.T, -T0, 0.02)]
    p = results.write_results(tmp_path / "crt6d_lmo-test.csv", ests)
    text = p.read_text().splitlines()
    assert text[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(text[1].split(",")) == 7 and len(text[1].split(",")[4].split()) == 9
    back = results.read_results(p, validate_name=True)
    assert len(back) == 3
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert b.score == pytest.approx(a.score) and b.time == pytest.approx(a.time)
        assert np.allclose(a.R, b.R, atol=1e-7) and np.allclose(a.t, b.t, atol=1e-5)
    with pytest.raises(ValueError, match="different times"):
        results.write_results(tmp_path / "crt6d_lmo-test.csv",
                              [Estimate(1, 1, 1, 1, np.eye(3), np.zeros(3), 0.1),
                               Estimate(1, 1, 2, 1, np.eye(3), np.zeros(3), 0.2)])


@pytest.mark.parametrize("name", ["crt6d_lmo-test.csv", "crt6dit2_ycbv-test.csv", "m_tless-test-primesense.csv"])
def test_result_name_valid(name):
    r = results.parse_result_filename(f"/some/dir/{name}")
    assert r.method and r.dataset and r.split


@pytest.mark.parametrize("name", ["results.csv", "crt_6d_lmo-test.csv", "crt6d_lmo-.csv",
                                  "crt6d-v2_lmo-test.csv", "crt6d_lmo.csv", "crt6d_lmo-test.txt"])
def test_result_name_invalid(name, tmp_path):
    with pytest.raises(ValueError, match="METHOD_DATASET-SPLIT"):
        results.parse_result_filename(name)
    with pytest.raises(ValueError):
        results.write_results(tmp_path / name, [])


def test_axis_angle_matrix_matches_opencv():
    import cv2

    from crt6d.model.eval.metrics import axis_angle_matrix

    rng = np.random.default_rng(4)
    for _ in range(10):
        axis, angle = rng.normal(size=3) * 3.0, float(rng.uniform(-np.pi, np.pi))
        ref, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * angle)
        assert np.allclose(axis_angle_matrix(axis, angle), ref, atol=1e-12)
