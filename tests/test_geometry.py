"""Geometry against independent references: round trips, OpenCV projection, and real image cropping."""

import cv2
import numpy as np
import pytest
import torch

from crt6d.model import geometry as G
from crt6d.model.crop import crop_image, crop_intrinsics_np


def random_rotations(n, gen):
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(n, 3, 3)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


def test_rot6d_round_trip_and_orthonormal(gen):
    R = random_rotations(64, gen)
    assert torch.allclose(G.rot6d_to_matrix(G.matrix_to_rot6d(R)), R, atol=1e-10)
    x = torch.randn(64, 6, generator=gen, dtype=torch.float64)
    Rx = G.rot6d_to_matrix(x)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    assert torch.allclose(Rx.transpose(-1, -2) @ Rx, eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(Rx), torch.ones(64, dtype=torch.float64), atol=1e-10)
    # first column is the normalised a (Zhou et al. convention)
    assert torch.allclose(Rx[..., :, 0], x[:, :3] / x[:, :3].norm(dim=-1, keepdim=True), atol=1e-10)


def test_allo_ego_round_trip_and_ray(gen):
    R = random_rotations(32, gen)
    t = torch.cat([torch.randn(32, 2, generator=gen, dtype=torch.float64) * 300,
                   torch.rand(32, 1, generator=gen, dtype=torch.float64) * 1000 + 300], -1)
    assert torch.allclose(G.ego_to_allo(G.allo_to_ego(R, t), t), R, atol=1e-10)
    Rr = G.ray_rotation(t)
    z = torch.tensor([0, 0, 1.0], dtype=torch.float64)
    assert torch.allclose(Rr @ z, t / t.norm(dim=-1, keepdim=True), atol=1e-10)
    assert torch.allclose(torch.linalg.det(Rr), torch.ones(32, dtype=torch.float64), atol=1e-10)
    # on the optical axis allocentric == egocentric
    t0 = torch.tensor([[0, 0, 700.0]], dtype=torch.float64)
    assert torch.allclose(G.allo_to_ego(R[:1], t0), R[:1], atol=1e-12)


def test_allocentric_is_view_invariant():
    """Translating an object sideways while keeping its allocentric rotation keeps its appearance:
    the vector from the camera to the object, expressed in the object frame, stays the same."""
    R_allo = random_rotations(1, torch.Generator().manual_seed(3))
    for t in ([0, 0, 800.0], [300, -200, 800.0], [-400, 100, 600.0]):
        t = torch.tensor([t], dtype=torch.float64)
        R = G.allo_to_ego(R_allo, t)
        view_dir_obj = R[0].T @ (t[0] / t[0].norm())
        assert torch.allclose(view_dir_obj, R_allo[0].T @ torch.tensor([0, 0, 1.0], dtype=torch.float64), atol=1e-10)


def test_gamma_round_trip(gen):
    K = torch.tensor([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]], dtype=torch.float64).expand(16, 3, 3)
    t = torch.cat([torch.randn(16, 2, generator=gen, dtype=torch.float64) * 200,
                   torch.rand(16, 1, generator=gen, dtype=torch.float64) * 1000 + 350], -1)
    box = torch.cat([torch.rand(16, 2, generator=gen, dtype=torch.float64) * 400 + 100,
                     torch.rand(16, 1, generator=gen, dtype=torch.float64) * 200 + 50], -1)
    g = G.t_to_gamma(t, box, K, 256)
    assert torch.allclose(G.gamma_to_t(g, box, K, 256), t, atol=1e-8)
    # gamma_z is invariant to distance when the box scales with 1/tz
    t2 = t * 2
    box2 = box.clone(); box2[:, 2] = box[:, 2] / 2
    assert torch.allclose(G.t_to_gamma(t2, box2, K, 256)[:, 2], g[:, 2], atol=1e-10)


def test_projection_matches_opencv(gen):
    R = random_rotations(4, gen)
    t = torch.tensor([[10, -20, 800.0], [100, 50, 500], [-50, 0, 1200], [0, 0, 400]], dtype=torch.float64)
    K = torch.tensor([[600.0, 0, 320], [0, 610, 240], [0, 0, 1]], dtype=torch.float64)
    pts = torch.randn(4, 50, 3, generator=gen, dtype=torch.float64) * 50
    uv = G.project_points(pts, R, t, K.expand(4, 3, 3))
    for i in range(4):
        rvec, _ = cv2.Rodrigues(R[i].numpy())
        ref, _ = cv2.projectPoints(pts[i].numpy(), rvec, t[i].numpy(), K.numpy(), None)
        np.testing.assert_allclose(uv[i].numpy(), ref[:, 0], atol=1e-6)


@pytest.mark.parametrize("box", [(300.3, 200.7, 120.0), (100.0, 380.0, 333.3), (20.0, 30.0, 40.5)])
def test_crop_intrinsics_match_image_crop(box):
    """Draw a small bright blob at the projection of a 3D point, crop+resize the IMAGE, and find the
    blob's centroid in the crop: it must equal the projection with the crop K."""
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    s = 128
    X = np.array([(box[0] - 325.3) * 900 / 572.4 + 7, (box[1] - 242.0) * 900 / 573.6 - 5, 900.0])
    u = K @ X
    u = u[:2] / u[2]
    H, W = 480, 640
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    sigma = box[2] / 20
    img = np.exp(-((xx - u[0]) ** 2 + (yy - u[1]) ** 2) / (2 * sigma ** 2)).astype(np.float32)
    crop = crop_image(img, box, s)
    ys, xs = np.mgrid[0:s, 0:s]
    m = crop / crop.sum()
    found = np.array([(m * xs).sum(), (m * ys).sum()])
    Kc = crop_intrinsics_np(K, box, s)
    expect = Kc @ X
    expect = expect[:2] / expect[2]
    np.testing.assert_allclose(found, expect, atol=0.05 * s / 128 + 0.02)
    # torch twin agrees
    Kt = G.crop_intrinsics(torch.tensor(K)[None], torch.tensor(box, dtype=torch.float64)[None], s)[0]
    np.testing.assert_allclose(Kt.numpy(), Kc, atol=1e-9)
    uc = G.image_to_crop(torch.tensor(u)[None, None], torch.tensor(box, dtype=torch.float64)[None], s)[0, 0]
    np.testing.assert_allclose(uc.numpy(), expect, atol=1e-9)


def test_square_box():
    b = G.square_box(torch.tensor([[10.0, 20.0, 30.0, 50.0]]))
    assert torch.allclose(b, torch.tensor([[25.0, 45.0, 60.0]]))
