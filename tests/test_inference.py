"""The one inference path: ``crt6d eval`` and the served engine give identical poses for the same inputs."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
httpx = pytest.importorskip("httpx")

from crt6d.model.inference import InferenceCore, crop_detections, pack_images, resolve_precision  # noqa: E402

K = np.array([[210.0, 0, 80.5], [0, 205.0, 59.0], [0, 0, 1]])
W, H = 160, 120
# (obj_id, bbox_visib): three crops of one image
BOXES = [(1, [20, 15, 50, 40]), (2, [70, 30, 60, 70]), (3, [100, 5, 30, 45])]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from crt6d.model.checkpoint import make_random_checkpoint

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("inference")
    ckpt = make_random_checkpoint(tmp / "random.safetensors", preset="tiny")
    scene = tmp / "bop" / "test" / "000001"
    (scene / "rgb").mkdir(parents=True)
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([xx * 1.5, yy * 2.0, (xx + yy) % 255], -1).astype(np.uint8)  # RGB
    img = np.clip(img.astype(int) + np.random.default_rng(3).integers(-20, 20, img.shape), 0, 255).astype(np.uint8)
    cv2.imwrite(str(scene / "rgb" / "000000.png"), img[:, :, ::-1])
    gts = [{"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0.0, 0.0, 800.0], "obj_id": o} for o, _ in BOXES]
    infos = [{"bbox_obj": b, "bbox_visib": b, "px_count_all": 100, "px_count_visib": 90, "visib_fract": 0.9}
             for _, b in BOXES]
    for name, obj in (("scene_camera", {"0": {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}}),
                      ("scene_gt", {"0": gts}), ("scene_gt_info", {"0": infos})):
        (scene / f"{name}.json").write_text(json.dumps(obj))
    return ckpt, tmp / "bop", img


def _eval_path(ckpt: Path, data: Path, n_iter: int | None = None):
    """What ``crt6d eval`` runs: the core from the checkpoint, then run.run_model over GT-box requests."""
    from crt6d.model.data.bop import BopDataset
    from crt6d.model.eval import run

    core, _ = InferenceCore.from_checkpoint(ckpt, device="cpu", precision="auto")
    ds = BopDataset(data, "test")
    im = ds.image(1, 0)
    reqs = [run.CropRequest(1, 0, inst.obj_id, tuple(float(v) for v in inst.bbox_visib), 1.0, inst.gt_id)
            for inst in im.instances]
    preds = run.run_model(core, {(1, 0): im}, reqs, n_iter, batch=len(reqs), progress=False)
    return core, preds


def test_eval_and_served_poses_are_identical(setup):
    from crt6d.service.config import ServiceConfig
    from crt6d.service.engine import load_engine
    from tests.test_service import ServerThread  # noqa: F401 - the same threaded Runner as the service tests

    ckpt, data, img = setup
    core, preds = _eval_path(ckpt, data)
    engine = load_engine(ckpt, device="cpu", precision="auto")
    assert engine.info.precision == core.precision == ("bf16" if resolve_precision("auto", "cpu") else "fp32")
    cfg = ServiceConfig(host="127.0.0.1", http_port=0, grpc_port=0, device="cpu", max_batch_size=16,
                        max_delay_ms=50, warmup=True)
    ok, png = cv2.imencode(".png", img[:, :, ::-1])
    body = {"image": base64.b64encode(png.tobytes()).decode(),
            "camera": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]},
            "detections": [{"obj_id": o, "bbox": [float(v) for v in b]} for o, b in BOXES],
            "options": {"trace": True}}
    with ServerThread(cfg, engine) as s:
        r = httpx.post(s.url + "/v1/estimate", json=body, timeout=60)
    assert r.status_code == 200, r.text
    poses = r.json()["poses"]
    assert len(poses) == len(BOXES) == len(preds.R)
    for i, p in enumerate(poses):
        R = np.array([it["R"] for it in p["trace"]], np.float64).reshape(-1, 3, 3)
        t = np.array([it["t"] for it in p["trace"]], np.float64)
        assert R.shape == preds.R[i].shape
        np.testing.assert_array_equal(R, preds.R[i])
        np.testing.assert_array_equal(t, preds.t[i])
        np.testing.assert_array_equal(np.reshape(p["R"], (3, 3)), preds.R[i, -1])


def test_estimate_and_test_input_use_the_core_crops(setup):
    """InferenceCore.estimate (one image, its detections) equals the batch run; make_test_input packs
    the same crop tensor."""
    from crt6d.model.data.dataset import make_test_input

    ckpt, data, img = setup
    core, preds = _eval_path(ckpt, data)
    outs = core.estimate(img, K, [o for o, _ in BOXES], [b for _, b in BOXES])
    for o, R in zip(outs, preds.R):
        np.testing.assert_array_equal(o.R, R)
    crops, boxes = crop_detections(img, [BOXES[1][1]], core.input_size)
    inp = make_test_input(img, K, BOXES[1][1], 1, core.input_size)
    assert torch.equal(inp["image"], pack_images(crops, channels_last=False)[0])
    assert np.allclose(inp["box"].numpy(), boxes[0])


def test_mixed_batches_slice_trajectories(setup):
    """Crops wanting fewer iterations get the prefix of a full run; refine-only crops start from their pose."""
    ckpt, data, img = setup
    core, _ = InferenceCore.from_checkpoint(ckpt, device="cpu", precision="fp32")
    full = core.inputs(img, K, [1, 2], [BOXES[0][1], BOXES[1][1]])
    short = core.inputs(img, K, [1], [BOXES[0][1]], n_iter=1)
    refine = core.inputs(img, K, [2], [BOXES[1][1]], init_poses=[(np.eye(3), np.array([0.0, 0.0, 700.0]))])
    outs, timing = core.run(full + short + refine)
    assert [o.R.shape[0] for o in outs] == [4, 4, 2, 4]
    np.testing.assert_allclose(outs[2].R, outs[0].R[:2], atol=1e-5)
    np.testing.assert_allclose(outs[3].t[0], [0.0, 0.0, 700.0], atol=1e-3)
    assert timing.total_s >= timing.backbone_s > 0


def test_one_precision_rule():
    """Training's --amp and serving's --precision resolve through the same function."""
    from crt6d.model.train.loop import _amp_dtype

    for choice in ("auto", "bf16", "fp16"):
        assert _amp_dtype(choice, torch.device("cpu")) == resolve_precision(choice, "cpu")
    assert _amp_dtype("off", torch.device("cpu")) is None


def test_compiled_backbone_pads_to_powers_of_two_and_keeps_the_poses(setup, monkeypatch):
    """``compile``: the backbone runs only at padded batch sizes (powers of two), the padding is cut off,
    and the poses equal the eager core's. The plumbing is checked with torch.compile's "eager" backend
    (dynamo tracing without code generation) so that the test needs no compiler."""
    from crt6d.model import inference

    assert [inference.compiled_batch_size(b) for b in (1, 2, 3, 4, 5, 9, 16, 17)] == [1, 2, 4, 4, 8, 16, 16, 32]
    seen: list[int] = []

    def eager_compile(fn, mode):
        compiled = torch.compile(fn, dynamic=False, backend="eager")

        def call(images):
            seen.append(images.shape[0])
            return compiled(images)

        return call

    monkeypatch.setattr(inference, "compile_backbone", eager_compile)
    ckpt, data, img = setup
    plain, _ = InferenceCore.from_checkpoint(ckpt, device="cpu", precision="fp32")
    comp, _ = InferenceCore.from_checkpoint(ckpt, device="cpu", precision="fp32", compile="default")
    assert plain.warm_batch_sizes(16) == [1, 16] and comp.warm_batch_sizes(12) == [1, 2, 4, 8, 16]
    crops = comp.inputs(img, K, [o for o, _ in BOXES], [b for _, b in BOXES])  # 3 crops -> padded to 4
    want, _ = plain.run(crops)
    got, _ = comp.run(crops)
    assert seen == [4]
    for a, b in zip(want, got):
        np.testing.assert_allclose(a.R, b.R, atol=1e-5)
        np.testing.assert_allclose(a.t, b.t, rtol=1e-5, atol=1e-3)
    with pytest.raises(ValueError, match="compile"):
        InferenceCore(plain.model, plain.objects, "cpu", "fp32", compile="fast")
