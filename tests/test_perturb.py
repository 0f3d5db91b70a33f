"""Refiner restarts from perturbed ground truth: the perturbation (against cv2.Rodrigues and its
stated statistics) and the network's restart path."""

import math

import cv2
import numpy as np
import pytest
import torch

from crt6d.model import geometry as G
from crt6d.model.config import get_preset
from crt6d.model.network import build_model
from crt6d.model.objects import procedural_object_set
from crt6d.model.train.perturb import perturb_poses


def test_axis_angle_matches_opencv():
    rng = np.random.default_rng(0)
    for w in rng.normal(size=(20, 3)) * 1.5:
        ref, _ = cv2.Rodrigues(w)
        got = G.axis_angle_to_matrix(torch.from_numpy(w)).numpy()
        assert np.allclose(got, ref, atol=1e-12)


def test_perturbation_statistics():
    B, s = 4000, 128
    gen = torch.Generator().manual_seed(3)
    w = torch.randn(B, 3, generator=gen, dtype=torch.float64)
    R = G.axis_angle_to_matrix(w)
    t = torch.stack([torch.zeros(B), torch.zeros(B), torch.full((B,), 800.0)], 1).double() + torch.randn(B, 3, dtype=torch.float64) * 50
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    box = torch.cat([(G.project_points(torch.zeros(B, 1, 3, dtype=torch.float64), R, t, K)[:, 0]), torch.full((B, 1), 150.0, dtype=torch.float64)], 1)
    Rp, tp = perturb_poses(R, t, box, K, s, torch.Generator().manual_seed(7), rot_deg=15.0, xy=0.05, z=0.1)
    assert torch.allclose(Rp @ Rp.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(B, 3, 3), atol=1e-9)
    assert torch.allclose(torch.det(Rp), torch.ones(B, dtype=torch.float64), atol=1e-9)
    # allocentric noise angle: |N(0, sigma^2 I_3)| has mean sigma * sqrt(8 / pi)
    ang = G.rotation_angle_deg(G.ego_to_allo(R, t), G.ego_to_allo(Rp, tp))
    assert abs(ang.mean().item() - 15.0 * math.sqrt(8 / math.pi)) < 0.6
    g0, g1 = G.t_to_gamma(t, box, K, s), G.t_to_gamma(tp, box, K, s)
    assert abs((g1[:, :2] - g0[:, :2]).std().item() - 0.05) < 0.003
    assert abs(torch.log(g1[:, 2] / g0[:, 2]).std().item() - 0.1) < 0.005
    assert (tp[:, 2] > 0).all()
    # same generator seed, same perturbation
    Rq, tq = perturb_poses(R, t, box, K, s, torch.Generator().manual_seed(7))
    assert torch.equal(Rp, Rq) and torch.equal(tp, tq)


def test_perturbation_min_scale():
    """min_scale: per-crop sigmas scaled by exp(U(log m, 0)); the angle / sigma ratio keeps the chi(3)
    law, so the mean angle is sigma sqrt(8/pi) E[scale] with E[scale] = (1 - m) / -log m."""
    B = 6000
    R = torch.eye(3, dtype=torch.float64).expand(B, 3, 3)
    t = torch.tensor([0.0, 0.0, 800.0], dtype=torch.float64).expand(B, 3)
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
    box = torch.tensor([325.3, 242.0, 150.0], dtype=torch.float64).expand(B, 3)
    m = 0.1
    Rp, tp = perturb_poses(R, t, box, K, 128, torch.Generator().manual_seed(2), rot_deg=20.0, min_scale=m)
    ang = G.rotation_angle_deg(G.ego_to_allo(R, t), G.ego_to_allo(Rp, tp))
    expected = 20.0 * math.sqrt(8 / math.pi) * (1 - m) / -math.log(m)
    assert abs(ang.mean().item() - expected) < 0.05 * expected, (ang.mean().item(), expected)
    assert (ang < 20.0 * 0.3).float().mean() > 0.2  # many small perturbations, which fixed sigmas rarely give
    with pytest.raises(ValueError, match="min_scale"):
        perturb_poses(R, t, box, K, 128, torch.Generator(), min_scale=0.0)


def test_network_restart_path():
    torch.manual_seed(0)
    objs = procedural_object_set(n_keypoints=8)
    m = build_model(get_preset("tiny"), objs).eval()
    B = 3
    x = torch.rand(B, 3, 64, 64)
    idx = torch.tensor([0, 1, 2])
    box = torch.tensor([[320.0, 240.0, 120.0]] * B)
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]]).expand(B, 3, 3)
    R = G.axis_angle_to_matrix(torch.tensor([[0.3, -0.2, 0.1], [1.0, 0.5, -0.4], [0.0, 2.0, 0.3]]))
    t = torch.tensor([[0.0, 0.0, 700.0], [10.0, -5.0, 650.0], [-8.0, 4.0, 720.0]])
    with torch.no_grad():
        plain = m(x, idx, box, K)
        off = m(x, idx, box, K, restart=(R, t, torch.zeros(B, dtype=torch.bool)))
        on = m(x, idx, box, K, restart=(R, t, torch.tensor([True, False, True])))
        refine = m(x, idx, box, K, init_R=R, init_t=t)
    assert torch.equal(plain.R, off.R) and torch.equal(plain.t, off.t)
    assert torch.equal(on.R[:, 0], plain.R[:, 0])  # iteration 0 stays the coarse pose
    assert torch.allclose(on.R[1, 1:], plain.R[1, 1:]) and torch.allclose(on.t[1, 1:], plain.t[1, 1:])
    # restarted crops refine exactly as a refine-only call from (R, t) does
    for i in (0, 2):
        assert torch.allclose(on.R[i, 1:], refine.R[i, 1:], atol=1e-5)
        assert torch.allclose(on.t[i, 1:], refine.t[i, 1:], atol=1e-3)
