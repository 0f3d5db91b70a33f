"""``crt6d synth`` output checked independently of the renderer.

The labels are re-derived from the written files and the models only: vertices projected with
``cv2.projectPoints`` must fall in the ``mask``; rays through pixel centres (numpy Moller-Trumbore,
no OpenGL) must hit the posed model exactly where the mask says so, at the depth the depth PNG says;
``scene_gt_info`` must agree with the mask pixel counts; and the same seed must give the same bytes.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("moderngl")
pytest.importorskip("pybullet")

from crt6d.model.data.mesh import read_ply  # noqa: E402
from crt6d.model.data.synth import Camera, SynthConfig, generate, main  # noqa: E402

pytestmark = pytest.mark.slow

_LMO_MODELS = [Path(__file__).resolve().parents[1] / ".." / "shared" / "lmo" / "models",
               Path("/work/shared/lmo/models")]


def _egl_or_skip():
    import moderngl

    try:
        moderngl.create_standalone_context(backend="egl").release()
    except Exception as e:  # pragma: no cover - machines without EGL / Mesa
        pytest.skip(f"no headless EGL context: {e}")


def _ray_hits(mesh, R, t, K, pix: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Camera z (mm) of the nearest intersection of the pixel-centre rays with the posed mesh
    (inf where the ray misses). pix [N,2] integer (u, v)."""
    v = mesh.vertices.astype(np.float64) @ R.T + t
    a, b, c = v[mesh.faces[:, 0]], v[mesh.faces[:, 1]], v[mesh.faces[:, 2]]
    e1, e2 = b - a, c - a
    # cull triangles whose projection's bbox cannot contain any of the pixels
    dirs = (np.linalg.inv(K) @ np.concatenate([pix, np.ones((len(pix), 1))], 1).T).T  # z = 1
    out = np.full(len(pix), np.inf)
    for i in range(0, len(pix), chunk):
        d = dirs[i:i + chunk]
        p = np.cross(d[:, None, :], e2[None])                     # [r,T,3]
        det = np.einsum("tk,rtk->rt", e1, p)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = -a                                                     # origin (0) - a
        u = np.einsum("tk,rtk->rt", s, p) * inv
        q = np.cross(s, e1)                                        # [T,3]
        w = np.einsum("rk,tk->rt", d, q) * inv
        dist = np.einsum("tk,tk->t", e2, q)[None] * inv
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (dist > 0)
        out[i:i + chunk] = np.where(hit, dist, np.inf).min(axis=1)
    return out


def _bbox(mask):
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def _check_dataset(root: Path, n_rays: int = 160, seed: int = 0) -> dict:
    """Independent label checks over every image of a synth output folder; returns counters."""
    rng = np.random.default_rng(seed)
    models = {}
    stats = {"instances": 0, "vertices": 0, "rays": 0, "visible": 0}
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    expected_targets = []
    for sdir in sorted(p for p in root.iterdir() if p.is_dir() and p.name.isdigit()):
        gt = json.loads((sdir / "scene_gt.json").read_text())
        info = json.loads((sdir / "scene_gt_info.json").read_text())
        cams = json.loads((sdir / "scene_camera.json").read_text())
        for im_key, gts in gt.items():
            im = int(im_key)
            K = np.asarray(cams[im_key]["cam_K"], np.float64).reshape(3, 3)
            scale = cams[im_key]["depth_scale"]
            depth = cv2.imread(str(sdir / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert depth.dtype == np.uint16
            depth_mm = depth.astype(np.float64) * scale
            rgb = cv2.imread(str(next((sdir / "rgb").glob(f"{im:06d}.*"))))
            H, W = depth.shape
            assert rgb.shape == (H, W, 3)
            per_obj: dict[int, int] = {}
            for g, (ann, inf) in enumerate(zip(gts, info[im_key])):
                oid = ann["obj_id"]
                if oid not in models:
                    models[oid] = read_ply(root / "models" / f"obj_{oid:06d}.ply")
                mesh = models[oid]
                R = np.asarray(ann["cam_R_m2c"], np.float64).reshape(3, 3)
                t = np.asarray(ann["cam_t_m2c"], np.float64)
                mask = cv2.imread(str(sdir / "mask" / f"{im:06d}_{g:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
                visib = cv2.imread(str(sdir / "mask_visib" / f"{im:06d}_{g:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
                stats["instances"] += 1

                # scene_gt_info agrees with the masks
                assert not np.any(visib & ~mask)
                assert inf["px_count_visib"] == int(visib.sum())
                assert inf["px_count_all"] >= int(mask.sum())
                assert inf["px_count_valid"] == int((depth[mask] > 0).sum())
                if inf["px_count_all"]:
                    assert inf["visib_fract"] == pytest.approx(visib.sum() / inf["px_count_all"])
                assert inf["bbox_visib"] == _bbox(visib)
                if visib.any():
                    bo = inf["bbox_obj"]
                    inside = bo[0] >= 0 and bo[1] >= 0 and bo[0] + bo[2] <= W and bo[1] + bo[3] <= H
                    if inside:  # not truncated: the full silhouette is all in the image
                        assert bo == _bbox(mask) and inf["px_count_all"] == int(mask.sum())
                if inf["visib_fract"] >= 0.1:
                    per_obj[oid] = per_obj.get(oid, 0) + 1
                if not mask.any():
                    continue
                stats["visible"] += 1

                # 1. every projected model vertex lies in (the 1-px dilation of) the full mask
                pc = mesh.vertices.astype(np.float64) @ R.T + t
                uv, _ = cv2.projectPoints(mesh.vertices.astype(np.float64), cv2.Rodrigues(R)[0], t, K, None)
                ui = np.rint(uv[:, 0]).astype(int)
                ok = (pc[:, 2] > 0) & (ui[:, 0] >= 1) & (ui[:, 0] < W - 1) & (ui[:, 1] >= 1) & (ui[:, 1] < H - 1)
                dil = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
                assert np.all(dil[ui[ok, 1], ui[ok, 0]]), "projected vertices fall outside the mask"
                stats["vertices"] += int(ok.sum())

                # 2. rays through pixel centres: inside the mask they hit the model, on the ring
                #    just outside they miss; at visible pixels the depth PNG equals the hit depth
                ring = dil & ~mask
                ring |= mask & ~(cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
                picks = []
                for region in (mask, ring, visib):
                    ys, xs = np.nonzero(region)
                    if len(xs):
                        sel = rng.choice(len(xs), size=min(n_rays, len(xs)), replace=False)
                        picks.append(np.stack([xs[sel], ys[sel]], 1))
                pix = np.concatenate(picks)
                z = _ray_hits(mesh, R, t, K, pix.astype(np.float64))
                inm = mask[pix[:, 1], pix[:, 0]]
                agree = np.isfinite(z) == inm
                assert agree.mean() >= 0.99, f"mask vs ray casting agree on {agree.mean():.3f} only"
                vis = visib[pix[:, 1], pix[:, 0]] & np.isfinite(z)
                if vis.any():
                    dz = depth_mm[pix[vis, 1], pix[vis, 0]] - z[vis]
                    assert np.mean(np.abs(dz) <= 0.5 + scale) >= 0.97, "visible depth != model depth"
                    assert np.median(np.abs(dz)) <= 0.5 * scale + 0.05
                # nothing is rendered behind the model where the model covers the pixel
                cov = inm & np.isfinite(z) & (depth_mm[pix[:, 1], pix[:, 0]] > 0)
                assert np.mean(depth_mm[pix[cov, 1], pix[cov, 0]] <= z[cov] + 0.5 + scale) >= 0.99
                stats["rays"] += len(pix)
            expected_targets += [{"im_id": im, "inst_count": n, "obj_id": o, "scene_id": int(sdir.name)}
                                 for o, n in sorted(per_obj.items())]
    key = lambda r: (r["scene_id"], r["im_id"], r["obj_id"])  # noqa: E731
    assert sorted(targets, key=key) == sorted(expected_targets, key=key)
    return stats


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    _egl_or_skip()
    root = tmp_path_factory.mktemp("synth") / "a"
    cfg = SynthConfig(out=str(root), scenes=2, images_per_scene=2, seed=7,
                      camera=Camera().resized(320, 240))
    generate(cfg, workers=1, progress=False)
    return cfg


def test_layout(tiny):
    root = Path(tiny.out)
    for f in ("models_info.json", "camera.json", "test_targets_bop19.json", "models/models_info.json"):
        assert (root / f).is_file(), f
    cam = json.loads((root / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (320, 240)
    for s in ("000000", "000001"):
        for f in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
            assert (root / s / f).is_file()
        gt = json.loads((root / s / "scene_gt.json").read_text())
        assert sorted(gt) == ["0", "1"] and len(gt["0"]) >= 3
        for im in ("000000", "000001"):
            assert (root / s / "rgb" / f"{im}.png").is_file()
            assert (root / s / "mask_visib" / f"{im}_000000.png").is_file()
        info = json.loads((root / s / "scene_gt_info.json").read_text())
        fr = [x["visib_fract"] for x in info["0"] + info["1"]]
        assert max(fr) > 0.3  # the camera looks at the objects


def test_labels_procedural(tiny):
    stats = _check_dataset(Path(tiny.out))
    assert stats["visible"] >= 6 and stats["vertices"] > 1000


def _assert_same_files(root: Path, other: Path) -> None:
    """Both dataset folders hold the same files, byte for byte (synth_config.json aside: it names the folder)."""
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file() and p.name != "synth_config.json")
    assert files == sorted(p.relative_to(other) for p in other.rglob("*")
                           if p.is_file() and p.name != "synth_config.json")
    for rel in files:
        assert (root / rel).read_bytes() == (other / rel).read_bytes(), rel


def test_deterministic_across_workers(tiny, tmp_path):
    other = tmp_path / "b"
    assert main(["--out", str(other), "--scenes", "2", "--images-per-scene", "2", "--seed", "7",
                 "--width", "320", "--height", "240", "--workers", "2", "--no-progress"]) == 0
    _assert_same_files(Path(tiny.out), other)


def test_other_seed_differs(tiny, tmp_path):
    cfg = SynthConfig(out=str(tmp_path / "c"), scenes=1, images_per_scene=1, seed=8,
                      camera=Camera().resized(320, 240))
    generate(cfg, workers=1, progress=False)
    a = (Path(tiny.out) / "000000" / "rgb" / "000000.png").read_bytes()
    assert a != (tmp_path / "c" / "000000" / "rgb" / "000000.png").read_bytes()


def test_renderer_pixel_centres_exact():
    """A fronto-parallel square covers exactly the pixels whose centres project inside it."""
    _egl_or_skip()
    from crt6d.model.data.mesh import Mesh
    from crt6d.model.data.render import DrawItem, Lighting, Renderer

    ren = Renderer(64, 48)
    try:
        K = np.array([[100.0, 0, 30.3], [0, 110.0, 20.6], [0, 0, 1]])
        h = 61.0  # half size (mm) at z = 500: edges at u = 30.3 +- 12.2, v = 20.6 +- 13.42
        v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
        ren.add_mesh("q", Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]), None, None))
        T = np.eye(4)
        T[2, 3] = 500.0
        out = ren.render([DrawItem("q", T, 3)], K, Lighting())
        mask = ren.render_masks([DrawItem("q", T, 3)], K)[0]
        u = np.arange(64)[None, :]
        vv = np.arange(48)[:, None]
        expect = (np.abs(u - 30.3) < 12.2) & (np.abs(vv - 20.6) < 13.42)
        np.testing.assert_array_equal(out.inst == 3, expect)
        np.testing.assert_array_equal(mask.mask, expect)
        np.testing.assert_allclose(out.depth[expect], 500.0, atol=1e-3)
        assert np.all(out.depth[~expect] == 0)
    finally:
        ren.release()


def _square_scene(ren, K, T):
    from crt6d.model.data.mesh import Mesh
    from crt6d.model.data.render import DrawItem, Lighting

    h = 61.0
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    ren.add_mesh("q", Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]), None, None))
    return ren.render([DrawItem("q", T, 3)], K, Lighting()), ren.render_masks([DrawItem("q", T, 3)], K)[0]


def test_renderer_independent_of_other_gl_contexts():
    """A renderer keeps drawing its own scene after other GL contexts were created and released in
    the process (another renderer, an EGL probe): each operation makes its own context current."""
    _egl_or_skip()
    import moderngl

    from crt6d.model.data.render import DrawItem, Lighting, Renderer

    K = np.array([[100.0, 0, 30.3], [0, 110.0, 20.6], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 500.0
    u, vv = np.arange(64)[None, :], np.arange(48)[:, None]
    expect = (np.abs(u - 30.3) < 12.2) & (np.abs(vv - 20.6) < 13.42)
    a = Renderer(64, 48)
    b = Renderer(80, 60)
    try:
        _square_scene(a, K, T)
        out_b, _ = _square_scene(b, K, T)          # b's context was made current last
        moderngl.create_standalone_context(backend="egl").release()   # leaves a dead context current
        for _ in range(2):
            out = a.render([DrawItem("q", T, 3)], K, Lighting())
            mask = a.render_masks([DrawItem("q", T, 3)], K)[0]
            np.testing.assert_array_equal(out.inst == 3, expect)
            np.testing.assert_array_equal(mask.mask, expect)
            np.testing.assert_allclose(out.depth[expect], 500.0, atol=1e-3)
            assert np.all(out.depth[~expect] == 0)
            again = b.render([DrawItem("q", T, 3)], K, Lighting())
            np.testing.assert_array_equal(again.inst, out_b.inst)
            np.testing.assert_array_equal(again.depth, out_b.depth)
    finally:
        a.release()
        b.release()


def test_labels_after_other_work_in_process(tmp_path):
    """The sequence that once corrupted labels: an in-process render (cached renderer), training
    samples read from it (torch, OpenCV), a standalone EGL probe created and released, then a second
    in-process render reusing the cached renderer. The second set's labels pass the independent
    checks (ray casting, projected vertices, mask counts)."""
    _egl_or_skip()
    from crt6d.model.data.bop import BopDataset
    from crt6d.model.data.dataset import SampleConfig, TrainSamples
    from crt6d.model.objects import procedural_object_set

    first = tmp_path / "first"
    assert main(["--models", "procedural", "--out", str(first), "--scenes", "1", "--images-per-scene", "2",
                 "--seed", "11", "--width", "320", "--height", "240", "--workers", "1", "--no-progress"]) == 0
    samples = TrainSamples(BopDataset(first), procedural_object_set(n_keypoints=8), SampleConfig(input_size=64),
                           seed=1)
    assert samples[0]["image"].shape[-1] == 64
    _egl_or_skip()  # creates and releases another context
    second = tmp_path / "second"
    cfg = SynthConfig(out=str(second), scenes=1, images_per_scene=2, seed=7, camera=Camera().resized(320, 240))
    generate(cfg, workers=1, progress=False)
    stats = _check_dataset(second)
    assert stats["visible"] >= 3 and stats["vertices"] > 500


def _lmo_models():
    for p in _LMO_MODELS:
        if (p / "models_info.json").is_file():
            return p.resolve()
    return None


@pytest.mark.lmo
def test_labels_lmo(tmp_path):
    models = _lmo_models()
    if models is None:
        pytest.skip("../shared/lmo/models not available")
    _egl_or_skip()
    cfg = SynthConfig(out=str(tmp_path / "lmo"), models=str(models), scenes=1, images_per_scene=2, seed=3,
                      camera=Camera().resized(320, 240))
    generate(cfg, workers=1, progress=False)
    stats = _check_dataset(Path(cfg.out), n_rays=60)
    assert stats["visible"] >= 4


def test_physics_drop_rests_on_table_deterministically():
    from crt6d.model.data.physics import drop_objects
    from crt6d.model.data.procedural import procedural_objects

    meshes, _ = procedural_objects()
    vs = [m.vertices for m in meshes.values()]
    a = drop_objects(vs, np.random.default_rng(5), spread=120.0)
    b = drop_objects(vs, np.random.default_rng(5), spread=120.0)
    for Ta, Tb, v in zip(a, b, vs):
        np.testing.assert_array_equal(Ta, Tb)
        np.testing.assert_allclose(Ta[:3, :3] @ Ta[:3, :3].T, np.eye(3), atol=1e-6)
        w = v @ Ta[:3, :3].T + Ta[:3, 3]
        assert -2.0 < w[:, 2].min() < 150.0  # on the table (or on another object), not through it
    lowest = sorted(float((v @ T[:3, :3].T + T[:3, 3])[:, 2].min()) for T, v in zip(a, vs))
    assert lowest[len(lowest) // 2] < 3.0  # most of them touch the table


def test_upright_drop_stands_on_its_base():
    """An upright start keeps a box that can stand on its base standing (model +z within the start tilt
    of world +z) and a tumbling start of the same box does not always end so; the tilt is bounded."""
    from crt6d.model.data.physics import drop_objects, upright_rotation

    rng = np.random.default_rng(0)
    for _ in range(200):
        R = upright_rotation(rng, 10.0)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.degrees(np.arccos(np.clip(R[2, 2], -1, 1))) <= 10.0 + 1e-9
    # a 60 x 50 x 90 mm box (tipping angle 18 deg and more): corners of the box as its vertices
    box = np.array([[x, y, z] for x in (-30, 30) for y in (-25, 25) for z in (-45, 45)], float)
    cos_up = []
    for seed in range(6):
        (up,) = drop_objects([box], np.random.default_rng(seed), spread=10.0, upright=[True])
        (free,) = drop_objects([box], np.random.default_rng(seed), spread=10.0, upright=[False])
        assert up[2, 2] > np.cos(np.radians(12.0))  # still standing on its base
        cos_up.append(free[2, 2])
    assert min(cos_up) < 0.9  # from random orientations it lands on other faces too


def test_synth_config_rejects_bad_upright_fraction(tmp_path):
    with pytest.raises(ValueError, match="upright_fraction"):
        SynthConfig(out=str(tmp_path), upright_fraction=1.5)


def test_recorded_drops_replay_to_the_same_dataset(tiny, tmp_path, monkeypatch):
    """Drops recorded with pybullet, then replayed with pybullet made unimportable: every file the same."""
    drops = tmp_path / "drops"
    assert main(["--record-drops", str(drops), "--scenes", "2", "--images-per-scene", "2", "--seed", "7",
                 "--width", "320", "--height", "240", "--workers", "1", "--no-progress"]) == 0
    assert sorted(p.name for p in drops.iterdir()) == ["000000.json", "000001.json"]
    monkeypatch.setitem(sys.modules, "pybullet", None)  # `import pybullet` now raises ImportError
    other = tmp_path / "replayed"
    assert main(["--out", str(other), "--drops", str(drops), "--scenes", "2", "--images-per-scene", "2",
                 "--seed", "7", "--width", "320", "--height", "240", "--workers", "1", "--no-progress"]) == 0
    _assert_same_files(Path(tiny.out), other)


def test_recorded_drops_refuse_other_options(tiny, tmp_path, capsys):
    drops = tmp_path / "drops"
    assert main(["--record-drops", str(drops), "--scenes", "1", "--images-per-scene", "1", "--seed", "7",
                 "--workers", "1", "--no-progress"]) == 0
    with pytest.raises(ValueError, match="scene 0 was recorded for other bodies"):  # another seed's scene
        main(["--out", str(tmp_path / "x"), "--drops", str(drops), "--scenes", "1", "--images-per-scene", "1",
              "--seed", "8", "--width", "320", "--height", "240", "--workers", "1", "--no-progress"])
    with pytest.raises(FileNotFoundError, match="no recorded drop for scene 1"):
        main(["--out", str(tmp_path / "y"), "--drops", str(drops), "--scenes", "1", "--scene-offset", "1",
              "--images-per-scene", "1", "--seed", "7", "--width", "320", "--height", "240", "--workers", "1",
              "--no-progress"])
    assert main(["--out", str(tmp_path / "z"), "--drops", str(tmp_path / "absent"), "--no-progress"]) == 2
    assert "--drops" in capsys.readouterr().err


def test_trajectory_is_one_static_scene_on_a_smooth_path(tmp_path):
    """``crt6d synth --trajectory``: consecutive frames of one static scene (every object's world pose is the
    same in every frame), the camera moving a little from frame to frame, labels right, deterministic."""
    _egl_or_skip()
    args = ["--scenes", "1", "--images-per-scene", "6", "--seed", "5", "--width", "160", "--height", "120",
            "--trajectory", "--orbit-deg", "30", "--orbit-elevation", "30", "34", "--orbit-distance", "600", "640",
            "--targets", "2", "3", "--workers", "1", "--no-progress"]
    root = tmp_path / "seq"
    assert main(["--out", str(root), *args]) == 0
    cams = json.loads((root / "000000" / "scene_camera.json").read_text())
    gts = json.loads((root / "000000" / "scene_gt.json").read_text())
    assert sorted(int(k) for k in gts) == list(range(6))
    world, eyes = [], []
    for k in sorted(gts, key=int):
        T_w2c = np.eye(4)
        T_w2c[:3, :3] = np.reshape(cams[k]["cam_R_w2c"], (3, 3))
        T_w2c[:3, 3] = cams[k]["cam_t_w2c"]
        eyes.append(-T_w2c[:3, :3].T @ T_w2c[:3, 3])
        poses = []
        for g in gts[k]:
            T = np.eye(4)
            T[:3, :3] = np.reshape(g["cam_R_m2c"], (3, 3))
            T[:3, 3] = g["cam_t_m2c"]
            poses.append(np.linalg.inv(T_w2c) @ T)
        world.append(np.stack(poses))
        assert [g["obj_id"] for g in gts[k]] == [g["obj_id"] for g in gts["0"]]
    np.testing.assert_allclose(np.stack(world), np.broadcast_to(world[0], (6, *world[0].shape)), atol=1e-3)
    steps = np.linalg.norm(np.diff(np.stack(eyes), axis=0), axis=1)
    assert np.all(steps > 1.0) and steps.max() < 0.2 * np.linalg.norm(eyes[0]), steps  # moving, smoothly
    _check_dataset(root, n_rays=40)
    other = tmp_path / "again"
    assert main(["--out", str(other), *args]) == 0
    _assert_same_files(root, other)


def test_trajectory_options_are_checked(tmp_path, capsys):
    with pytest.raises(ValueError, match="orbit_distance"):
        SynthConfig(out=str(tmp_path), trajectory=True, orbit_distance=(100.0, 900.0))
    assert main(["--out", str(tmp_path / "x"), "--targets", "3", "40", "--no-progress"]) == 2
    assert "--targets" in capsys.readouterr().err
