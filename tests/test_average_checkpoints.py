"""scripts/average_checkpoints.py: the uniform average of checkpoints, checked tensor by tensor."""

import torch


def test_average_is_the_mean_of_every_weight(script, tmp_path):
    from crt6d.model.checkpoint import load_checkpoint, make_random_checkpoint

    paths = [make_random_checkpoint(tmp_path / f"c{i}.safetensors", preset="tiny", seed=i) for i in range(3)]
    out = tmp_path / "avg.safetensors"
    assert script("average_checkpoints").main([str(p) for p in paths] + ["--out", str(out)]) == 0
    states = [load_checkpoint(p).model.state_dict() for p in paths]
    avg = load_checkpoint(out)
    assert avg.meta["averaged_from"] == [str(p) for p in paths]
    checked = 0
    for k, v in avg.model.state_dict().items():
        if v.is_floating_point():
            want = (states[0][k].double() + states[1][k].double() + states[2][k].double()) / 3
            torch.testing.assert_close(v.double(), want, rtol=0, atol=1e-6)
            checked += int(not torch.equal(states[0][k], states[1][k]))
    assert checked > 10  # the seeds gave different weights, so the mean was really taken


def test_average_refuses_a_different_model(script, tmp_path, capsys):
    from crt6d.model.checkpoint import make_random_checkpoint

    a = make_random_checkpoint(tmp_path / "a.safetensors", preset="tiny")
    b = make_random_checkpoint(tmp_path / "b.safetensors", preset="tiny", n_refiners=2)
    assert script("average_checkpoints").main([str(a), str(b), "--out", str(tmp_path / "x.safetensors")]) == 2
    assert "config differs" in capsys.readouterr().err
    assert not (tmp_path / "x.safetensors").exists()
