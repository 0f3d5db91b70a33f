"""One refiner run at every iteration (``share_refiners``, ``restart_query``), and tying a trained
cascade's refiner 1 into one (``tie_refiners``, ``scripts/bundle_default_model.py --tie-refiners``)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from crt6d.model.checkpoint import load_checkpoint, make_random_checkpoint, save_checkpoint, tie_refiners
from crt6d.model.config import get_preset
from crt6d.model.network import CRT6D, build_model
from crt6d.model.objects import procedural_object_set

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def objects():
    return procedural_object_set(n_keypoints=8, n_points=300)


def batch(n, s=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]]).expand(n, 3, 3).clone()
    box = torch.cat([torch.rand(n, 2, generator=g) * 200 + 200, torch.rand(n, 1, generator=g) * 100 + 80], 1)
    return torch.rand(n, 3, s, s, generator=g), torch.arange(n) % 3, box, K


def shared_model(objects, restart=True, n=3):
    torch.manual_seed(1)
    cfg = get_preset("tiny", n_refiners=n, share_refiners=True, restart_query=restart)
    return build_model(cfg, objects).eval()


def test_one_module_many_iterations(objects):
    model = shared_model(objects)
    assert len(model.refiners) == 1 and model.n_iterations == 3
    assert not any(k.startswith("refiners.1.") for k in model.state_dict())
    imgs, idx, box, K = batch(4)
    with torch.no_grad():
        out = model(imgs, idx, box, K)
        assert out.R.shape[1] == 4
        assert model(imgs, idx, box, K, n_iter=2).R.shape[1] == 3
        with pytest.raises(ValueError, match=r"n_iter must be in \[0, 3\]"):
            model(imgs, idx, box, K, n_iter=4)
    # the iterations do move the pose (the one refiner is applied each time, not once)
    assert all(not torch.allclose(out.R[:, i], out.R[:, i + 1]) for i in range(3))


def test_restart_equals_single_steps_from_the_previous_pose(objects):
    """Independent reference: with restart_query each iteration is the 1-step cascade restarted from the
    previous iteration's pose (the pose round-trips through t -> gamma -> t)."""
    model = shared_model(objects)
    imgs, idx, box, K = batch(3, seed=5)
    with torch.no_grad():
        full = model(imgs, idx, box, K)
        R, t = full.R[:, 0], full.t[:, 0]
        for i in range(1, 4):
            step = model(imgs, idx, box, K, init_R=R, init_t=t, n_iter=1)
            R, t = step.R[:, 1], step.t[:, 1]
            assert torch.allclose(R, full.R[:, i], atol=1e-4), i
            assert torch.allclose(t, full.t[:, i], rtol=1e-4, atol=1e-2), i
        # without the restart the carried queries make iterations 2.. differ from the restarted steps
        carried = shared_model(objects, restart=False)
        carried.load_state_dict(model.state_dict())
        c = carried(imgs, idx, box, K)
    assert torch.allclose(c.R[:, 1], full.R[:, 1], atol=1e-5)
    assert not torch.allclose(c.R[:, 2], full.R[:, 2], atol=1e-4)


def test_module_count_is_checked(objects):
    cfg = get_preset("tiny", n_refiners=3)
    m = build_model(cfg, objects)
    with pytest.raises(ValueError, match="2 refiner modules for 3 iterations"):
        CRT6D(backbone=m.backbone, coarse=m.coarse, refiners=list(m.refiners)[:2], keypoints=m.keypoints,
              diameters=m.diameters, input_size=64, d_model=cfg.d_model, n_iterations=3)


def test_tie_refiners_keeps_refiner_one(objects, tmp_path):
    path = make_random_checkpoint(tmp_path / "a.safetensors", preset="tiny", objects=objects, seed=3)
    loaded = load_checkpoint(path)
    tied = tie_refiners(loaded)
    assert tied.config.share_refiners and tied.config.restart_query and len(tied.model.refiners) == 1
    imgs, idx, box, K = batch(3, seed=2)
    with torch.no_grad():
        a, b = loaded.model(imgs, idx, box, K), tied.model(imgs, idx, box, K)
    # coarse pose and refiner 1's step are the original's; later steps reuse refiner 1
    assert torch.allclose(a.R[:, :2], b.R[:, :2], atol=1e-6) and torch.allclose(a.t[:, :2], b.t[:, :2], atol=1e-4)
    # the tied model survives a save / load round trip with its config
    out = save_checkpoint(tmp_path / "t.safetensors", tied.model, tied.config, tied.objects)
    back = load_checkpoint(out)
    assert back.config.share_refiners and len(back.model.refiners) == 1
    with torch.no_grad():
        assert torch.allclose(back.model(imgs, idx, box, K).R, b.R, atol=1e-6)


@pytest.mark.slow
def test_bundle_script_ties(tmp_path):
    path = make_random_checkpoint(tmp_path / "a.safetensors", preset="tiny", seed=4)
    out = tmp_path / "b.safetensors"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "bundle_default_model.py"), str(path), "--out", str(out),
                        "--tie-refiners"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    back = load_checkpoint(out)
    assert back.config.share_refiners and back.config.restart_query
    assert back.model.n_iterations == 3 and len(back.model.refiners) == 1
    assert json.loads(r.stdout)["bytes"] == out.stat().st_size
