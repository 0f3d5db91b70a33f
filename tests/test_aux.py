"""Dense auxiliary targets (training only): checked against cv2.projectPoints and the mesh surface."""

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from crt6d.model.crop import crop_intrinsics_np
from crt6d.model.data.augment import AugmentConfig
from crt6d.model.data.bop import BopDataset
from crt6d.model.data.dataset import SampleConfig, TrainSamples
from crt6d.model.objects import procedural_object_set
from crt6d.model.train.aux import AuxHead, AuxLoss


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    from crt6d.model.data.synth import main as synth_main

    out = tmp_path_factory.mktemp("auxsynth")
    assert synth_main(["--models", "procedural", "--out", str(out), "--scenes", "1", "--images-per-scene", "2",
                       "--seed", "11", "--width", "320", "--height", "240", "--workers", "1", "--no-progress"]) == 0
    return BopDataset(out), procedural_object_set(n_keypoints=8)


@pytest.mark.parametrize("roll", [False, True])
def test_xyz_targets_project_into_their_cells(renders, roll):
    ds, objects = renders
    s, stride = 128, 8
    aug = AugmentConfig(p_color=0, p_gaussian_blur=0, p_motion_blur=0, p_noise=0, p_background=0,
                        p_inplane=1.0 if roll else 0.0)
    cfg = SampleConfig(input_size=s, aux_stride=stride, augment=aug)
    samples = TrainSamples(ds, objects, cfg, seed=4)
    checked = 0
    for k in range(min(len(samples), 12)):
        d = samples[k]
        o = int(d["obj_idx"])
        w = d["xyz_weight"][0].numpy() > 0
        assert d["xyz"].shape == (3, s // stride, s // stride) and d["aux_mask"].shape == (1, s // stride, s // stride)
        assert np.all(d["aux_mask"].numpy()[0][w] > 0.5) and float(d["aux_mask_weight"]) == 1.0
        if not w.any():
            continue
        pts = d["xyz"].numpy().transpose(1, 2, 0)[w].astype(np.float64) * objects.diameters[o]  # model mm
        Kc = crop_intrinsics_np(d["K"].double().numpy(), d["box"].double().numpy(), s)
        rvec, _ = cv2.Rodrigues(d["R"].double().numpy())
        uv, _ = cv2.projectPoints(pts, rvec, d["t"].double().numpy(), Kc, None)
        uv = uv.reshape(-1, 2)
        rows, cols = np.nonzero(w)
        centre = np.stack([cols, rows], -1) * stride + (stride - 1) / 2.0
        # a cell's target is the mean of its pixels' surface points, so it projects near the cell centre
        assert np.abs(uv - centre).max() < 0.75 * stride, np.abs(uv - centre).max()
        # and lies near the model surface (cells average over a patch of a curved surface)
        surf = objects.model_points[o].astype(np.float64)
        dist = np.sqrt(((pts[:, None] - surf[None]) ** 2).sum(-1)).min(1)
        assert np.median(dist) < 0.05 * objects.diameters[o], np.median(dist)
        checked += int(w.sum())
    assert checked > 20


def test_aux_off_by_default_and_no_extra_keys(renders):
    ds, objects = renders
    d = TrainSamples(ds, objects, SampleConfig(input_size=64), seed=1)[0]
    assert "xyz" not in d and "aux_mask" not in d
    with pytest.raises(ValueError, match="aux_stride"):
        SampleConfig(input_size=64, aux_stride=7)


def test_aux_loss_semantics():
    torch.manual_seed(0)
    loss = AuxLoss([False, True])
    g = 4
    xyz = torch.rand(2, 3, g, g) - 0.5
    mask = (torch.rand(2, 1, g, g) > 0.5).float()
    weight = mask.clone()
    logits = torch.randn(2, 1, g, g)
    perfect = torch.cat([logits, xyz], 1)
    total, parts = loss(perfect, mask, xyz, weight, torch.tensor([0, 1]))
    assert parts["aux_xyz"].item() == 0.0
    assert torch.isclose(parts["aux_mask"], torch.nn.functional.binary_cross_entropy_with_logits(logits, mask))
    # an xyz error of 0.1 everywhere costs 0.1 on the non-symmetric object; the symmetric one is ignored
    off = torch.cat([logits, xyz + 0.1], 1)
    _, parts = loss(off, mask, xyz, weight, torch.tensor([0, 1]))
    assert abs(parts["aux_xyz"].item() - 0.1) < 1e-5
    _, parts = loss(off, mask, xyz, weight, torch.tensor([1, 1]))
    assert parts["aux_xyz"].item() == 0.0
    # a crop without a mask target does not count in the mask loss
    junk = torch.cat([torch.full_like(logits, 9.0), xyz], 1)
    junk[1, 0] = logits[1, 0]
    _, parts = loss(junk, mask, xyz, weight, torch.tensor([0, 1]), torch.tensor([0.0, 1.0]))
    ref = torch.nn.functional.binary_cross_entropy_with_logits(logits[1:], mask[1:])
    assert torch.isclose(parts["aux_mask"], ref)


def test_aux_head_shape():
    feats = [torch.randn(2, 32, 16, 16), torch.randn(2, 32, 8, 8), torch.randn(2, 32, 4, 4), torch.randn(2, 32, 2, 2)]
    assert AuxHead(32, hidden=16)(feats).shape == (2, 4, 8, 8)


def test_decode_cache_changes_nothing(renders):
    ds, objects = renders
    cfg = SampleConfig(input_size=64, aux_stride=8)
    plain = TrainSamples(ds, objects, cfg, seed=2)
    cached = TrainSamples(ds, objects, cfg, seed=2, cache_mb=64)
    for k in list(range(len(plain))) + [len(plain) + 1, 1]:  # a second epoch and repeats hit the cache
        a, b = plain[k], cached[k]
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), key
    assert cached.cache.used > 0
    tiny = TrainSamples(ds, objects, cfg, seed=2, cache_mb=1)  # 1 MB: holds at most a few images
    tiny[0], tiny[1]
    assert tiny.cache.used <= 1024 * 1024


def test_aux_without_masks_has_no_mask_target(renders, tmp_path):
    import shutil

    ds, objects = renders
    root = tmp_path / "nomask"
    shutil.copytree(ds.split_root, root)
    for d in root.rglob("mask_visib"):
        shutil.rmtree(d)
    d = TrainSamples(BopDataset(root), objects, SampleConfig(input_size=64, aux_stride=8), seed=1)[0]
    assert float(d["aux_mask_weight"]) == 0.0 and float(d["xyz_weight"].sum()) == 0.0
    for d in root.rglob("depth"):  # neither masks nor depth: still no targets, and no error
        shutil.rmtree(d)
    d = TrainSamples(BopDataset(root), objects, SampleConfig(input_size=64, aux_stride=8), seed=1)[0]
    assert float(d["aux_mask_weight"]) == 0.0 and float(d["xyz_weight"].sum()) == 0.0
