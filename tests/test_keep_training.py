"""scripts/keep_training.py: legs chain on fresh render sets, a second call continues, scores pool both splits."""

import json

import pytest

from crt6d.model.train.loop import main as train_main


@pytest.fixture(scope="module")
def tiny_init(tmp_path_factory):
    """A tiny-preset checkpoint for the procedural objects (one training step on one render)."""
    from crt6d.model.data.synth import main as synth_main

    root = tmp_path_factory.mktemp("kt_init")
    assert synth_main(["--models", "procedural", "--out", str(root / "data"), "--scenes", "1", "--images-per-scene",
                       "1", "--seed", "2", "--width", "160", "--height", "120", "--workers", "1", "--no-progress"]) == 0
    assert train_main(["--data", str(root / "data"), "--models", "procedural", "--preset", "tiny", "--out",
                       str(root / "run"), "--workers", "0", "--amp", "off", "--quiet", "--threads", "1",
                       "--iters", "1", "--batch", "2"]) == 0
    return root / "run" / "model.safetensors"


def _argv(run, init, *extra):
    return ["--run", str(run), "--init", str(init), "--models", "procedural", "--scenes", "1",
            "--images-per-scene", "2", "--nice", "0", *extra,
            "--", "--workers", "0", "--amp", "off", "--quiet", "--threads", "1", "--batch", "2"]


def test_arguments_that_the_legs_own_are_refused(script, tmp_path, capsys):
    kt = script("keep_training")
    with pytest.raises(SystemExit):
        kt.parse_args(_argv(tmp_path, tmp_path / "x.safetensors") + ["--data", "elsewhere"])
    assert "--data after '--'" in capsys.readouterr().err


def test_dry_run_plans_leg_zero_from_init(script, tmp_path, capsys):
    kt = script("keep_training")
    assert kt.main(_argv(tmp_path / "run", tmp_path / "init.safetensors", "--dry-run", "--seed-base", "700",
                         "--first-leg-args", '--override \'{"input_size": 96}\' --reinit coarse.fc1')) == 0
    out = capsys.readouterr().out.splitlines()
    assert "--seed 700" in out[0] and str(tmp_path / "run" / "renders" / "set0") in out[0]
    assert f"--init {tmp_path / 'init.safetensors'}" in out[1] and "--resume" not in out[1]
    assert '--override {"input_size": 96} --reinit coarse.fc1' in out[1]
    assert "--seed 701" in out[2]
    # later legs start from the leg before and do not repeat leg 0's options
    args = kt.parse_args(_argv(tmp_path / "run", tmp_path / "init.safetensors", "--first-leg-args", "--reinit x"))
    assert "--reinit" not in kt.train_cmd(args, 1)


@pytest.mark.slow
def test_two_legs_chain_and_a_second_call_continues(script, tmp_path, tiny_init):
    kt = script("keep_training")
    run = tmp_path / "run"
    assert kt.main(_argv(run, tiny_init, "--legs", "1", "--leg-steps", "2", "--score-every", "0")) == 0
    assert kt.leg_step(run / "leg0") == 2
    assert (run / "renders" / "set0" / kt.DONE).is_file() and (run / "renders" / "set1" / kt.DONE).is_file()
    assert not (run / "leg1").exists()
    # the second call trains leg 1 from leg 0's weights, on set 1, which the first call rendered
    args = kt.parse_args(_argv(run, tiny_init, "--legs", "2", "--leg-steps", "2"))
    cmd = kt.train_cmd(args, kt.first_open_leg(args))
    assert f"--init {run / 'leg0' / 'model.safetensors'}" in " ".join(cmd)
    assert f"--data {run / 'renders' / 'set1'}" in " ".join(cmd)
    assert kt.main(_argv(run, tiny_init, "--legs", "2", "--leg-steps", "2", "--score-every", "0")) == 0
    assert kt.leg_step(run / "leg1") == 2
    cfg = json.loads((run / "leg1" / "config.json").read_text())["train"]
    assert cfg["data"] == [str(run / "renders" / "set1")]
    assert cfg["init"] == str(run / "leg0" / "model.safetensors")
    # everything done: a third call has nothing to run
    assert kt.main(_argv(run, tiny_init, "--legs", "2", "--leg-steps", "2")) == 0
    assert not (run / "renders" / "set3").exists()


def _summary(n, add01, hold, mspd):
    return {"iterations": {str(i): {"overall": {"n": n, "add_s_0.1d": a, "ar_mspd": mspd}} for i, a in enumerate(add01)},
            "hold_from_truth": {"iterations": {str(i): {"add_s_0.1d": h} for i, h in enumerate(hold)}}}


def test_scores_pool_both_splits_and_test_the_pooled_pairs(script, tmp_path):
    kt = script("keep_training")
    row = kt.pooled_row({"real-dev": _summary(75, [0, 20.0], [100, 40.0], 50.0),
                         "real-val": _summary(25, [0, 60.0], [100, 80.0], 30.0)},
                        {"real-dev": {"only_a": 9, "only_b": 1}, "real-val": {"only_a": 3, "only_b": 0}})
    assert row["targets"] == 100
    assert row["add01"] == [0.0, 30.0]  # (15 + 15) / 100
    assert row["hold"] == [100.0, 50.0]
    assert row["ar_mspd"] == pytest.approx(45.0)
    assert (row["only_new"], row["only_init"]) == (12, 1)
    assert row["p"] == pytest.approx(0.0034, abs=1e-4)  # exact McNemar, 1 of 13 discordant
    kt.write_scores(tmp_path, {"time": "2026-01-01 00:00", "leg": 0, "step": 50, **row})
    table = (tmp_path / "scores.md").read_text()
    assert "| 2026-01-01 00:00 | 0 | 50 | 100 | 0.0 / 30.0 | 45.0 | 100.0 / 50.0 | 12 / 1, p 0.00342 |" in table
