"""Training: the loss falls on a tiny procedural dataset; resume reproduces uninterrupted training."""

import csv

import pytest
import torch
from safetensors.torch import load_file

from crt6d.model.train.loop import main as train_main


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from crt6d.model.data.synth import main as synth_main

    out = tmp_path_factory.mktemp("synth")
    rc = synth_main(["--models", "procedural", "--out", str(out), "--scenes", "1", "--images-per-scene", "3",
                     "--seed", "5", "--width", "160", "--height", "120", "--workers", "1", "--no-progress"])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def one_image(tmp_path_factory):
    from crt6d.model.data.synth import main as synth_main

    out = tmp_path_factory.mktemp("synth1")
    assert synth_main(["--models", "procedural", "--out", str(out), "--scenes", "1", "--images-per-scene", "1",
                       "--seed", "2", "--width", "160", "--height", "120", "--workers", "1", "--no-progress"]) == 0
    return out


def _args(data, out, *extra):
    return ["--data", str(data), "--models", "procedural", "--preset", "tiny", "--out", str(out), "--workers", "0",
            "--amp", "off", "--quiet", "--seed", "1", "--threads", "1", *extra]


def _log(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_loss_falls(one_image, tmp_path):
    """Every batch is the whole (un-augmented) image's set of instances, so the loss must fall fast."""
    from crt6d.model.data.bop import BopDataset
    from crt6d.model.data.dataset import SampleConfig, TrainSamples
    from crt6d.model.objects import procedural_object_set

    n = len(TrainSamples(BopDataset(one_image), procedural_object_set(n_keypoints=8), SampleConfig(input_size=64)))
    assert n >= 2
    rc = train_main(_args(one_image, tmp_path / "run", "--iters", "40", "--batch", str(n), "--lr", "1e-2",
                          "--no-augment", "--lambda-schedule", "constant", "--log-every", "1", "--ckpt-every", "40"))
    assert rc == 0
    rows = _log(tmp_path / "run" / "log.csv")
    assert len(rows) == 40
    first = sum(float(rows[0][f"L{i}"]) for i in range(4))
    last = sum(float(r[f"L{i}"]) for r in rows[-3:] for i in range(4)) / 3
    assert last < 0.6 * first, (first, last)  # measured: about 0.45
    assert (tmp_path / "run" / "model.safetensors").exists()


@pytest.mark.slow
@pytest.mark.parametrize("optim,aux,restart", [("ranger", "0", "0"), ("adamw", "1", "0.5")])
def test_resume_reproduces_uninterrupted(tiny_data, tmp_path, optim, aux, restart):
    common = ["--iters", "8", "--batch", "4", "--lr", "1e-3", "--log-every", "2", "--ckpt-every", "100",
              "--optim", optim, "--aux", aux, "--refine-from-gt", restart, "--perturb", "5", "0.02", "0.05"]
    assert train_main(_args(tiny_data, tmp_path / "a", *common)) == 0
    assert train_main(_args(tiny_data, tmp_path / "b", *common, "--stop-after", "3")) == 0
    assert train_main(_args(tiny_data, tmp_path / "b", *common, "--resume")) == 0
    a = load_file(str(tmp_path / "a" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "model.safetensors"))
    assert a.keys() == b.keys()
    diff = max((a[k].float() - b[k].float()).abs().max().item() for k in a)
    assert diff == 0.0, diff
    la, lb = _log(tmp_path / "a" / "log.csv"), _log(tmp_path / "b" / "log.csv")
    assert [r["loss"] for r in la] == [r["loss"] for r in lb]
    if aux != "0":  # the auxiliary head trains but stays out of the servable checkpoint
        assert float(la[-1]["aux_mask"]) > 0 and float(la[-1]["aux_xyz"]) > 0
        assert not any(k.startswith("aux") for k in a)


@pytest.mark.slow
def test_resume_without_iters_keeps_the_runs_schedule(tiny_data, tmp_path):
    """A plain --resume finishes the run's own --iters (it once fell back to the default 20000, so the
    lr never annealed); a new --iters still stretches it."""
    import json

    common = ["--batch", "4", "--log-every", "1", "--ckpt-every", "100"]
    run = tmp_path / "a"
    assert train_main(_args(tiny_data, run, "--iters", "4", *common, "--stop-after", "2")) == 0
    assert train_main(_args(tiny_data, run, *common, "--resume", "--stop-after", "6")) == 0
    assert [int(r["step"]) for r in _log(run / "log.csv")] == [1, 2, 3, 4]
    assert json.loads(torch.load(run / "state.pt", weights_only=True)["hparams"])["iters"] == 4
    assert train_main(_args(tiny_data, run, *common, "--resume", "--iters", "5")) == 0
    assert [int(r["step"]) for r in _log(run / "log.csv")] == [1, 2, 3, 4, 5]


@pytest.mark.slow
def test_perturb_sets_the_restart_noise(tiny_data, tmp_path):
    """--refine-from-gt 1: the refiners (near the identity at initialisation) start from the ground truth
    perturbed by --perturb, so the logged rotation error after refiner 1 follows the noise."""
    import json

    common = ["--iters", "2", "--batch", "4", "--log-every", "1", "--ckpt-every", "100", "--lr", "0",
              "--refine-from-gt", "1"]
    assert train_main(_args(tiny_data, tmp_path / "a", "--perturb", "0", "0", "0", *common)) == 0
    assert train_main(_args(tiny_data, tmp_path / "b", "--perturb", "20", "0.05", "0.1", *common)) == 0
    re_a = max(float(r["re1_deg"]) for r in _log(tmp_path / "a" / "log.csv"))
    re_b = min(float(r["re1_deg"]) for r in _log(tmp_path / "b" / "log.csv"))
    assert re_a < 3.0 < 15.0 < re_b, (re_a, re_b)  # 20 deg per axis: ~32 deg mean angle
    hp = json.loads(torch.load(tmp_path / "b" / "state.pt", weights_only=True)["hparams"])
    assert hp["perturb"] == [20.0, 0.05, 0.1]


def test_gamma_weights_weigh_the_logged_loss_and_are_stored(tiny_data, tmp_path):
    """--gamma-weights reaches the objective (same batches at lr 0: a heavier depth term gives a larger
    loss on every row), is stored in the run, and a --resume can change it."""
    import json

    common = ["--iters", "3", "--batch", "4", "--log-every", "1", "--ckpt-every", "100", "--lr", "0"]
    assert train_main(_args(tiny_data, tmp_path / "a", *common)) == 0
    assert train_main(_args(tiny_data, tmp_path / "b", *common, "--gamma-weights", "1", "1", "3",
                            "--stop-after", "2")) == 0
    rows_a, rows_b = _log(tmp_path / "a" / "log.csv"), _log(tmp_path / "b" / "log.csv")
    assert all(float(b["L0"]) > float(a["L0"]) for a, b in zip(rows_a, rows_b)), (rows_a, rows_b)
    state = tmp_path / "b" / "state.pt"
    assert json.loads(torch.load(state, weights_only=True)["hparams"])["gamma_weights"] == [1.0, 1.0, 3.0]
    assert train_main(_args(tiny_data, tmp_path / "b", *common, "--resume", "--gamma-weights", "1", "1", "2")) == 0
    assert json.loads(torch.load(state, weights_only=True)["hparams"])["gamma_weights"] == [1.0, 1.0, 2.0]


@pytest.mark.slow
def test_cascade_trust_turned_on_at_resume(tiny_data, tmp_path):
    """--cascade-trust is stored in the run, can be switched on at --resume, and the log gains its
    trusted-fraction columns (earlier rows left blank) without losing a row."""
    import json

    common = ["--iters", "4", "--batch", "4", "--log-every", "1", "--ckpt-every", "100", "--refine-from-gt", "1",
              "--perturb", "0", "0", "0"]
    run = tmp_path / "a"
    assert train_main(_args(tiny_data, run, *common, "--stop-after", "2")) == 0
    assert "trusted2" not in _log(run / "log.csv")[0]
    assert train_main(_args(tiny_data, run, *common, "--resume", "--cascade-trust", "0.1")) == 0
    rows = _log(run / "log.csv")
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert rows[0]["trusted2"] == "" and rows[1]["trusted3"] == ""
    # restarts from the exact ground truth: refiner 1 leaves every crop close, so all are trusted
    assert all(float(r[f"trusted{i}"]) == 1.0 for r in rows[2:] for i in (2, 3))
    hp = json.loads(torch.load(run / "state.pt", weights_only=True)["hparams"])
    assert hp["cascade_trust"] == 0.1


@pytest.mark.slow
def test_init_from_checkpoint(tiny_data, tmp_path):
    common = ["--iters", "2", "--batch", "4", "--log-every", "1", "--ckpt-every", "100"]
    assert train_main(_args(tiny_data, tmp_path / "a", *common)) == 0
    a = tmp_path / "a" / "model.safetensors"
    assert train_main(_args(tiny_data, tmp_path / "b", "--init", str(a), "--lr", "0", *common)) == 0
    wa, wb = load_file(str(a)), load_file(str(tmp_path / "b" / "model.safetensors"))
    # lr 0: the weights are the initial checkpoint's (BatchNorm running stats still move)
    same = [k for k in wa if "running" not in k and "num_batches" not in k]
    assert all(torch.equal(wa[k], wb[k]) for k in same)


@pytest.mark.slow
def test_init_with_reinit_and_override(tiny_data, tmp_path):
    """--reinit keeps the init's weights except the named prefixes; --override changes its config."""
    import json

    from safetensors import safe_open

    common = ["--iters", "2", "--batch", "4", "--log-every", "1", "--ckpt-every", "100", "--lr", "0"]
    assert train_main(_args(tiny_data, tmp_path / "a", "--override", '{"head_activation": "relu"}', *common)) == 0
    a = tmp_path / "a" / "model.safetensors"
    assert train_main(_args(tiny_data, tmp_path / "b", "--init", str(a), "--override", '{"head_activation": "layernorm_gelu"}',
                            "--reinit", "refiners", "query_", "--seed", "7", *common)) == 0
    b = tmp_path / "b" / "model.safetensors"
    wa, wb = load_file(str(a)), load_file(str(b))
    fresh = [k for k in wa if k.startswith(("model.refiners", "model.query_"))]
    kept = [k for k in wa if k not in fresh and "running" not in k and "num_batches" not in k]
    assert fresh and kept
    assert all(torch.equal(wa[k], wb[k]) for k in kept)
    for k in ("model.query_kp.weight", "model.refiners.0.head.0.weight", "model.refiners.2.self_attn1.in_proj_weight"):
        assert not torch.equal(wa[k], wb[k]), k  # freshly drawn (another seed), not the init's
    with safe_open(str(b), "pt") as f:
        assert json.loads(f.metadata()["config"])["head_activation"] == "layernorm_gelu"
    with pytest.raises(SystemExit, match="does not fit"):  # a prefix that leaves the init's refiners unloaded
        train_main(_args(tiny_data, tmp_path / "c", "--init", str(a), "--override", '{"n_refiners": 2}', *common))


@pytest.mark.slow
def test_freeze_trains_only_the_rest(tiny_data, tmp_path):
    """--freeze backbone coarse: those weights and their BatchNorm statistics stay the init's; the refiners move."""
    common = ["--iters", "3", "--batch", "4", "--log-every", "1", "--ckpt-every", "100"]
    assert train_main(_args(tiny_data, tmp_path / "a", "--lr", "0", *common)) == 0
    a = tmp_path / "a" / "model.safetensors"
    assert train_main(_args(tiny_data, tmp_path / "b", "--init", str(a), "--freeze", "backbone", "coarse",
                            "--optim", "adamw", "--lr", "1e-3", "--refine-from-gt", "1", *common)) == 0
    wa, wb = load_file(str(a)), load_file(str(tmp_path / "b" / "model.safetensors"))
    frozen = [k for k in wa if k.startswith(("model.backbone", "model.coarse"))]
    assert any("running_mean" in k for k in frozen)
    assert all(torch.equal(wa[k], wb[k]) for k in frozen)
    assert not torch.equal(wa["model.refiners.0.head.3.weight"], wb["model.refiners.0.head.3.weight"])
    with pytest.raises(SystemExit, match="nothing to train"):
        train_main(_args(tiny_data, tmp_path / "c", "--init", str(a), "--freeze", "backbone", "coarse", "refiners",
                         "query_", *common))


@pytest.mark.slow
def test_init_into_a_shared_refiner(tiny_data, tmp_path):
    """--override share_refiners on a cascade init: the one refiner starts as the init's refiner 1 and
    learns from every iteration's loss."""
    import json

    from safetensors import safe_open

    common = ["--iters", "2", "--batch", "4", "--log-every", "1", "--ckpt-every", "100"]
    assert train_main(_args(tiny_data, tmp_path / "a", "--lr", "0", *common)) == 0
    a = tmp_path / "a" / "model.safetensors"
    tie = '{"share_refiners": true, "restart_query": true}'
    assert train_main(_args(tiny_data, tmp_path / "b", "--init", str(a), "--override", tie, "--lr", "0", *common)) == 0
    wa, wb = load_file(str(a)), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert "model.refiners.2.head.3.weight" in wa and not any(k.startswith("model.refiners.1.") for k in wb)
    assert torch.equal(wa["model.refiners.0.head.3.weight"], wb["model.refiners.0.head.3.weight"])
    with safe_open(str(tmp_path / "b" / "model.safetensors"), "pt") as f:
        cfg = json.loads(f.metadata()["config"])
    assert cfg["share_refiners"] and cfg["restart_query"] and cfg["n_refiners"] == 3
    assert train_main(_args(tiny_data, tmp_path / "c", "--init", str(a), "--override", tie, "--optim", "adamw",
                            "--lr", "1e-3", "--refine-from-gt", "1", *common)) == 0
    wc = load_file(str(tmp_path / "c" / "model.safetensors"))
    assert not torch.equal(wa["model.refiners.0.head.3.weight"], wc["model.refiners.0.head.3.weight"])
