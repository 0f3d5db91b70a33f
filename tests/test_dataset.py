"""Training samples: crop geometry against an independent reference (bright dots found in the crop),
exact in-plane rotation, self-consistent targets, background replacement, determinism per seed."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from crt6d.model import geometry as geo
from crt6d.model.crop import crop_intrinsics_np
from crt6d.model.data.augment import AugmentConfig
from crt6d.model.data.bop import BopDataset
from crt6d.model.data.dataset import (
    SampleConfig,
    TrainSamples,
    ZoomInConfig,
    build_train_loader,
    crop_detection,
    make_test_input,
)
from crt6d.model.data.mesh import Mesh
from crt6d.model.objects import ObjectSet

W, H = 200, 150
K = np.array([[210.0, 0.0, 101.3], [0.0, 220.0, 73.8], [0.0, 0.0, 1.0]])  # fx != fy on purpose
HALF = np.array([30.0, 20.0, 15.0])
# model points marked by a bright dot, one colour channel each (R, G, B)
DOTS = np.array([[-30.0, -20.0, -15.0], [30.0, 20.0, 15.0], [25.0, -18.0, 10.0]])
NO_AUG = AugmentConfig(p_color=0, p_gaussian_blur=0, p_motion_blur=0, p_noise=0, p_inplane=0, p_background=0)


def _box_mesh() -> Mesh:
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32) * HALF
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))]
    return Mesh(v, np.array(f, np.int32))


def _project(pts, R, t, K_):
    return cv2.projectPoints(np.asarray(pts, np.float64), cv2.Rodrigues(np.asarray(R, np.float64))[0],
                             np.asarray(t, np.float64), np.asarray(K_, np.float64), None)[0][:, 0]


def _poses():
    rng = np.random.default_rng(3)
    out = []
    for _ in range(3):
        R = cv2.Rodrigues(rng.normal(size=3))[0]
        t = np.array([rng.uniform(-30, 30), rng.uniform(-20, 20), rng.uniform(450, 650)])
        out.append((R, t))
    return out


@pytest.fixture(scope="module")
def fixture_ds(tmp_path_factory) -> tuple[BopDataset, ObjectSet]:
    """One scene, 3 images, one box object each: RGB dots at DOTS' projections over a grey object
    silhouette (mask_visib), so a dot's position in any crop is measurable independently."""
    root = tmp_path_factory.mktemp("bop") / "train"
    scene = root / "000000"
    for d in ("rgb", "mask_visib"):
        (scene / d).mkdir(parents=True)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * HALF
    cams, gts, infos = {}, {}, {}
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    for im_id, (R, t) in enumerate(_poses()):
        uv = _project(corners, R, t, K)
        mask = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv * 16).astype(np.int32)), 255, cv2.LINE_8, shift=4)
        img = np.zeros((H, W, 3), np.float64)
        img[mask > 0] = 40.0
        for c, (u, v) in enumerate(_project(DOTS, R, t, K)):
            img[..., c] += 215.0 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.2 ** 2))
        cv2.imwrite(str(scene / "rgb" / f"{im_id:06d}.png"), np.clip(img, 0, 255).astype(np.uint8)[:, :, ::-1])
        cv2.imwrite(str(scene / "mask_visib" / f"{im_id:06d}_000000.png"), mask)
        ys, xs = np.nonzero(mask)
        cams[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}
        gts[str(im_id)] = [{"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(), "obj_id": 3}]
        infos[str(im_id)] = [{"bbox_obj": [int(xs.min()), int(ys.min()), int(np.ptp(xs)), int(np.ptp(ys))],
                              "bbox_visib": [int(xs.min()), int(ys.min()), int(np.ptp(xs)), int(np.ptp(ys))],
                              "px_count_all": int(len(xs)), "px_count_valid": int(len(xs)),
                              "px_count_visib": int(len(xs)), "visib_fract": 1.0}]
    for name, obj in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", infos)):
        (scene / f"{name}.json").write_text(json.dumps(obj))
    info = {"diameter": float(2 * np.linalg.norm(HALF)), "min_x": -30.0, "min_y": -20.0, "min_z": -15.0,
            "size_x": 60.0, "size_y": 40.0, "size_z": 30.0}
    objects = ObjectSet.from_meshes({3: _box_mesh()}, {3: info}, n_keypoints=16, n_points=300)
    return BopDataset(root), objects


def _dot_peaks(crop: np.ndarray, zoom: float) -> np.ndarray:
    """[3,2] intensity-weighted centroid of each channel's dot, around its maximum (background removed);
    ``zoom`` = crop px per image px, for the window radius (3.5 dot sigmas)."""
    r = int(np.ceil(3.5 * 1.2 * zoom)) + 1
    out = []
    for c in range(3):
        ch = crop[..., c].astype(np.float64) - crop[..., (c + 1) % 3].astype(np.float64)  # cancels grey
        v, u = np.unravel_index(np.argmax(ch), ch.shape)
        y0, y1, x0, x1 = max(v - r, 0), v + r + 1, max(u - r, 0), u + r + 1
        win = np.clip(ch[y0:y1, x0:x1], 0, None)
        win = np.where(win > 0.03 * win.max(), win, 0)
        gy, gx = np.mgrid[y0:y0 + win.shape[0], x0:x0 + win.shape[1]]
        out.append([(win * gx).sum() / win.sum(), (win * gy).sum() / win.sum()])
    return np.array(out)


def _crop_u8(sample) -> np.ndarray:
    return np.round(sample["image"].numpy().transpose(1, 2, 0) * 255).astype(np.uint8)


@pytest.mark.parametrize("rotate", [False, True])
def test_dots_in_crop_match_crop_K_projection(fixture_ds, rotate):
    ds, objects = fixture_ds
    A = replace(NO_AUG, p_inplane=1.0 if rotate else 0.0, inplane_max_deg=60.0)
    # zoom in tight (big crop resolution) so the centroid of a 1.2 px dot is well sampled
    samples = TrainSamples(ds, objects, SampleConfig(input_size=128, augment=A,
                                                     zoom=ZoomInConfig(scale=1.4, shift=0.1, scale_jitter=0.1)), seed=5)
    assert len(samples) == 3
    n_checked = 0
    for k in range(6):  # two epochs: different jitter / angles
        smp = samples[k]
        i = k % 3
        R, t = smp["R"].double().numpy(), smp["t"].double().numpy()
        R0, t0 = ds[i].instances[0].R, ds[i].instances[0].t
        if rotate:  # a roll about the optical axis: R' = Rz R, t' = Rz t with the same Rz
            Rz = R @ R0.T
            assert np.allclose(Rz[2], [0, 0, 1], atol=1e-5) and np.allclose(Rz @ t0, t, atol=1e-3)
            assert abs(np.degrees(np.arctan2(Rz[1, 0], Rz[0, 0]))) > 0.01
        else:
            np.testing.assert_allclose(R, R0, atol=1e-6)
            np.testing.assert_allclose(t, t0, atol=1e-3)
        Kc = crop_intrinsics_np(smp["K"].double().numpy(), smp["box"].double().numpy(), 128)
        want = _project(DOTS, R, t, Kc)  # OpenCV with the (updated) pose and the crop K
        inside = ((want > 12) & (want < 116)).all(1)
        got = _dot_peaks(_crop_u8(smp), 128 / smp["box"][2].item())
        np.testing.assert_allclose(got[inside], want[inside], atol=0.35, err_msg=f"sample {k}")
        n_checked += int(inside.sum())
    assert n_checked >= 12


def test_targets_self_consistent(fixture_ds):
    ds, objects = fixture_ds
    A = replace(AugmentConfig(), p_inplane=0.7, p_background=0.7)
    s = 64
    samples = TrainSamples(ds, objects, SampleConfig(input_size=s, augment=A), seed=1)
    batch = torch.utils.data.default_collate([samples[k] for k in range(9)])
    B = 9
    assert batch["image"].shape == (B, 3, s, s) and batch["image"].dtype == torch.float32
    assert 0 <= batch["image"].min() and batch["image"].max() <= 1
    assert batch["kp2d"].shape == (B, 16, 2) and batch["rot6d_allo"].shape == (B, 6)
    assert batch["obj_idx"].dtype == torch.long and (batch["obj_idx"] == 0).all() and (batch["obj_id"] == 3).all()
    box, Kb, R, t = (batch[k].double() for k in ("box", "K", "R", "t"))
    np.testing.assert_allclose(geo.gamma_to_t(batch["gamma"].double(), box, Kb, s), t, rtol=1e-5, atol=1e-2)
    R_ego = geo.allo_to_ego(geo.rot6d_to_matrix(batch["rot6d_allo"].double()), t)
    np.testing.assert_allclose(R_ego, R, atol=1e-5)
    np.testing.assert_allclose(torch.det(R), 1.0, atol=1e-5)
    for b in range(B):
        Kc = crop_intrinsics_np(Kb[b].numpy(), box[b].numpy(), s)
        want = _project(objects.keypoints[0], R[b].numpy(), t[b].numpy(), Kc)
        np.testing.assert_allclose(batch["kp2d"][b].numpy(), want, atol=1e-3)
    # the object's centre projects near the crop centre (DZI shift <= 0.25 of the box)
    centre = geo.project_points(torch.zeros(B, 1, 3, dtype=torch.float64), R, t,
                                geo.crop_intrinsics(Kb, box, s))[:, 0]
    assert (centre - s / 2).abs().max() < 0.45 * s


def test_zoom_in_statistics(fixture_ds):
    ds, objects = fixture_ds
    Z = ZoomInConfig(scale=1.5, shift=0.2, scale_jitter=0.3)
    samples = TrainSamples(ds, objects, SampleConfig(input_size=32, augment=NO_AUG, zoom=Z), seed=0)
    x, y, w, h = ds[0].instances[0].bbox_visib
    boxes = np.array([samples[3 * e].get("box").numpy() for e in range(60)])  # instance 0, 60 epochs
    dx, dy = (boxes[:, 0] - (x + w / 2)) / w, (boxes[:, 1] - (y + h / 2)) / h
    r = boxes[:, 2] / (1.5 * max(w, h))
    assert np.abs(dx).max() <= 0.2 + 1e-4 and np.abs(dy).max() <= 0.2 + 1e-4 and dx.std() > 0.05
    assert r.min() >= 0.7 - 1e-4 and r.max() <= 1.3 + 1e-4 and r.std() > 0.1
    # no zoom: exactly the test-time box
    fixed = TrainSamples(ds, objects, SampleConfig(input_size=32, augment=NO_AUG, zoom=None), seed=0)
    np.testing.assert_allclose(fixed[0]["box"].numpy(), [x + w / 2, y + h / 2, 1.2 * max(w, h)], rtol=1e-6)


def test_background_replacement_keeps_object(fixture_ds):
    ds, objects = fixture_ds
    base = SampleConfig(input_size=64, augment=NO_AUG, zoom=None)
    swap = replace(base, augment=replace(NO_AUG, p_background=1.0, p_background_image=0.0))  # procedural
    a, b = TrainSamples(ds, objects, base)[1], TrainSamples(ds, objects, swap)[1]
    mask = ds[1].instances[0].load_mask_visib().astype(np.uint8) * 255
    from crt6d.model.crop import crop_image

    m = crop_image(mask, a["box"].double().numpy(), 64)
    inner, outer = m == 255, m == 0
    ia, ib = _crop_u8(a).astype(int), _crop_u8(b).astype(int)
    assert np.abs(ia[inner] - ib[inner]).max() <= 1  # object pixels untouched
    assert np.abs(ia[outer] - ib[outer]).mean() > 5  # background replaced (it was black)


def test_object_appearance_changes_only_the_object(fixture_ds):
    from crt6d.model.data import augment as aug

    rng = np.random.default_rng(5)
    img = rng.integers(30, 220, (48, 48, 3)).astype(np.uint8)
    alpha = np.zeros((48, 48), np.uint8)
    alpha[10:30, 12:40] = 255
    out = aug.object_appearance(img, alpha, np.random.default_rng(7))
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.array_equal(out[alpha == 0], img[alpha == 0])  # outside the mask: untouched
    assert np.abs(out[alpha == 255].astype(int) - img[alpha == 255]).mean() > 3  # inside: restyled
    assert np.array_equal(out, aug.object_appearance(img, alpha, np.random.default_rng(7)))  # a function of rng
    # in a training sample: the background stays, the object's pixels change, the targets do not
    ds, objects = fixture_ds
    base = SampleConfig(input_size=64, augment=NO_AUG, zoom=None)
    styled = replace(base, augment=replace(NO_AUG, p_object_appearance=1.0))
    a, b = TrainSamples(ds, objects, base)[2], TrainSamples(ds, objects, styled)[2]
    from crt6d.model.crop import crop_image

    m = crop_image(ds[2].instances[0].load_mask_visib().astype(np.uint8) * 255, a["box"].double().numpy(), 64)
    ia, ib = _crop_u8(a).astype(int), _crop_u8(b).astype(int)
    assert np.abs(ia[m == 0] - ib[m == 0]).max() <= 1
    assert np.abs(ia[m == 255] - ib[m == 255]).mean() > 3
    for k in ("gamma", "rot6d_allo", "kp2d", "box"):
        assert torch.equal(a[k], b[k]), k
    with pytest.raises(ValueError, match="p_object_appearance"):
        AugmentConfig(p_object_appearance=1.5)


def test_determinism_and_loader(fixture_ds):
    ds, objects = fixture_ds
    cfg = SampleConfig(input_size=32, augment=replace(AugmentConfig(), p_background=0.5))

    def epochs(workers, seed):
        # spawn: earlier tests in this process leave gRPC/EGL threads behind, and fork() after them can crash
        loader = build_train_loader([ds, ds], objects, batch_size=2, workers=workers, seed=seed, config=cfg,
                                    multiprocessing_context="spawn" if workers else None)
        return [[torch.cat([b["image"].flatten(), b["t"].flatten(), b["meta"].flatten().double()]) for b in loader]
                for _ in range(2)]

    e0 = epochs(0, seed=7)
    assert len(e0[0]) == 3  # 6 instances over two datasets, batch 2, drop_last
    e2 = epochs(2, seed=7)
    for a, b in zip(e0, e2):
        for x, y in zip(a, b):
            assert torch.equal(x, y)  # same batches whatever the number of workers
    assert not all(torch.equal(x, y) for x, y in zip(e0[0], e0[1]))  # epochs differ
    assert not all(torch.equal(x, y) for x, y in zip(e0[0], epochs(0, seed=8)[0]))
    # dataset weights: all draws from dataset 1
    loader = build_train_loader([ds, ds], objects, batch_size=3, seed=0, config=cfg, dataset_weights=[0.0, 1.0])
    assert all((b["meta"][:, 0] == 1).all() for b in loader)


def test_test_time_crop(fixture_ds):
    ds, objects = fixture_ds
    im = ds[0]
    x, y, w, h = im.instances[0].bbox_visib
    crop, box = crop_detection(im.load_rgb(), (x, y, w, h), 48)
    assert crop.shape == (48, 48, 3) and crop.dtype == np.uint8
    np.testing.assert_allclose(box, [x + w / 2, y + h / 2, 1.2 * max(w, h)])
    np.testing.assert_allclose(box, geo.square_box(torch.tensor([x, y, w, h], dtype=torch.float64)).numpy())
    inp = make_test_input(im.load_rgb(), im.K, (x, y, w, h), 0, 48)
    assert inp["image"].shape == (3, 48, 48) and inp["K"].shape == (3, 3) and inp["obj_idx"].item() == 0
    # the same crop as a training sample without zoom jitter or augmentation
    smp = TrainSamples(ds, objects, SampleConfig(input_size=48, augment=None, zoom=None))[0]
    assert torch.equal(smp["image"], inp["image"]) and torch.allclose(smp["box"], inp["box"])


def test_empty_and_bad_config(fixture_ds):
    ds, objects = fixture_ds
    with pytest.raises(ValueError):
        SampleConfig(bbox="full")
    with pytest.raises(ValueError):
        AugmentConfig(p_noise=1.5)
    none = TrainSamples(ds, objects, SampleConfig(min_visib_fract=1.01))
    assert len(none) == 0
    with pytest.raises(ValueError, match="empty"):
        build_train_loader(ds, objects, 2, config=SampleConfig(min_visib_fract=1.01))


@pytest.mark.parametrize("side", [40.0, 150.0])  # direct single warp (s/side >= 0.5) and the anti-aliased path
def test_rolled_crop_equals_warp_then_crop(side):
    from crt6d.model.crop import crop_image
    from crt6d.model.data.augment import inplane_rotation, warp_homography
    from crt6d.model.data.dataset import _crop

    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.stack([120 + 100 * np.sin(xx / 9.0) * np.cos(yy / 7.0), 128 + 0.5 * xx, 200 - yy], -1)
    img = np.clip(img, 0, 255).astype(np.uint8)
    _, Hm = inplane_rotation(K, np.radians(33.0))
    box = np.array([95.0, 70.0, side])
    s = 48
    ref = crop_image(warp_homography(img, Hm), box, s).astype(int)
    got = _crop(img, box, s, Hm).astype(int)
    assert np.abs(got - ref)[8:-8, 8:-8].mean() < 3.0


def test_augment_primitives():
    from crt6d.model.data import augment as aug

    img = np.full((64, 64, 3), 128, np.uint8)
    a = aug.sensor_noise(img, np.random.default_rng(1), 8.0).astype(float) - 128
    b = aug.sensor_noise(img, np.random.default_rng(1), 8.0).astype(float) - 128
    assert np.array_equal(a, b) and abs(a.std() - np.sqrt(8.0 ** 2 + 4.0 ** 2)) < 0.5 and abs(a.mean()) < 0.5
    rgb = np.random.default_rng(0).integers(0, 256, (16, 16, 3)).astype(np.uint8)
    assert np.array_equal(aug.color_jitter(rgb, np.random.default_rng(0), 0, 0, 0, 0), rgb)
    # the roll homography moves a projected point where the rolled pose projects it
    R, t = cv2.Rodrigues(np.array([0.2, -0.5, 0.9]))[0], np.array([40.0, -25.0, 500.0])
    Rz, Hm = aug.inplane_rotation(K, 0.7)
    p = np.array([[12.0, -7.0, 3.0]])
    uv = _project(p, R, t, K)[0]
    q = Hm @ np.array([uv[0], uv[1], 1.0])
    np.testing.assert_allclose(q[:2] / q[2], _project(p, Rz @ R, Rz @ t, K)[0], atol=1e-6)
    bg = aug.procedural_background(np.random.default_rng(4), 32)
    assert bg.shape == (32, 32, 3) and bg.dtype == np.uint8
    alpha = np.zeros((32, 32), np.uint8)
    alpha[:16] = 255
    c = aug.composite(np.full((32, 32, 3), 200, np.uint8), bg, alpha)
    assert (c[:16] == 200).all() and np.array_equal(c[16:], bg[16:])


LMO = Path(__file__).resolve().parents[1].parent / "shared" / "lmo"


@pytest.mark.lmo
@pytest.mark.skipif(not (LMO / "real-dev").is_dir(), reason="../shared/lmo not present")
def test_lmo_samples_without_masks():
    """Real photos (no masks): rolled samples keep exact labels and the box still frames the object."""
    ds = BopDataset(LMO / "real-dev")
    objects = ObjectSet.from_bop_models(LMO / "models", n_keypoints=16, n_points=300, obj_ids=[1, 5, 6, 9])
    A = replace(AugmentConfig(), p_inplane=1.0, inplane_max_deg=90.0)
    samples = TrainSamples(ds, objects, SampleConfig(input_size=64, augment=A), seed=2)
    assert 30 <= len(samples) <= 40  # 4 objects x 10 photos, minus those under 10% visible
    batch = torch.utils.data.default_collate([samples[k] for k in range(0, len(samples), 5)])
    s = 64
    Kc = geo.crop_intrinsics(batch["K"].double(), batch["box"].double(), s)
    kp = geo.project_points(torch.from_numpy(objects.keypoints[batch["obj_idx"].numpy()]).double(),
                            batch["R"].double(), batch["t"].double(), Kc)
    np.testing.assert_allclose(batch["kp2d"].double(), kp, atol=1e-3)
    centre = kp.mean(1)  # keypoints' centroid ~ object centre: inside the crop despite the roll
    assert ((centre > 0) & (centre < s)).all()
