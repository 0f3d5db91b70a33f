"""The uncertainty of small-split recalls: the Wilson interval against a brute-force inversion of
its defining score test, the exact McNemar p-value against a direct enumeration of the paired
outcomes, and ``crt6d score --against`` end to end on a tiny BOP split."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from crt6d.model.eval import score, significance
from crt6d.model.eval.bop_ar import Estimate


def _wilson_brute(k: int, n: int, z: float = significance.Z95) -> tuple[float, float]:
    """The p on a fine grid where |k/n - p| <= z sqrt(p (1 - p) / n) (the score test it inverts)."""
    p = np.linspace(0.0, 1.0, 400_001)
    ok = np.abs(k / n - p) <= z * np.sqrt(p * (1 - p) / n)
    return float(p[ok].min()), float(p[ok].max())


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (10, 75), (37, 75), (75, 75), (3, 972), (500, 972)])
def test_wilson_interval_inverts_the_score_test(k, n):
    lo, hi = significance.wilson_interval(k, n)
    blo, bhi = _wilson_brute(k, n)
    assert lo == pytest.approx(blo, abs=1e-5) and hi == pytest.approx(bhi, abs=1e-5)
    assert lo <= k / n <= hi


def test_wilson_interval_edges_and_errors():
    assert significance.wilson_interval(0, 0) == (0.0, 1.0)
    assert significance.wilson_interval(0, 75)[0] == 0.0 and significance.wilson_interval(75, 75)[1] == 1.0
    with pytest.raises(ValueError, match="hits"):
        significance.wilson_interval(5, 4)


def _mcnemar_enumerated(only_a: int, only_b: int) -> float:
    """Every way the discordant targets could fall (each side with probability 1/2): the share of
    outcomes at least as lopsided as the observed one."""
    m = only_a + only_b
    obs = abs(only_a - only_b)
    outcomes = list(itertools.product((0, 1), repeat=m))
    return sum(abs(2 * sum(o) - m) >= obs for o in outcomes) / len(outcomes)


@pytest.mark.parametrize("a,b", [(0, 0), (1, 0), (6, 4), (9, 1), (10, 1), (0, 7), (5, 5), (8, 3)])
def test_mcnemar_exact_matches_enumeration(a, b):
    assert significance.mcnemar_exact(a, b) == pytest.approx(_mcnemar_enumerated(a, b), abs=1e-12)
    assert significance.mcnemar_exact(a, b) == significance.mcnemar_exact(b, a)


def test_paired_comparison_counts():
    keys = range(10)
    c = significance.paired_comparison({0, 1, 2, 3}, {2, 3, 4, 99}, keys)  # 99 is not a target
    assert (c["n"], c["a"], c["b"], c["both"], c["only_a"], c["only_b"], c["neither"]) == (10, 4, 3, 2, 2, 1, 5)
    assert c["recall_a"] == 0.4 and c["ci95_a"][0] < 0.4 < c["ci95_a"][1]
    assert c["p_value"] == pytest.approx(1.0)


# --------------------------------------------------------------------------- crt6d score --against

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def tiny_split(tmp_path_factory) -> tuple[Path, dict]:
    """A BOP folder with the procedural models and 6 GT instances over 3 images (no image files
    needed by the scoring beyond camera.json's size)."""
    from crt6d.model.data.procedural import write_procedural_models

    root = tmp_path_factory.mktemp("bop")
    write_procedural_models(root / "models")
    (root / "camera.json").write_text(json.dumps({"width": 640, "height": 480, "fx": 500.0, "fy": 500.0,
                                                  "cx": 319.5, "cy": 239.5}))
    ids = sorted(int(k) for k in json.loads((root / "models" / "models_info.json").read_text()))[:2]
    scene = root / "test" / "000001"
    scene.mkdir(parents=True)
    gts, cams, infos = {}, {}, {}
    rng = np.random.default_rng(3)
    for im in range(3):
        gts[str(im)], infos[str(im)] = [], []
        cams[str(im)] = {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}
        for j, oid in enumerate(ids):
            R = cv2.Rodrigues(rng.normal(size=3))[0]
            t = [(-1) ** j * 80.0, 10.0 * im, 900.0 + 50 * im]
            gts[str(im)].append({"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t, "obj_id": oid})
            infos[str(im)].append({"bbox_obj": [100, 100, 50, 50], "bbox_visib": [100, 100, 50, 50],
                                   "px_count_all": 100, "px_count_visib": 100, "visib_fract": 1.0})
    for name, obj in (("scene_gt", gts), ("scene_camera", cams), ("scene_gt_info", infos)):
        (scene / f"{name}.json").write_text(json.dumps(obj))
    return root, gts


def _write(path: Path, gts: dict, off: dict) -> Path:
    """The GT as a results file, with (im, j) -> mm added to t_x for the poses to spoil."""
    from crt6d.model.eval import results

    ests = []
    for im, lst in gts.items():
        for j, g in enumerate(lst):
            t = np.array(g["cam_t_m2c"]) + [off.get((int(im), j), 0.0), 0, 0]
            ests.append(Estimate(1, int(im), g["obj_id"], 1.0, np.array(g["cam_R_m2c"]).reshape(3, 3), t, 0.1))
    return results.write_results(path, ests)


def test_score_against_counts_each_side(tiny_split, tmp_path, capsys):
    root, gts = tiny_split
    a = _write(tmp_path / "a_tiny-test.csv", gts, {(0, 0): 500.0})                 # misses one target
    b = _write(tmp_path / "b_tiny-test.csv", gts, {(1, 0): 500.0, (2, 1): 500.0})  # misses two others
    s = score.score_results(root, "test", a, against=b, vsd="off")
    c = s["comparison"]
    assert (c["n"], c["a"], c["b"], c["both"], c["only_a"], c["only_b"], c["neither"]) == (6, 5, 4, 3, 2, 1, 0)
    assert c["p_value"] == pytest.approx(1.0) and "_keys" not in s
    lo, hi = s["recall_add_s_ci95"]["0.1"]
    assert lo < 5 / 6 < hi
    rc = score.main(["--data", str(root), "--split", "test", "--results", str(a), "--against", str(b),
                     "--no-vsd", "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "only A 2  only B 1  neither 0" in text and "exact McNemar p = 1" in text
    assert "ADD(-S)@0.1d 95 % interval (Wilson, 6 valid GT)" in text
    json.dumps(score.score_results(root, "test", a, vsd="off"))  # the summary stays JSON


def test_score_against_a_missing_file_is_a_clear_error(tiny_split, tmp_path, capsys):
    root, gts = tiny_split
    a = _write(tmp_path / "a_tiny-test.csv", gts, {})
    rc = score.main(["--data", str(root), "--split", "test", "--results", str(a),
                     "--against", str(tmp_path / "nope_tiny-test.csv"), "--no-vsd", "--no-progress"])
    assert rc == 1 and "nope_tiny-test.csv" in capsys.readouterr().err
