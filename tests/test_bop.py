"""BOP reader: a hand-written tiny dataset read back field by field, and real LM-O GT vs projected models."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from crt6d.model.data.bop import (
    BopDataset,
    VisibilityFilter,
    find_models_dir,
    read_models_info,
)

LMO = Path(__file__).resolve().parents[1].parent / "shared" / "lmo"


def _rot(ax: float, ay: float, az: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([ax, ay, az], dtype=np.float64))[0]


def _dump(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


@pytest.fixture()
def tiny(tmp_path: Path) -> dict:
    """Dataset root with models/ and train/{000000 (png, info, masks, depth), 000007 (jpg, no info)}."""
    root = tmp_path / "ds"
    K = np.array([[500.0, 0, 319.5], [0, 501.0, 239.5], [0, 0, 1]])
    truth = {}
    # scene 0: two images (ids deliberately out of order in the json), info + masks + depth
    scene = root / "train" / "000000"
    cams, gts, infos = {}, {}, {}
    for im_id in (12, 3):
        cams[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}
        insts = []
        for gt_id, obj_id in enumerate((2, 5)):
            R = _rot(0.1 * im_id, 0.2 * gt_id, 0.3)
            t = np.array([10.0 * gt_id, -5.0, 600.0 + im_id])
            insts.append((obj_id, R, t))
        gts[str(im_id)] = [{"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(), "obj_id": o}
                           for o, R, t in insts]
        infos[str(im_id)] = [{"bbox_obj": [10 + g, 20, 30, 40], "bbox_visib": [11 + g, 21, 28, 38],
                              "px_count_all": 1000, "px_count_valid": 990, "px_count_visib": 100 + 500 * g,
                              "visib_fract": 0.05 + 0.9 * g} for g in range(2)]
        rgb = np.zeros((48, 64, 3), np.uint8)
        rgb[..., 0] = im_id  # R channel (file stores BGR)
        rgb[..., 2] = 200
        (scene / "rgb").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(scene / "rgb" / f"{im_id:06d}.png"), rgb[:, :, ::-1])
        (scene / "depth").mkdir(exist_ok=True)
        cv2.imwrite(str(scene / "depth" / f"{im_id:06d}.png"), np.full((48, 64), 6000, np.uint16))
        for d in ("mask", "mask_visib"):
            (scene / d).mkdir(exist_ok=True)
            for g in range(2):
                m = np.zeros((48, 64), np.uint8)
                m[5 + g: 9, 7:11] = 255
                cv2.imwrite(str(scene / d / f"{im_id:06d}_{g:06d}.png"), m)
        truth[(0, im_id)] = insts
    _dump(scene / "scene_camera.json", cams)
    _dump(scene / "scene_gt.json", gts)
    _dump(scene / "scene_gt_info.json", infos)
    # scene 7: jpg in gray/, no info, no masks
    scene = root / "train" / "000007"
    R, t = _rot(0.5, 0, 0), np.array([1.0, 2.0, 900.0])
    _dump(scene / "scene_camera.json", {"0": {"cam_K": K.ravel().tolist()}})
    _dump(scene / "scene_gt.json", {"0": [{"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(), "obj_id": 2}]})
    (scene / "gray").mkdir()
    cv2.imwrite(str(scene / "gray" / "000000.jpg"), np.full((48, 64), 77, np.uint8))
    truth[(7, 0)] = [(2, R, t)]
    # not a scene: ignored
    (root / "train" / "notes").mkdir()
    _dump(root / "train" / "test_targets_bop19.json",
          [{"scene_id": 0, "im_id": 12, "obj_id": 5, "inst_count": 1},
           {"scene_id": 0, "im_id": 3, "obj_id": 2, "inst_count": 2}])
    _dump(root / "models" / "models_info.json", {
        "2": {"diameter": 100.0, "min_x": -1, "min_y": -2, "min_z": -3, "size_x": 2, "size_y": 4, "size_z": 6},
        "5": {"diameter": 50.0, "min_x": -5, "min_y": -5, "min_z": -5, "size_x": 10, "size_y": 10, "size_z": 10,
              "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
              "symmetries_discrete": [np.diag([-1.0, -1, 1, 1]).ravel().tolist()]},
    })
    return {"root": root, "K": K, "truth": truth}


def test_round_trip(tiny):
    ds = BopDataset(tiny["root"], "train")
    assert ds.scene_ids == [0, 7]
    assert [im.key for im in ds] == [(0, 3), (0, 12), (7, 0)]  # numeric sort, scenes in order
    for im in ds:
        np.testing.assert_allclose(im.K, tiny["K"])
        truth = tiny["truth"][im.key]
        assert [i.obj_id for i in im.instances] == [o for o, _, _ in truth]
        assert [i.gt_id for i in im.instances] == list(range(len(truth)))
        for inst, (_, R, t) in zip(im.instances, truth):
            np.testing.assert_allclose(inst.R, R, atol=1e-12)
            np.testing.assert_allclose(inst.t, t, atol=1e-12)

    im = ds.image(0, 12)
    assert im.depth_scale == 0.1 and im.rgb_path.suffix == ".png" and not im.is_gray
    rgb = im.load_rgb()
    assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 0] == [12, 0, 200]).all()  # RGB order
    np.testing.assert_allclose(im.load_depth(), 600.0)  # 6000 * 0.1 mm
    i0, i1 = im.instances
    assert i0.bbox_obj == (10, 20, 30, 40) and i1.bbox_visib == (12, 21, 28, 38)
    assert (i0.px_count_all, i0.px_count_valid, i1.px_count_visib) == (1000, 990, 600)
    assert i0.visib_fract == pytest.approx(0.05) and i1.visib_fract == pytest.approx(0.95)
    assert i1.mask_path.name == "000012_000001.png" and i1.mask_visib_path.parent.name == "mask_visib"
    m = i1.load_mask_visib()
    assert m.dtype == bool and m.sum() == 3 * 4 and m[6, 7] and not m[5, 7]

    g = ds.image(7, 0)
    assert g.is_gray and g.depth_path is None and g.depth_scale == 1.0
    assert g.load_rgb().shape == (48, 64, 3)
    assert abs(int(g.load_rgb()[0, 0, 0]) - 77) <= 2  # jpg
    gi = g.instances[0]
    assert gi.bbox_obj is None and gi.visib_fract is None and gi.mask_path is None
    with pytest.raises(FileNotFoundError):
        gi.load_mask()
    with pytest.raises(FileNotFoundError):
        g.load_depth()
    with pytest.raises(KeyError):
        ds.image(7, 1)


def test_split_folder_directly_and_errors(tiny):
    a = BopDataset(tiny["root"] / "train")
    assert [im.key for im in a] == [im.key for im in BopDataset(tiny["root"], "train")]
    with pytest.raises(FileNotFoundError, match="split_dir"):
        BopDataset(tiny["root"])  # dataset root without split_dir: hint names 'train'
    with pytest.raises(FileNotFoundError):
        BopDataset(tiny["root"], "nope")


def test_visibility_filter(tiny):
    ds = BopDataset(tiny["root"], "train")
    keep = [(im.key, i.gt_id) for im, i in ds.instances(VisibilityFilter(min_visib_fract=0.1))]
    # gt 0 of scene 0 has visib 0.05 -> dropped; scene 7 has no info -> kept
    assert keep == [((0, 3), 1), ((0, 12), 1), ((7, 0), 0)]
    keep = ds.instances(VisibilityFilter(min_px_count_visib=200))
    assert [(im.key, i.gt_id) for im, i in keep] == [((0, 3), 1), ((0, 12), 1), ((7, 0), 0)]
    keep = ds.instances(VisibilityFilter(obj_ids={5}))
    assert [i.obj_id for _, i in keep] == [5, 5]
    assert len(ds.instances()) == 5 and ds.obj_ids() == [2, 5]


def test_targets_and_models_info(tiny):
    ds = BopDataset(tiny["root"], "train")
    tg = ds.test_targets()
    assert [(t.scene_id, t.im_id, t.obj_id, t.inst_count) for t in tg] == [(0, 3, 2, 2), (0, 12, 5, 1)]
    assert [im.key for im in ds.target_images()] == [(0, 3), (0, 12)]

    assert ds.models_dir() == tiny["root"] / "models"
    infos = ds.models_info()
    assert list(infos) == [2, 5]
    np.testing.assert_allclose(infos[2].bbox_min, [-1, -2, -3])
    np.testing.assert_allclose(infos[2].bbox_size, [2, 4, 6])
    assert infos[2].diameter == 100.0 and not infos[2].is_symmetric
    assert infos[5].is_symmetric and infos[5].symmetries_discrete.shape == (1, 4, 4)
    np.testing.assert_allclose(infos[5].symmetries_discrete[0], np.diag([-1.0, -1, 1, 1]))
    assert infos[5].symmetries_continuous[0]["axis"] == [0.0, 0.0, 1.0]
    # explicit file path, and a folder
    f = tiny["root"] / "models" / "models_info.json"
    assert list(read_models_info(f)) == list(read_models_info(f.parent)) == [2, 5]
    assert find_models_dir(tiny["root"] / "train", f) == f.parent
    with pytest.raises(FileNotFoundError):
        find_models_dir(tiny["root"], tiny["root"] / "train")
    # `crt6d synth` layout: models_info.json beside the scenes and again in models/ with the meshes
    split = tiny["root"] / "train"
    _dump(split / "models_info.json", {"2": {"diameter": 1, "min_x": 0, "min_y": 0, "min_z": 0,
                                             "size_x": 1, "size_y": 1, "size_z": 1}})
    assert find_models_dir(split) == split
    _dump(split / "models" / "models_info.json", {})
    (split / "models" / "obj_000002.ply").write_text("ply\n")
    assert find_models_dir(split) == split / "models"


@pytest.mark.lmo
@pytest.mark.skipif(not (LMO / "real-dev").is_dir(), reason="../shared/lmo not present")
def test_lmo_gt_matches_projected_models():
    """The box of the projected model vertices matches scene_gt_info bbox_obj within 2 px."""
    from crt6d.model.data.mesh import read_ply

    ds = BopDataset(LMO / "real-dev")
    assert len(ds) == 10 and ds.obj_ids() == [1, 5, 6, 8, 9, 10, 11, 12]
    assert len(ds.target_images()) == 10
    infos = ds.models_info()
    assert ds.models_dir() == LMO / "models"
    verts = {o: read_ply(LMO / "models" / f"obj_{o:06d}.ply").vertices.astype(np.float64) for o in infos}
    for o, v in verts.items():  # models_info box == vertex box
        np.testing.assert_allclose(v.min(0), infos[o].bbox_min, atol=0.01)
        np.testing.assert_allclose(v.max(0) - v.min(0), infos[o].bbox_size, atol=0.01)
    n = 0
    for im in ds:
        for inst in im.instances:
            if inst.px_count_all == 0:
                continue
            uv, _ = cv2.projectPoints(verts[inst.obj_id], cv2.Rodrigues(inst.R)[0], inst.t, im.K, None)
            uv = uv[:, 0]
            lo, hi = uv.min(0), uv.max(0)  # bbox_obj is not clipped to the image (objects leave it)
            # BOP writes bbox [x, y, max_x - x, max_y - y] (bop_toolkit misc.calc_2d_bbox: no +1) from
            # a rasterised mask, so the far edge sits ~1 px inside the vertex extent (measured: mean
            # +1.0 px, max 1.6 px over these 10 photos); 2 px still catches a transposed R or a wrong K.
            x, y, bw, bh = inst.bbox_obj
            np.testing.assert_allclose(lo, [x, y], atol=2, err_msg=f"{im.key} gt {inst.gt_id}")
            np.testing.assert_allclose(hi, [x + bw, y + bh], atol=2, err_msg=f"{im.key} gt {inst.gt_id}")
            n += 1
    assert n >= 70


def test_show_draws_boxes_where_they_project(tmp_path):
    """`crt6d show` on a one-object scene: the box corners' pixels are coloured, the rest stays black."""
    from crt6d.client.overlay import box_corners, color_for
    from crt6d.model.data import show

    K = np.array([[300.0, 0, 80.0], [0, 300.0, 60.0], [0, 0, 1]])
    R, t = _rot(0.3, -0.4, 0.2), np.array([5.0, -3.0, 500.0])
    scene = tmp_path / "split" / "000001"
    _dump(scene / "scene_camera.json", {"4": {"cam_K": K.ravel().tolist()}})
    _dump(scene / "scene_gt.json", {"4": [{"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(), "obj_id": 7}]})
    (scene / "rgb").mkdir()
    cv2.imwrite(str(scene / "rgb" / "000004.png"), np.zeros((120, 160, 3), np.uint8))
    info = {"diameter": 120.0, "min_x": -40, "min_y": -30, "min_z": -20, "size_x": 80, "size_y": 60, "size_z": 40}
    _dump(tmp_path / "models" / "models_info.json", {"7": info})
    out = tmp_path / "gt.png"
    assert show.main(["--data", str(tmp_path / "split"), "--scene", "1", "--image", "4", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    uv = cv2.projectPoints(box_corners([-40, -30, -20], [80, 60, 40]), cv2.Rodrigues(R)[0], t, K, None)[0][:, 0]
    col = np.array(color_for(7))
    for u, v in uv:  # a corner pixel (3x3 neighbourhood) carries the object's colour
        patch = img[int(round(v)) - 1:int(round(v)) + 2, int(round(u)) - 1:int(round(u)) + 2].reshape(-1, 3)
        assert (np.abs(patch.astype(int) - col).sum(1) < 120).any(), (u, v)
    assert (img[:8, -8:] == 0).all()  # far corner of the image untouched
    assert show.main(["--data", str(tmp_path / "split"), "--scene", "1", "--image", "5", "--out", str(out)]) == 2


@pytest.mark.lmo
@pytest.mark.skipif(not (LMO / "real-dev").is_dir(), reason="../shared/lmo not present")
def test_show_lmo(tmp_path):
    from crt6d.model.data import show

    out = tmp_path / "lmo.png"
    assert show.main(["--data", str(LMO / "real-dev"), "--scene", "2", "--image", "3", "--out", str(out),
                      "--n-keypoints", "8"]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (480, 640, 3)
    assert (img != cv2.imread(str(LMO / "real-dev" / "000002" / "rgb" / "000003.png"))).any(axis=2).mean() > 0.01
