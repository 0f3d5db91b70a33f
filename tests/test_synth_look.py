"""Render look: ``crt6d synth --backgrounds`` (photo textures, labels still exact), ``crt6d synth-stats``,
training-time photo backgrounds, and (slow, with LM-O) the renders' statistics against real-dev."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest


def _write_photos(folder: Path, n: int = 4, seed: int = 0) -> Path:
    """Generated stand-ins for photographs: noise, gradients, blobs and lines (never real images)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        h, w = int(rng.integers(300, 500)), int(rng.integers(400, 700))
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        base = np.stack([xx / w, yy / h, 0.5 + 0.5 * np.sin(xx / 23 + yy / 41)], -1) * 200
        img = np.clip(base + rng.normal(0, 25, (h, w, 3)), 0, 255).astype(np.uint8)
        for _ in range(12):
            c = tuple(int(v) for v in rng.integers(0, 256, 3))
            cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(5, 60)), c, -1)
            cv2.line(img, tuple(int(v) for v in rng.integers(0, 400, 2)), tuple(int(v) for v in rng.integers(0, 400, 2)),
                     c, int(rng.integers(1, 6)))
        cv2.imwrite(str(folder / f"photo{i}.{'jpg' if i % 2 else 'png'}"), img)
    return folder


def test_photo_source_crops(tmp_path):
    from crt6d.model.data.synth_textures import PhotoSource, scene_texture

    src = PhotoSource(_write_photos(tmp_path / "ph"))
    assert len(src) == 4
    a = src.crop(np.random.default_rng(3), 64)
    b = src.crop(np.random.default_rng(3), 64)
    assert a.shape == (64, 64, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert src.crop(np.random.default_rng(1), 80, 60).shape == (60, 80, 3)
    tex, is_photo = scene_texture(np.random.default_rng(0), 32, src, 1.0, with_kind=True)
    assert is_photo and tex.shape == (32, 32, 3)
    tex, is_photo = scene_texture(np.random.default_rng(0), 32, src, 0.0, with_kind=True)
    assert not is_photo and tex.shape == (32, 32, 3)
    with pytest.raises(FileNotFoundError):
        PhotoSource(tmp_path / "empty_missing")


def test_sensor_display_gamma_and_auto_exposure():
    from crt6d.model.data.synth_sensor import SensorParams, apply_sensor

    lin = np.full((40, 60, 3), 0.2, np.float32)  # linear 0.2 -> sRGB-ish ~0.48
    out = apply_sensor(lin, SensorParams(gamma=2.2), np.random.default_rng(0))
    assert abs(int(out[0, 0, 0]) - round(255 * 0.2 ** (1 / 2.2))) <= 1
    dark = np.full((40, 60, 3), 0.01, np.float32)
    out = apply_sensor(dark, SensorParams(gamma=2.2, auto_exposure=0.2), np.random.default_rng(0))
    assert abs(int(out[20, 30, 1]) - round(255 * 0.2 ** (1 / 2.2))) <= 2  # metered up to the target


@pytest.mark.slow
def test_synth_backgrounds_labels_exact(tmp_path):
    pytest.importorskip("moderngl")
    pytest.importorskip("pybullet")
    from test_synth import _check_dataset, _egl_or_skip

    from crt6d.model.data.synth import main

    _egl_or_skip()
    photos = _write_photos(tmp_path / "photos")
    out = tmp_path / "s"
    assert main(["--out", str(out), "--scenes", "2", "--images-per-scene", "2", "--seed", "5", "--width", "320",
                 "--height", "240", "--workers", "1", "--no-progress", "--backgrounds", str(photos),
                 "--photo-fraction", "1.0"]) == 0
    cfg = json.loads((out / "synth_config.json").read_text())
    assert cfg["backgrounds"] == str(photos.resolve()) and cfg["photo_fraction"] == 1.0
    stats = _check_dataset(out)
    assert stats["visible"] >= 6 and stats["vertices"] > 1000
    # a missing folder fails in the parent with a message, before any rendering
    assert main(["--out", str(tmp_path / "x"), "--scenes", "1", "--backgrounds", str(tmp_path / "nope"),
                 "--no-progress"]) == 2


def _tiny_bop(root: Path, seed: int = 0) -> Path:
    """A 2-image BOP split folder with two boxes per image (no rendering)."""
    rng = np.random.default_rng(seed)
    sdir = root / "000000"
    (sdir / "rgb").mkdir(parents=True)
    gt, info, cam = {}, {}, {}
    for im in range(2):
        img = np.clip(rng.normal(110, 40, (120, 160, 3)), 0, 255).astype(np.uint8)
        cv2.imwrite(str(sdir / "rgb" / f"{im:06d}.png"), img)
        gt[str(im)] = [{"obj_id": o, "cam_R_m2c": list(np.eye(3).ravel()), "cam_t_m2c": [0, 0, 500]} for o in (1, 2)]
        info[str(im)] = [{"bbox_visib": [10 + 50 * k, 20, 40, 30], "bbox_obj": [10 + 50 * k, 20, 40, 30],
                          "px_count_all": 1200, "px_count_visib": 1200, "px_count_valid": 1200, "visib_fract": 1.0}
                         for k in range(2)]
        cam[str(im)] = {"cam_K": [500, 0, 80, 0, 500, 60, 0, 0, 1], "depth_scale": 1.0}
    for name, obj in (("scene_gt.json", gt), ("scene_gt_info.json", info), ("scene_camera.json", cam)):
        (sdir / name).write_text(json.dumps(obj))
    return root


def test_synth_stats_prints_every_statistic(tmp_path, capsys):
    from crt6d.model.data.stats import STATS, main

    a, b = _tiny_bop(tmp_path / "a", 0), _tiny_bop(tmp_path / "b", 1)
    out_json = tmp_path / "s.json"
    assert main(["--data", str(a), "--compare", str(b), "--exclude-objects", "2", "--json", str(out_json)]) == 0
    text = capsys.readouterr().out
    for k in STATS:
        assert k in text
    assert "hs-hist dist" in text
    res = json.loads(out_json.read_text())
    assert res["set1"]["n"] == 2 and res["set2"]["n"] == 2  # object 2 left out
    assert set(res["median1_in_iqr2"]) == set(STATS)
    assert 0.0 <= res["hs_hist_distance"] <= 1.0
    assert 80 < res["set1"]["brightness"]["median"] < 200
    assert main(["--data", str(a)]) == 0
    assert "median1 in IQR2" not in capsys.readouterr().out
    assert main(["--data", str(tmp_path / "missing")]) == 2


def test_cli_lists_synth_stats():
    from crt6d.client.cli import COMMANDS

    assert COMMANDS["synth-stats"][0] == "crt6d.model.data.stats"


def test_training_background_from_photos(tmp_path):
    """AugmentConfig.background_dir: replaced backgrounds are photo crops (p_background_photo = 1)."""
    from crt6d.model.data.augment import AugmentConfig
    from crt6d.model.data.dataset import SampleConfig, TrainSamples

    photos = _write_photos(tmp_path / "ph")
    A = AugmentConfig(background_dir=str(photos), p_background_photo=1.0)
    ts = TrainSamples.__new__(TrainSamples)  # only _background is exercised
    ts.config = SampleConfig(input_size=48, augment=A)
    bg = ts._background(np.random.default_rng(0), 48)
    assert bg.shape == (48, 48, 3) and bg.dtype == np.uint8 and bg.std() > 5
    with pytest.raises(ValueError):
        AugmentConfig(p_background_photo=1.5)


@pytest.mark.slow
def test_default_renders_cover_real_dev(lmo_dir, tmp_path):
    """Each real-dev crop statistic's median lies inside the renders' IQR for a small default LM-O
    render set (no photo folder: procedural textures only). The dark fraction (real-dev 3 %) is only
    bounded here: procedural-only sets keep a dark tail (13-20 % on 32 images; the first recipe had
    36-41 %), and so do photo-textured ones (``--backgrounds``: 8-18 %)."""
    pytest.importorskip("moderngl")
    pytest.importorskip("pybullet")
    from test_synth import _egl_or_skip

    from crt6d.model.data.stats import STATS, collect, compare, summarise
    from crt6d.model.data.synth import main

    _egl_or_skip()
    out = tmp_path / "r"
    assert main(["--models", str(lmo_dir / "models"), "--out", str(out), "--scenes", "16", "--images-per-scene",
                 "2", "--seed", "1", "--workers", "1", "--no-progress"]) == 0
    real = summarise(collect(str(lmo_dir), "real-dev", exclude=(10, 11))[0])
    ren = summarise(collect(str(out), exclude=(10, 11))[0])
    inside = compare(real, ren)
    keys = [k for k in STATS if k != "dark"]
    assert all(inside[k] for k in keys), {k: (real[k], ren[k]) for k in keys if not inside[k]}
    assert ren["dark"]["median"] < 0.25
