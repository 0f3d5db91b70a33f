"""``crt6d score``: the BOP toolkit's own numbers for a results file (../shared/bop-vectors), the CLI
end to end, and clear errors for malformed results files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from crt6d.client import cli
from crt6d.model.eval import bop_ar, results, run, score, scoring
from crt6d.model.eval.bop_ar import GtPose

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
LMO = SHARED / "lmo"
VEC = SHARED / "bop-vectors"
RESULTS = VEC / "results_lmo-realdev.csv"
TARGETS = VEC / "targets_realdev.json"
EXPECTED = VEC / "expected_bop_toolkit.json"

needs_vectors = pytest.mark.skipif(
    not (EXPECTED.is_file() and RESULTS.is_file() and TARGETS.is_file() and (LMO / "real-dev").is_dir()),
    reason="needs ../shared/bop-vectors and ../shared/lmo")


@pytest.fixture(scope="module")
def scored() -> tuple[dict, dict]:
    s = score.score_results(LMO, "real-dev", RESULTS, TARGETS)
    return s, json.loads(EXPECTED.read_text())


@pytest.mark.lmo
@needs_vectors
def test_every_error_is_the_toolkits(scored):
    s, exp = scored
    ours = {(e["scene_id"], e["im_id"], e["obj_id"], e["gt_id"]): e for e in s["errors"]}
    assert len(exp["estimates"]) == 75
    for row in exp["estimates"]:
        key = (row["scene_id"], row["im_id"], row["obj_id"], row["gt_index"])
        assert key in ours, key
        for name in ("mssd", "mspd", "ad"):
            want, got = float(row[name]), ours[key][name]
            if math.isinf(want):
                assert got is None, (key, name, got)  # inf: centres >= one diameter apart
            else:
                assert got is not None and abs(got - want) <= 1e-3, (key, name, got, want)


@pytest.mark.lmo
@needs_vectors
def test_average_recalls_and_every_threshold_are_the_toolkits(scored):
    s, exp = scored
    assert s["targets"]["n_targets"] == 75 and s["targets"]["n_valid_gt"] == 75
    assert round(s["ar_mssd"], 6) == pytest.approx(exp["ar_mssd"], abs=1e-6)
    assert round(s["ar_mspd"], 6) == pytest.approx(exp["ar_mspd"], abs=1e-6)
    for name in ("mssd", "mspd"):
        want = exp[f"recall_{name}_per_threshold"]
        assert list(s[f"recall_{name}"]) == list(want)
        for th, r in want.items():
            assert f"{s[f'recall_{name}'][th]:.4f}" == r, (name, th)
    assert s["recall_add_s"]["0.1"] == pytest.approx(exp["add_s_recall_0_1d"], abs=1e-6)
    assert s["ar_vsd"] is None and s["ar"] is None and "depth" in s["vsd"]["reason"]
    assert s["models"].endswith("models_eval")


@pytest.mark.lmo
@needs_vectors
def test_score_cli_prints_the_toolkits_numbers_and_writes_json(tmp_path, capsys):
    out = tmp_path / "summary.json"
    rc = cli.main(["score", "--data", str(LMO), "--split", "real-dev", "--results", str(RESULTS),
                   "--targets", str(TARGETS), "--out", str(out), "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "AR_MSSD  0.0267" in text and "AR_MSPD  0.1707" in text
    s = json.loads(out.read_text())
    assert round(s["ar_mssd"], 4) == 0.0267 and round(s["ar_mspd"], 4) == 0.1707
    assert set(s["per_object"]) == {"1", "5", "6", "8", "9", "10", "11", "12"}
    assert s["estimates"] == {**s["estimates"], "rows": 75, "scored": 75}
    # the split folder itself and the split's own targets file give the same numbers
    rc = cli.main(["score", "--data", str(LMO / "real-dev"), "--results", str(RESULTS), "--json", "--no-progress"])
    s2 = json.loads(capsys.readouterr().out)
    assert rc == 0 and (s2["ar_mssd"], s2["ar_mspd"]) == (s["ar_mssd"], s["ar_mspd"])


@pytest.mark.lmo
@needs_vectors
def test_eval_scores_with_the_eval_models():
    """crt6d eval scores on the models the toolkit reads (models_eval vertices, not a checkpoint's
    surface samples: those moved two MSPD decisions) when they are the checkpoint's objects."""
    pytest.importorskip("torch")
    from crt6d.model.checkpoint import default_checkpoint_path, load_checkpoint
    from crt6d.model.data.bop import BopDataset

    ds = BopDataset(LMO, "real-dev")
    ck = run.objects_from_checkpoint(load_checkpoint(default_checkpoint_path()).objects)
    objs, source = run.scoring_objects(ds, sorted(ck), None, ck)
    assert source.endswith("models_eval") and len(objs[1].points) != len(ck[1].points)
    # objects that are not the dataset's (other diameters) keep the checkpoint's points
    other = {o: run.ObjectData(o, "x", 2.0 * ob.diameter, ob.points, ob.symmetries) for o, ob in ck.items()}
    objs, source = run.scoring_objects(ds, sorted(other), None, other)
    assert objs is other and source.startswith("checkpoint")


def test_toolkit_shortcuts():
    """MSSD and ADD are inf when the centres are a diameter apart (MSPD never is); VSD's overlap test."""
    pts = np.array([[10.0, 0, 0], [-10.0, 0, 0], [0, 10.0, 0], [0, -10.0, 0]])
    ob = run.ObjectData(1, "x", 20.0, pts, np.eye(4)[None])
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    g = GtPose(1, 1, 0, 1, np.eye(3), np.array([0.0, 0, 500]))
    near = scoring.bop_pose_errors(np.eye(3), np.array([19.9, 0, 500]), g, ob, K, 640)
    assert near["mssd"] == pytest.approx(19.9) and near["ad"] == pytest.approx(19.9)
    far = scoring.bop_pose_errors(np.eye(3), np.array([20.0, 0, 500]), g, ob, K, 1280)
    assert far["mssd"] == math.inf and far["ad"] == math.inf
    assert far["mspd"] == pytest.approx(20.0 * 500 / 500 * 640 / 1280)
    assert scoring.spheres_may_overlap([0, 0, 500], [19.0, 0, 500], 10.0)
    assert not scoring.spheres_may_overlap([0, 0, 500], [21.0, 0, 500], 10.0)
    assert not scoring.spheres_may_overlap([0, 0, 0], [0, 0, 500], 10.0)
    assert bop_ar.MSSD_THRESHOLDS[2] == float(np.arange(0.05, 0.51, 0.05)[2])  # 0.15000000000000002


ROW = "2,3,1,0.9,1 0 0 0 1 0 0 0 1,10 20 800,0.5"


@pytest.mark.parametrize("header,row,message", [
    ("scene_id,im_id,obj_id,score,R,t,time", "2,3,1,0.9,1 0 0 0 1 0 0 0 1,10 20,0.5", "field 't'"),
    ("scene_id,im_id,obj_id,score,R,t,time", "2,3,1,0.9,1 0 0 0 1 0 0 0,10 20 800,0.5", "field 'R'"),
    ("scene_id,im_id,obj_id,score,R,t,time", "2,3,1,0.9,2 0 0 0 1 0 0 0 1,10 20 800,0.5", "not a rotation"),
    ("scene_id,im_id,obj_id,score,R,t,time", "2,x,1,0.9,1 0 0 0 1 0 0 0 1,10 20 800,0.5", "field 'im_id'"),
    ("scene_id,im_id,obj_id,score,R,t,time", "2,3,1,high,1 0 0 0 1 0 0 0 1,10 20 800,0.5", "field 'score'"),
    ("scene_id,im_id,obj_id,score,R,t,time", "2,3,1,0.9,1 0 0 0 1 0 0 0 1,10 20 800", "expected 7"),
    ("scene_id,im_id,obj_id,score,R,t,time", "2,3,1,0.9,1 0 0 0 1 0 0 0 1,10 20 800,soon", "field 'time'"),
    ("scene_id,im_id,obj,score,R,t,time", ROW, "header must be"),
    ("scene_id,im_id,obj_id,score,R,t,time", "2,3,2,0.9,1 0 0 0 1 0 0 0 1,10 20 800,0.7", "same image"),
])
def test_malformed_results_name_the_line_and_field(tmp_path, capsys, header, row, message):
    p = tmp_path / "other_lmo-test.csv"
    p.write_text(f"{header}\n{ROW}\n{row}\n")
    with pytest.raises(ValueError, match=message) as e:
        results.read_results(p, check_times=True)
    assert f"{p}:{1 if 'header' in message else 3}" in str(e.value)
    # the CLI reports it (before it looks at the dataset) and exits 1
    assert cli.main(["score", "--data", str(tmp_path), "--results", str(p), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("crt6d score: error:") and message in err


def test_well_formed_results_read_back(tmp_path):
    p = tmp_path / "other_lmo-test.csv"
    p.write_text("scene_id,im_id,obj_id,score,R,t\n" + ROW.rsplit(",", 1)[0] + "\n\n")
    (e,) = results.read_results(p, check_times=True)
    assert (e.scene_id, e.im_id, e.obj_id, e.score, e.time) == (2, 3, 1, 0.9, -1.0)
    assert np.allclose(e.t, [10, 20, 800]) and np.allclose(e.R, np.eye(3))
