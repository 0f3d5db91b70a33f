"""``crt6d eval`` end to end on a tiny hand-written BOP folder with a random-weight checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from crt6d.model.eval import results, run  # noqa: E402

K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
W, H = 160, 120
# (obj_id, rotation vector, t mm, visib_fract); obj 2 twice in image 1, the second barely visible
SCENE = {
    1: [(1, (0.3, 0.2, 0.1), (-60.0, 0.0, 900.0), 0.9), (2, (1.0, 0.0, 0.3), (80.0, 20.0, 1000.0), 0.8),
        (2, (0.0, 0.5, 0.0), (0.0, -60.0, 1100.0), 0.05)],
    4: [(3, (0.5, -0.2, 0.0), (0.0, 10.0, 800.0), 1.0), (1, (0.0, 0.0, 2.0), (90.0, 40.0, 1000.0), 0.6)],
}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> tuple[Path, object]:
    from crt6d.model.checkpoint import load_checkpoint, make_random_checkpoint

    torch.set_num_threads(1)
    p = make_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.safetensors", preset="tiny")
    return p, load_checkpoint(p).objects


def _bbox(pts: np.ndarray, R, t) -> list[int]:
    uv = (pts @ R.T + t) @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    lo = np.clip(np.floor(uv.min(0)), 0, [W - 1, H - 1])
    hi = np.clip(np.ceil(uv.max(0)), 0, [W - 1, H - 1])
    return [int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)]


@pytest.fixture(scope="module")
def tiny_bop(tmp_path_factory, ckpt) -> Path:
    """root/test/000007 with rgb + depth (constant background plane) + GT json files."""
    objects = ckpt[1]
    root = tmp_path_factory.mktemp("bop")
    scene = root / "test" / "000007"
    (scene / "rgb").mkdir(parents=True)
    (scene / "depth").mkdir()
    rng = np.random.default_rng(0)
    cams, gts, infos = {}, {}, {}
    for im_id, insts in SCENE.items():
        cams[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}
        gts[str(im_id)], infos[str(im_id)] = [], []
        for obj_id, rv, t, vis in insts:
            R = cv2.Rodrigues(np.array(rv))[0]
            pts = objects.model_points[objects.index_of(obj_id)].astype(np.float64)
            gts[str(im_id)].append({"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": list(t), "obj_id": obj_id})
            bb = _bbox(pts, R, np.array(t))
            infos[str(im_id)].append({"bbox_obj": bb, "bbox_visib": bb, "px_count_all": 100,
                                      "px_count_visib": int(100 * vis), "visib_fract": vis})
        cv2.imwrite(str(scene / "rgb" / f"{im_id:06d}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        cv2.imwrite(str(scene / "depth" / f"{im_id:06d}.png"), np.full((H, W), 15000, np.uint16))  # 1.5 m
    for name, obj in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", infos)):
        (scene / f"{name}.json").write_text(json.dumps(obj))
    return root


def _run(args: list[str], capsys) -> dict:
    rc = run.main(args + ["--json", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0, out
    return json.loads(out)


def test_eval_cli_gt_boxes_all_iterations(ckpt, tiny_bop, tmp_path, capsys):
    out_csv = tmp_path / "crt6d_tiny-test.csv"
    s = _run(["--checkpoint", str(ckpt[0]), "--data", str(tiny_bop), "--split", "test", "--boxes", "gt",
              "--box-jitter", "0.05", "--out", str(out_csv), "--csv-per-iteration", "--batch", "2"], capsys)
    n_ref = 3  # the tiny preset has 3 refiners
    assert s["boxes"]["source"] == "gt" and s["boxes"]["field"] == "bbox_visib" and s["boxes"]["jitter"] == 0.05
    assert s["final_iteration"] == n_ref
    assert sorted(s["iterations"]) == [str(i) for i in range(n_ref + 1)]
    # targets from GT: obj 2 in image 1 has one visible instance (the 0.05 one is not a target)
    assert s["targets"]["n_valid_gt"] == 4 and s["n_estimates"] == 4 and s["n_images"] == 2
    for it, d in s["iterations"].items():
        o = d["overall"]
        for key in ("add_s_0.02d", "add_s_0.05d", "add_s_0.1d", "auc_add_s_10cm", "2deg2cm", "5deg5cm",
                    "ar_mssd", "ar_mspd"):
            assert 0.0 <= o[key] <= 100.0, (it, key)
        assert o["n"] == 4
        assert d["ceilings"]["as_estimated"] == pytest.approx(o["add_s_0.1d"]) and d["ceilings"]["n"] == 4
        assert set(d["per_object"]) == {"1", "2", "3"}
        assert d["per_object"]["1"]["n"] == 2
    # AR_VSD is there exactly when the depth renderer works here, and then with the combined AR
    o = s["iterations"][str(n_ref)]["overall"]
    assert ("ar_vsd" in o) == s["ar_vsd"]["available"] == ("ar" in o)
    if not s["ar_vsd"]["available"]:
        assert s["ar_vsd"]["reason"]
    # CSVs: final + one per iteration, BOP names, rows = estimates, the final one = last iteration
    assert set(s["results_csv"]) == {"final"} | {str(i) for i in range(n_ref + 1)}
    final = results.read_results(out_csv, validate_name=True)
    assert len(final) == 4
    last = results.read_results(s["results_csv"][str(n_ref)], validate_name=True)
    first = results.read_results(s["results_csv"]["0"], validate_name=True)
    assert np.allclose([e.t for e in final], [e.t for e in last], atol=1e-4)
    assert not np.allclose([e.t for e in final], [e.t for e in first])  # refiners move the pose
    times = {(e.scene_id, e.im_id): e.time for e in final}
    assert all(e.time == times[(e.scene_id, e.im_id)] and e.time > 0 for e in final)


def test_eval_cli_oracle_poses_score_100(ckpt, tiny_bop, monkeypatch, capsys):
    """With the network replaced by an oracle that returns the GT pose (iterations >= 1) and the GT
    pose moved 1 m sideways (iteration 0), every metric is 100 at the end and 0 at iteration 0."""
    from crt6d.model.data.bop import BopDataset

    gt = {(im.scene_id, im.im_id, g.gt_id): g for im in BopDataset(tiny_bop, "test") for g in im.instances}

    def oracle(core, images, requests, n_iter, batch, progress):
        T = (n_iter if n_iter is not None else 3) + 1
        R = np.stack([np.stack([gt[(r.scene_id, r.im_id, r.gt_id)].R] * T) for r in requests])
        t = np.stack([np.stack([gt[(r.scene_id, r.im_id, r.gt_id)].t] * T) for r in requests])
        t[:, 0, 0] += 1000.0
        return run.Predictions(R, t, {(r.scene_id, r.im_id): 0.01 for r in requests},
                               {(r.scene_id, r.im_id): (W, H) for r in requests})

    monkeypatch.setattr(run, "run_model", oracle)
    s = _run(["--checkpoint", str(ckpt[0]), "--data", str(tiny_bop), "--split", "test", "--iterations", "2"], capsys)
    keys = ["add_s_0.02d", "add_s_0.05d", "add_s_0.1d", "auc_add_s_10cm", "2deg2cm", "5deg5cm", "ar_mssd", "ar_mspd"]
    if s["ar_vsd"]["available"]:
        keys += ["ar_vsd", "ar"]
    for k in keys:
        assert s["iterations"]["2"]["overall"][k] == pytest.approx(100.0), k
        assert s["iterations"]["0"]["overall"][k] == pytest.approx(0.0), k
        for o in ("1", "2", "3"):
            assert s["iterations"]["1"]["per_object"][o][k] == pytest.approx(100.0), (o, k)
    assert s["iterations"]["2"]["mean_over_objects"]["add_s_0.1d"] == pytest.approx(100.0)
    # the ceilings name the part that fails: iteration 0 is 1 m off sideways at the true depth
    c0, c2 = s["iterations"]["0"]["ceilings"], s["iterations"]["2"]["ceilings"]
    assert c0["n"] == c2["n"] == s["iterations"]["0"]["overall"]["n"]
    assert (c0["as_estimated"], c0["true_depth"], c0["true_rotation"]) == (0.0, 0.0, 0.0)
    assert c0["true_translation"] == c0["depth_within"] == 100.0 and c0["median_depth_error"] == 0.0
    assert all(c2[k] == 100.0 for k in ("as_estimated", "true_depth", "true_translation", "true_rotation",
                                        "depth_within"))


def test_eval_cli_detections_and_iterations(ckpt, tiny_bop, tmp_path, capsys):
    dets = [{"scene_id": 7, "image_id": 1, "category_id": 1, "bbox": [10, 20, 40, 40], "score": 0.9},
            {"scene_id": 7, "image_id": 1, "category_id": 1, "bbox": [0, 0, 20, 20], "score": 0.1},  # dropped
            {"scene_id": 7, "image_id": 4, "category_id": 3, "bbox": [50, 30, 60, 60], "score": 0.7}]
    det_file = tmp_path / "dets.json"
    det_file.write_text(json.dumps(dets))
    s = _run(["--checkpoint", str(ckpt[0]), "--data", str(tiny_bop / "test"), "--boxes", str(det_file),
              "--iterations", "1", "--no-vsd", "--summary", str(tmp_path / "s.json")], capsys)
    assert s["boxes"]["source"] == "detections" and s["boxes"]["file"] == str(det_file)
    assert sorted(s["iterations"]) == ["0", "1"] and s["final_iteration"] == 1
    assert s["n_estimates"] == 2  # inst_count best per target; targets without detections are misses
    assert s["iterations"]["1"]["overall"]["n"] == 4
    assert s["ar_vsd"] == {**s["ar_vsd"], "available": False, "reason": "disabled (--no-vsd)"}
    assert json.loads((tmp_path / "s.json").read_text())["iterations"].keys() == s["iterations"].keys()


def test_eval_cli_rejects_bad_boxes(ckpt, tiny_bop, capsys):
    assert run.main(["--checkpoint", str(ckpt[0]), "--data", str(tiny_bop), "--split", "test",
                     "--boxes", "nope.json"]) == 2
    assert "--boxes" in capsys.readouterr().err


def test_eval_cli_table_output(ckpt, tiny_bop, capsys):
    rc = run.main(["--checkpoint", str(ckpt[0]), "--data", str(tiny_bop), "--split", "test",
                   "--iterations", "0", "--no-vsd", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "boxes: gt" in out and "auc_add_s_10cm" in out
    assert "with one part of the pose true" in out and "true_depth" in out and "median_depth_error" in out


LMO = Path(__file__).resolve().parents[1].parent / "shared" / "lmo"


@pytest.mark.lmo
@pytest.mark.skipif(not (LMO / "real-dev").is_dir(), reason="needs ../shared/lmo")
def test_eval_cli_lmo_real_dev_smoke(tmp_path, capsys):
    """Random weights over the 8 LM-O objects: only the plumbing (targets file, 8 objects, 10 images)."""
    from crt6d.model.checkpoint import make_random_checkpoint
    from crt6d.model.objects import ObjectSet

    objects = ObjectSet.from_bop_models(LMO / "models", n_keypoints=8, n_points=300)
    ck = make_random_checkpoint(tmp_path / "lmo.safetensors", preset="tiny", objects=objects)
    s = _run(["--checkpoint", str(ck), "--data", str(LMO), "--split", "real-dev", "--iterations", "1",
              "--max-images", "2", "--batch", "8"], capsys)
    assert s["targets"]["source"].endswith("test_targets_bop19.json")
    assert s["n_images"] == 2 and s["n_estimates"] == 16
    assert s["ar_vsd"]["available"] is False and "depth" in s["ar_vsd"]["reason"]


def test_iteration_csv_names():
    assert run._iteration_csv_path(Path("/o/crt6d_lmo-test.csv"), 2) == Path("/o/crt6dit2_lmo-test.csv")
    results.parse_result_filename(run._iteration_csv_path(Path("crt6d_lmo-test.csv"), 0))
    assert run._iteration_csv_path(Path("/o/results.csv"), 1) == Path("/o/results.iter1.csv")


def test_gt_box_jitter_is_seeded_and_bounded():
    rng = np.random.default_rng(3)
    for _ in range(100):
        x, y, w, h = run.jitter_bbox((100, 50, 40, 20), 0.1, rng)
        assert abs(x + w / 2 - 120) <= 4.0 + 1e-9 and abs(y + h / 2 - 60) <= 2.0 + 1e-9
        assert 0.9 * 40 - 1e-9 <= w <= 1.1 * 40 + 1e-9 and w / h == pytest.approx(2.0)
    a = run.jitter_bbox((0, 0, 10, 10), 0.2, np.random.default_rng(1))
    assert a == run.jitter_bbox((0, 0, 10, 10), 0.2, np.random.default_rng(1))
    assert run.jitter_bbox((1, 2, 3, 4), 0.0, rng) == (1.0, 2.0, 3.0, 4.0)


def test_eval_init_gt_noise_refine_only(ckpt, tiny_bop, capsys):
    base = ["--checkpoint", str(ckpt[0]), "--data", str(tiny_bop), "--split", "test", "--no-vsd"]
    # zero noise: iteration 0 is the ground truth itself, so every valid target is exact there
    s = _run(base + ["--init-gt-noise", "0", "0", "0"], capsys)
    it0 = s["iterations"]["0"]["overall"]
    assert it0["add_s_0.02d"] == 100.0 and it0["2deg2cm"] == 100.0, it0
    assert s["boxes"]["init"]["sigma_rot_deg"] == 0.0
    # 15 deg / 5% / 10% noise: iteration 0 is no longer exact, and the noise is seeded
    a = _run(base + ["--init-gt-noise", "15", "0.05", "0.1", "--seed", "3"], capsys)
    b = _run(base + ["--init-gt-noise", "15", "0.05", "0.1", "--seed", "3"], capsys)
    assert a["iterations"]["0"]["overall"]["2deg2cm"] < 100.0
    assert a["iterations"] == b["iterations"]
    assert run.main(base + ["--init-gt-noise", "1", "-1", "0"]) == 2


def test_eval_hold_from_truth_counts_the_drift(ckpt, tiny_bop, monkeypatch, capsys):
    """hold_from_truth starts each crop from its exact true pose: with a stand-in network that returns
    its start at iteration 0 and then shifts it sideways by 0.06, 2 and 3 diameters, the targets
    within 0.1 d are 100 / 100 / 0 / 0 %, the depth drift stays 0 and the rotation drift 0."""
    objects = ckpt[1]
    diam = {int(o): float(d) for o, d in zip(objects.obj_ids, objects.diameters)}
    real_run = run.run_model

    def drifting(core, images, requests, n_iter, batch, progress):
        if any(r.init_R is None for r in requests):  # the main pass: the real (random) network
            return real_run(core, images, requests, n_iter, batch, progress)
        T = (n_iter if n_iter is not None else 3) + 1
        R = np.stack([np.stack([r.init_R] * T) for r in requests])
        shift = [0.0, 0.06, 2.0, 3.0]
        t = np.stack([np.stack([r.init_t + [shift[k] * diam[r.obj_id], 0.0, 0.0] for k in range(T)])
                      for r in requests])
        return run.Predictions(R, t, {(r.scene_id, r.im_id): 0.01 for r in requests},
                               {(r.scene_id, r.im_id): (W, H) for r in requests})

    monkeypatch.setattr(run, "run_model", drifting)
    base = ["--checkpoint", str(ckpt[0]), "--data", str(tiny_bop), "--split", "test", "--no-vsd"]
    s = _run(base, capsys)
    hold = s["hold_from_truth"]["iterations"]
    assert [hold[str(i)]["add_s_0.1d"] for i in range(4)] == [100.0, 100.0, 0.0, 0.0]
    assert all(hold[str(i)]["n"] == 4 for i in range(4))
    assert all(abs(hold[str(i)]["median_depth_drift_pct"]) < 1e-6 for i in range(4))
    assert all(hold[str(i)]["median_rotation_drift_deg"] < 1e-3 for i in range(4))
    # the table prints the figure; --no-hold and refine-only evaluations leave it out
    assert run.main(base + ["--no-progress"]) == 0
    assert "started from the true pose" in capsys.readouterr().out
    assert _run(base + ["--no-hold"], capsys)["hold_from_truth"] is None
    assert _run(base + ["--init-gt-noise", "0", "0", "0"], capsys)["hold_from_truth"] is None


def test_eval_hold_from_truth_real_network_starts_at_the_truth(ckpt, tiny_bop, capsys):
    s = _run(["--checkpoint", str(ckpt[0]), "--data", str(tiny_bop), "--split", "test", "--no-vsd"], capsys)
    hold = s["hold_from_truth"]["iterations"]
    assert sorted(hold) == ["0", "1", "2", "3"]
    assert hold["0"]["add_s_0.1d"] == 100.0 and hold["0"]["median_depth_drift_pct"] < 1e-6
    assert all(0.0 <= d["add_s_0.1d"] <= 100.0 for d in hold.values())
