"""The network's forward contract, gradient flow, batching invariance and refine-only path."""

import numpy as np
import pytest
import torch

from crt6d.model import geometry as G
from crt6d.model.config import get_preset
from crt6d.model.network import build_model
from crt6d.model.objects import ObjectSet, farthest_point_sampling, sample_surface
from crt6d.model.data.mesh import Mesh


def box_mesh(sx, sy, sz):
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)], np.float32) / 2
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Mesh(v, f)


@pytest.fixture(scope="module")
def objects():
    meshes = {1: box_mesh(60, 40, 30), 2: box_mesh(100, 20, 20), 7: box_mesh(50, 50, 80)}
    infos = {7: {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}
    return ObjectSet.from_meshes(meshes, infos, n_keypoints=8, n_points=200)


@pytest.fixture(scope="module")
def model(objects):
    torch.manual_seed(0)
    return build_model(get_preset("tiny"), objects).eval()


def batch(n, s=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]]).expand(n, 3, 3).clone()
    box = torch.cat([torch.rand(n, 2, generator=g) * 200 + 200, torch.rand(n, 1, generator=g) * 100 + 80], 1)
    return torch.rand(n, 3, s, s, generator=g), torch.tensor([0, 1, 2, 1, 0][:n]), box, K


def test_forward_contract(model, objects):
    imgs, idx, box, K = batch(3)
    with torch.no_grad():
        out = model(imgs, idx, box, K, return_attention=True)
    T, Kp = 4, objects.keypoints.shape[1]
    assert out.R.shape == (3, T, 3, 3) and out.t.shape == (3, T, 3) and out.gamma.shape == (3, T, 3)
    assert out.kp2d.shape == (3, T, Kp, 2)
    eye = torch.eye(3).expand(3, T, 3, 3)
    assert torch.allclose(out.R.transpose(-1, -2) @ out.R, eye, atol=1e-5)
    assert (out.t[..., 2] > 0).all() and (out.gamma[..., 2] > 0).all()
    # t (mm) is consistent with gamma and the keypoints are the projection with the full-image K
    for i in range(T):
        assert torch.allclose(G.gamma_to_t(out.gamma[:, i], box, K, 64), out.t[:, i], rtol=1e-5, atol=1e-3)
        kp = G.project_points(torch.from_numpy(objects.keypoints)[idx], out.R[:, i], out.t[:, i], K)
        assert torch.allclose(kp, out.kp2d[:, i], atol=1e-3)
    assert len(out.sampling_locations) == 3
    assert out.sampling_locations[0].shape == (3, Kp, 4, 4, 2, 2)
    assert out.attention_weights[0].shape == (3, Kp, 4, 4, 2)
    with torch.no_grad():
        assert model(imgs, idx, box, K, n_iter=1).R.shape == (3, 2, 3, 3)
    with pytest.raises(ValueError):
        model(imgs, idx, box, K, n_iter=4)


def test_gradients_reach_every_parameter(objects):
    torch.manual_seed(1)
    m = build_model(get_preset("tiny"), objects).train()
    imgs, idx, box, K = batch(4)
    out = m(imgs, idx, box, K)
    loss = out.R.sum() + out.gamma.sum() + out.t.sum() * 1e-3
    loss.backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing, missing


def test_batched_equals_per_item(model):
    imgs, idx, box, K = batch(5, seed=3)
    with torch.no_grad():
        full = model(imgs, idx, box, K)
        for i in range(5):
            one = model(imgs[i:i + 1], idx[i:i + 1], box[i:i + 1], K[i:i + 1])
            assert torch.allclose(one.R, full.R[i:i + 1], atol=1e-4)
            assert torch.allclose(one.t, full.t[i:i + 1], rtol=1e-4, atol=1e-2)


def test_refine_only_starts_from_given_pose(model):
    imgs, idx, box, K = batch(2, seed=5)
    R0 = G.rot6d_to_matrix(torch.randn(2, 6))
    t0 = torch.tensor([[10.0, -20.0, 700.0], [-30.0, 15.0, 900.0]])
    with torch.no_grad():
        out = model(imgs, idx, box, K, init_R=R0, init_t=t0)
        zero = model(imgs, idx, box, K, init_R=R0, init_t=t0, n_iter=0)
    assert torch.allclose(out.R[:, 0], R0, atol=1e-5)
    assert torch.allclose(out.t[:, 0], t0, atol=1e-3)
    assert zero.R.shape[1] == 1 and torch.allclose(zero.t[:, 0], t0, atol=1e-3)
    assert not torch.allclose(out.t[:, -1], t0)  # the refiners do move the pose


def test_fps_keypoints_on_surface_and_spread():
    mesh = box_mesh(100, 60, 40)
    rng = np.random.default_rng(0)
    dense = sample_surface(mesh, 5000, rng)
    # every sample on the box surface: some coordinate at +-half size
    half = np.array([50, 30, 20])
    on = (np.abs(np.abs(dense) - half) < 1e-3).any(1) & (np.abs(dense) <= half + 1e-3).all(1)
    assert on.all()
    k = 32
    fps = dense[farthest_point_sampling(dense, k)]
    rand = dense[rng.choice(len(dense), k, replace=False)]

    def min_dist(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(p)) * 1e9
        return d.min()

    assert min_dist(fps) > 2 * min_dist(rand)
    objs = ObjectSet.from_meshes({3: mesh}, {}, n_keypoints=k)
    kp = objs.keypoints[0]
    assert ((np.abs(np.abs(kp) - half) < 1e-3).any(1)).all()


def test_backbone_loads_imagenet_weights_from_disk(tmp_path, objects):
    """torchvision weights found on disk are loaded (nothing is downloaded); a missing file is an error."""
    import torchvision

    ref = torchvision.models.resnet18(weights=None)
    torch.nn.init.constant_(ref.conv1.weight, 0.125)
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)
    m = build_model(get_preset("tiny", pretrained_backbone=str(path)), objects)
    assert torch.equal(m.backbone.stem[0].weight, ref.conv1.weight)
    assert torch.equal(m.backbone.layers[3][1].conv2.weight, ref.layer4[1].conv2.weight)
    with pytest.raises(FileNotFoundError):
        build_model(get_preset("tiny", pretrained_backbone=str(tmp_path / "missing.pth")), objects)


def test_refiners_learn_to_correct_noisy_poses(objects):
    """Trained alone on fixed features, the cascade must learn to pull perturbed poses towards the truth
    (this fails with relu heads), and its head units stay alive."""
    from crt6d.model.train.loss import PoseLoss
    from crt6d.model.train.perturb import perturb_poses

    torch.manual_seed(1)
    model = build_model(get_preset("tiny"), objects)
    n = 12
    imgs, _, box, K = batch(n, seed=3)
    idx = torch.arange(n) % 3
    g = torch.Generator().manual_seed(4)
    R_gt = G.axis_angle_to_matrix(torch.randn(n, 3, generator=g))
    t_gt = G.gamma_to_t(torch.tensor([[0.0, 0.0, 1.0]]).repeat(n, 1), box, K, 64)
    R0, t0 = perturb_poses(R_gt, t_gt, box, K, 64, g, rot_deg=15.0)
    with torch.no_grad():
        feats = [f.detach() for f in model.encode(imgs)]
    loss_fn = PoseLoss(objects)
    params = [p for name, p in model.named_parameters() if name.startswith(("refiners", "query_"))]
    opt = torch.optim.AdamW(params, lr=3e-3, weight_decay=0.0)
    gamma_gt = G.t_to_gamma(t_gt, box, K, 64)
    hidden = []
    hook = model.refiners[-1].head[-2].register_forward_hook(lambda m, i, o: hidden.append(o.detach()))
    for _ in range(80):
        out = model.decode(feats, idx, box, K, init_R=R0, init_t=t0)
        loss, parts = loss_fn(out, R_gt, gamma_gt, idx, 0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    hook.remove()
    L = parts["L"]
    assert L[-1] < 0.5 * L[0], L  # iteration 3 at most half the error of the given (perturbed) pose
    err = G.rotation_angle_deg(out.R.detach(), R_gt[:, None]).mean(0)
    assert err[-1] < err[0] - 5.0, err
    assert (hidden[-1].abs() > 1e-6).any(0).float().mean() > 0.5  # most head units still carry signal
