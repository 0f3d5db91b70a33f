"""The bundled default model: it loads without meshes, is small and safe, and is accurate on fresh renders."""

import json

import pytest

from crt6d.model.checkpoint import default_checkpoint_path, load_checkpoint, read_metadata

LMO_IDS = [1, 5, 6, 8, 9, 10, 11, 12]
# What the floors guard: the bundled model must stay well above chance on 12 fresh LM-O renders (seed
# 424242, 3 scenes of 4, ground-truth boxes, 52 targets on an AMD EPYC), scored at the final refinement
# iteration. A seed reproduces the renders only on the same machine and renderer version, so the numbers
# move a little between machines. Reference points: a random-weight model scored an AUC of ADD(-S) of
# 10.8% and ADD(-S)@0.1d 3.1% on an earlier 6-image set; the bundled model scores 47.5% and 17.3% (9 of
# 52) here. The floors sit two targets and four points under it: ADD(-S)@0.1d of 13.0% needs at least 7
# of the 52 targets. Raise both when a better model is bundled; its accuracy on the full test splits,
# and that of the models before it, is in docs/training.md.
AUC_FLOOR = 43.5
ADD_S_FLOOR = 13.0


@pytest.fixture(scope="module")
def bundled():
    path = default_checkpoint_path()
    assert path.exists(), f"{path} missing: the bundled default model is part of the repository"
    return path


def test_bundled_checkpoint_loads(bundled):
    assert bundled.stat().st_size <= 50 * 1024 * 1024
    meta = read_metadata(bundled)
    assert json.loads(meta["extra"]).get("random_weights") is not True
    loaded = load_checkpoint(bundled)
    assert loaded.objects.obj_ids == LMO_IDS
    assert loaded.objects.names[3] == "driller"
    assert [len(s) > 1 for s in loaded.objects.symmetries] == [False] * 5 + [True, True, False]


def _final_iteration(checkpoint, tmp_path, data_args, csv_name) -> dict:
    """``crt6d eval`` of the checkpoint; the overall scores of its last refinement iteration."""
    from crt6d.model.eval.run import main as eval_main

    summary = tmp_path / "summary.json"
    assert eval_main(["--checkpoint", str(checkpoint), *data_args, "--no-progress",
                      "--out", str(tmp_path / csv_name), "--summary", str(summary)]) == 0
    it = json.loads(summary.read_text())["iterations"]
    return it[str(max(int(k) for k in it))]["overall"]


@pytest.mark.slow
def test_bundled_model_accuracy_on_fresh_renders(bundled, lmo_dir, tmp_path):
    from crt6d.model.data.synth import main as synth_main

    data = tmp_path / "renders"
    assert synth_main(["--models", str(lmo_dir / "models"), "--out", str(data), "--scenes", "3",
                       "--images-per-scene", "4", "--seed", "424242", "--workers", "1", "--no-progress"]) == 0
    final = _final_iteration(bundled, tmp_path, ["--data", str(data), "--no-vsd"], "crt6d_lmosynth-test.csv")
    assert final["n"] >= 40
    assert final["auc_add_s_10cm"] >= AUC_FLOOR, final
    assert final["add_s_0.1d"] >= ADD_S_FLOOR, final


# Real photos: the 10 real-dev LM-O photos (75 targets, ground-truth boxes), scored at the final
# iteration at the served precision (bf16 on processors with AMX, fp32 elsewhere). One target is 1.33
# points of ADD(-S)@0.1d; the floors sit three targets and four AUC points under the bundle's figures
# (docs/training.md), so a model that no longer finds the objects in photos fails here even when it
# still scores on renders.
REAL_AUC_FLOOR = 36.0  # bundled model: 40.1 (fp32), 40.0 (bf16)
REAL_ADD_S_FLOOR = 9.0  # bundled model: 13.3, 10 targets of 75 (fp32 and bf16)


@pytest.mark.slow
def test_bundled_model_accuracy_on_real_photos(bundled, lmo_dir, tmp_path):
    if not (lmo_dir / "real-dev" / "test_targets_bop19.json").exists():
        pytest.skip("real-dev photos not present")
    final = _final_iteration(bundled, tmp_path, ["--data", str(lmo_dir), "--split", "real-dev"], "crt6d_lmo-test.csv")
    assert final["n"] == 75
    assert final["auc_add_s_10cm"] >= REAL_AUC_FLOOR, final
    assert final["add_s_0.1d"] >= REAL_ADD_S_FLOOR, final
