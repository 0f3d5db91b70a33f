"""The objective: symmetric rotation loss, lambda schedule, Ranger/Lookahead, checkpoint round trip."""

import numpy as np
import torch

from crt6d.model import geometry as G
from crt6d.model.data.mesh import Mesh
from crt6d.model.network import PoseOutput
from crt6d.model.objects import ObjectSet
from crt6d.model.train.loss import PoseLoss, lambda_at
from crt6d.model.train.ranger import Ranger


def cyl_like():
    v = np.array([[x, y, z] for x in (-30, 30) for y in (-30, 30) for z in (-50, 50)], np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Mesh(v, f)


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)


def objects():
    sym = np.eye(4); sym[:3, :3] = rz(np.pi / 2)  # square prism: 90 degree symmetry about z
    infos = {1: {}, 2: {"symmetries_discrete": [sym.flatten().tolist()]}}
    return ObjectSet.from_meshes({1: cyl_like(), 2: cyl_like()}, infos, n_keypoints=8, n_points=300)


def output(R, gamma):
    B = R.shape[0]
    return PoseOutput(R=R[:, None], t=torch.zeros(B, 1, 3), gamma=gamma[:, None], kp2d=torch.zeros(B, 1, 8, 2), R_allo=R[:, None])


def test_symmetric_rotation_loss_is_zero_for_equivalent_pose():
    objs = objects()
    loss = PoseLoss(objs)
    R_gt = torch.from_numpy(rz(0.3))[None].repeat(2, 1, 1)
    R_est = torch.from_numpy(rz(0.3) @ rz(np.pi / 2))[None].repeat(2, 1, 1)
    lr = loss.rotation_loss(R_est[:, None], R_gt, torch.tensor([0, 1]))
    assert lr[0, 0] > 0.01  # asymmetric object: 90 degrees costs (metres)
    assert lr[1, 0] < 1e-6  # the declared symmetry costs nothing


def test_loss_is_l1_in_metres_and_gamma():
    objs = objects()
    loss = PoseLoss(objs, alpha=3.0)
    R = torch.eye(3)[None]
    g = torch.tensor([[0.1, -0.1, 0.5]])
    total, parts = loss(output(R, g + torch.tensor([[0.01, 0.02, 0.03]])), R, g, torch.tensor([0]), lam=0.5)
    assert abs(float(parts["L_pos"][0]) - 0.06) < 1e-6
    assert float(parts["L_R"][0]) < 1e-7
    assert abs(float(total) - 0.06) < 1e-6  # one iteration only: its loss is the total


def test_gamma_weights_scale_each_position_component():
    objs = objects()
    R = torch.eye(3)[None]
    g = torch.tensor([[0.1, -0.1, 0.5]])
    est = output(R, g + torch.tensor([[0.01, -0.02, 0.03]]))
    _, parts = PoseLoss(objs, gamma_weights=(1.0, 1.0, 4.0))(est, R, g, torch.tensor([0]), lam=0.5)
    assert abs(float(parts["L_pos"][0]) - (0.01 + 0.02 + 4 * 0.03)) < 1e-6
    _, parts = PoseLoss(objs, gamma_weights=(0.0, 0.0, 1.0))(est, R, g, torch.tensor([0]), lam=0.5)
    assert abs(float(parts["L_pos"][0]) - 0.03) < 1e-6
    try:
        PoseLoss(objs, gamma_weights=(1.0, -1.0, 1.0))
    except ValueError as e:
        assert "gamma_weights" in str(e)
    else:
        raise AssertionError("a negative weight was accepted")


def test_cascade_trust_drops_crops_whose_input_pose_is_far():
    objs = objects()
    B, T = 2, 4
    R_gt = torch.eye(3)[None].repeat(B, 1, 1)
    g = torch.zeros(B, 3)
    R = R_gt[:, None].repeat(1, T, 1, 1).clone()
    far = torch.from_numpy(rz(np.pi / 2))  # object 1 (index 0) has no symmetry: 90 degrees is far
    R[0, 1] = far  # crop 0: refiner 1 leaves it 90 degrees off, refiner 2 keeps it there
    R[0, 2] = far
    gamma = g[:, None].repeat(1, T, 1).clone()
    gamma[1, 2] = torch.tensor([0.0, 0.0, 0.1])  # crop 1: refiner 2 gets the depth wrong (input pose exact)
    out = PoseOutput(R=R, t=torch.zeros(B, T, 3), gamma=gamma, kp2d=torch.zeros(B, T, 8, 2), R_allo=R)
    idx = torch.tensor([0, 0])
    _, plain = PoseLoss(objs)(out, R_gt, g, idx, lam=0.5)
    _, trusted = PoseLoss(objs, trust=0.1)(out, R_gt, g, idx, lam=0.5)
    lr_far = float(PoseLoss(objs).rotation_loss(far[None, None], R_gt[:1], idx[:1]))
    assert lr_far > 0.1 * objs.diameters[0] / 1000  # far beyond the trust radius
    # coarse and refiner 1 see both crops
    assert torch.allclose(trusted["L_R"][:2], plain["L_R"][:2]) and float(trusted["L_R"][1]) > 0
    # refiner 2 (reads refiner 1's pose): crop 0 dropped, the mean is over crop 1 alone
    assert float(trusted["L_R"][2]) < 1e-7 and abs(float(plain["L_R"][2]) - lr_far / 2) < 1e-6
    assert abs(float(trusted["L_pos"][2]) - 0.1) < 1e-6 and abs(float(plain["L_pos"][2]) - 0.05) < 1e-6
    # refiner 3 reads refiner 2's pose: crop 0 still far, dropped
    assert trusted["trusted"].tolist() == [1.0, 1.0, 0.5, 0.5]


def test_lambda_schedule():
    assert lambda_at(0, 100, 3) == 0.0 and lambda_at(19, 100, 3) == 0.0
    assert abs(lambda_at(20, 100, 3) - 2 / 3) < 1e-9
    assert lambda_at(5, 100, 3, "coarse_first") == 1.0


def test_ranger_lookahead_interpolates():
    w = torch.nn.Parameter(torch.tensor([1.0]))
    opt = Ranger([w], lr=0.1, k=2, alpha=0.5)
    slow0 = w.detach().clone()
    for _ in range(2):
        opt.zero_grad(); (w * 1.0).sum().backward(); opt.step()
    # after k steps the weights equal slow0 + alpha * (fast - slow0), strictly between
    assert slow0.item() > w.item()
    state = opt.state_dict()
    opt2 = Ranger([torch.nn.Parameter(w.detach().clone())], lr=0.1, k=2, alpha=0.5)
    opt2.load_state_dict(state)
    assert opt2._steps == 2 and torch.equal(opt2._slow[0], opt._slow[0])


def test_checkpoint_round_trip(tmp_path):
    from crt6d.model.checkpoint import load_checkpoint, save_checkpoint, read_metadata
    from crt6d.model.config import get_preset
    from crt6d.model.network import build_model

    objs = objects()
    cfg = get_preset("tiny")
    torch.manual_seed(0)
    m = build_model(cfg, objs).eval()
    p = save_checkpoint(tmp_path / "m.safetensors", m, cfg, objs, extra={"step": 7})
    meta = read_metadata(p)
    assert meta["crt6d_format"] == "1"
    L = load_checkpoint(p)
    assert L.config == cfg and L.objects.obj_ids == [1, 2] and L.meta["step"] == 7
    assert len(L.objects.symmetries[1]) == 2
    np.testing.assert_array_equal(L.objects.keypoints, objs.keypoints)
    x = torch.rand(2, 3, 64, 64)
    K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]).expand(2, 3, 3)
    box = torch.tensor([[320.0, 240, 100], [300, 200, 80]])
    with torch.no_grad():
        a, b = m(x, torch.tensor([0, 1]), box, K), L.model(x, torch.tensor([0, 1]), box, K)
    assert torch.equal(a.R, b.R) and torch.equal(a.t, b.t)
    # bf16 storage halves the size and stays close
    p2 = save_checkpoint(tmp_path / "h.safetensors", m, cfg, objs, half=True)
    assert p2.stat().st_size < 0.6 * p.stat().st_size
    with torch.no_grad():
        c = load_checkpoint(p2).model(x, torch.tensor([0, 1]), box, K)
    assert (c.t - a.t).abs().max() < 50  # mm, random weights amplify bf16 rounding


def test_checkpoints_before_head_activation_load_with_relu_heads(tmp_path):
    """A checkpoint written before ``head_activation`` existed (no such key in its config) is rebuilt with
    the relu heads it was trained with; new ones carry the field."""
    import json

    from safetensors.torch import load_file, save_file

    from crt6d.model.checkpoint import load_checkpoint, read_metadata, save_checkpoint
    from crt6d.model.config import ModelConfig, get_preset
    from crt6d.model.network import build_model

    objs = objects()
    cfg = get_preset("tiny", head_activation="relu")
    torch.manual_seed(0)
    m = build_model(cfg, objs).eval()
    p = save_checkpoint(tmp_path / "new.safetensors", m, cfg, objs)
    meta = read_metadata(p)
    assert json.loads(meta["config"])["head_activation"] == "relu"
    old_cfg = json.loads(meta["config"])
    del old_cfg["head_activation"]
    old = tmp_path / "old.safetensors"
    save_file(load_file(str(p)), str(old), metadata={**meta, "config": json.dumps(old_cfg)})
    L = load_checkpoint(old)
    assert L.config.head_activation == "relu" and isinstance(L.model.refiners[0].head[1], torch.nn.ReLU)
    assert get_preset("tiny").head_activation == "layernorm_gelu"
    assert ModelConfig.from_stored_json(get_preset("cpu").model_dump_json()).head_activation == "layernorm_gelu"
