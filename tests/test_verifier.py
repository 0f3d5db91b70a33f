"""The verification head: its features, the checkpoint format (a head is added without touching the pose
tensors; a checkpoint without one loads with no confidence), confidences through the inference core, and
``crt6d train-verifier`` end to end on a tiny render set."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from safetensors import safe_open  # noqa: E402

from crt6d.model.checkpoint import load_checkpoint, make_random_checkpoint, read_metadata, with_verifier  # noqa: E402
from crt6d.model.inference import InferenceCore  # noqa: E402
from crt6d.model.verifier import DEFAULT_GROUPS, FEATURE_GROUPS, VerifierConfig, VerifierHead, features  # noqa: E402


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    torch.set_num_threads(1)
    return make_random_checkpoint(tmp_path_factory.mktemp("ver") / "tiny.safetensors", preset="tiny", seed=4)


def random_head(loaded, groups=FEATURE_GROUPS, hidden=8, seed=0) -> VerifierHead:
    torch.manual_seed(seed)
    cfg = loaded.config
    head = VerifierHead(VerifierConfig(n_iterations=cfg.n_refiners, n_objects=len(loaded.objects),
                                       d_model=cfg.d_model, groups=list(groups), hidden=hidden))
    with torch.no_grad():
        head.calib_a.copy_(torch.linspace(0.5, 2.0, cfg.n_refiners + 1))
        head.calib_b.copy_(torch.linspace(-1.0, 1.0, cfg.n_refiners + 1))
    return head.eval()


@pytest.fixture(scope="module")
def with_head(plain, tmp_path_factory):
    head = random_head(load_checkpoint(plain))
    return with_verifier(plain, tmp_path_factory.mktemp("ver") / "head.safetensors", head, {"verifier": {"x": 1}})


def test_features_shapes_and_values():
    B, T, K = 3, 4, 8
    cfg = VerifierConfig(n_iterations=T - 1, n_objects=5, d_model=16,
                         groups=["box", "update", "scale", "iteration", "object", "pooled"])
    R = torch.eye(3).expand(B, T, 3, 3).clone()
    t = torch.tensor([0.0, 0.0, 500.0]).expand(B, T, 3).clone()
    t[:, 2, 2] = 550.0  # step 2 moves 50 mm in depth
    kp = torch.stack(torch.meshgrid(torch.linspace(100, 200, 4), torch.linspace(50, 150, 2), indexing="ij"), -1)
    kp = kp.reshape(1, 1, K, 2).expand(B, T, K, 2)
    det = torch.tensor([[100.0, 50.0, 100.0, 100.0]] * B)
    x = features(cfg, R, t, kp, torch.tensor([0, 2, 4]), det, torch.full((B,), 100.0), torch.zeros(B, T, 16))
    assert x.shape == (B, T, cfg.n_features())
    assert torch.allclose(x[:, :, 0], torch.ones(B, T))  # the keypoints' box is the detection box: IoU 1
    upd = x[:, :, 8:16]
    assert torch.allclose(upd[:, 2, 1], torch.full((B,), 0.5))  # |dt| / diameter of the step to pose 2
    assert torch.allclose(upd[:, 3, 4], torch.full((B,), 0.5))  # ... is the previous step's at pose 3
    assert torch.all(upd[:, 0] == 0)  # pose 0 had no update
    with pytest.raises(ValueError, match="pooled"):
        features(cfg, R, t, kp, torch.tensor([0, 2, 4]), det, torch.full((B,), 100.0), None)
    with pytest.raises(ValueError, match="unknown feature group"):
        VerifierConfig(n_iterations=1, n_objects=1, d_model=4, groups=["nope"]).n_features()


def test_edge_features_find_the_outline():
    """A bright disc in a dark crop: the outline of a sphere posed on it lies on the disc's edge; the same
    sphere shifted by half its radius, or twice as large, does not."""
    import cv2

    s, f = 64, 500.0
    img = np.zeros((s, s, 3), np.uint8)
    cv2.circle(img, (32, 32), 16, (255, 255, 255), -1, lineType=cv2.LINE_AA)
    images = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
    K = torch.tensor([[f, 0.0, 32.0], [0.0, f, 32.0], [0.0, 0.0, 1.0]])[None]
    box = torch.tensor([[32.0, 32.0, 64.0]])  # the crop is the image
    dirs = torch.nn.functional.normalize(torch.randn(400, 3, generator=torch.Generator().manual_seed(0)), dim=1)
    points = (dirs * 16.0)[None]  # a sphere of radius 16 mm: at 500 mm it projects to radius 16 px
    t = torch.tensor([[[0.0, 0.0, 500.0], [8.0, 0.0, 500.0], [0.0, 0.0, 250.0]]])  # right, shifted, too close
    R = torch.eye(3).expand(1, 3, 3, 3)
    cfg = VerifierConfig(n_iterations=2, n_objects=1, d_model=4, groups=["edges"], n_edge_points=400)
    kp = torch.zeros(1, 3, 4, 2)
    x = features(cfg, R, t, kp, torch.tensor([0]), torch.tensor([[16.0, 16.0, 32.0, 32.0]]), torch.tensor([32.0]),
                 None, images=images, box=box, K=K, points=points)[0]
    assert x.shape == (3, 5)
    right, shifted, close = x
    assert right[0] > 2 * shifted[0] and right[0] > 2 * close[0]  # gradient on the outline over the crop's mean
    assert right[1] > 0.9 and right[2] > 2.0  # aligned with the normal, sharper than the rings beside it
    assert right[3] > shifted[3] and right[4] == 1.0 and close[4] < 1.0  # contrast; the outline inside the crop
    with pytest.raises(ValueError, match="edges"):
        features(cfg, R, t, kp, torch.tensor([0]), torch.tensor([[16.0, 16.0, 32.0, 32.0]]), torch.tensor([32.0]), None)


def test_head_outputs_probabilities_and_calibration_keeps_ranking(plain):
    head = random_head(load_checkpoint(plain), hidden=0)
    x = torch.randn(7, head.config.n_iterations + 1, head.config.n_features())
    p = head(x)
    assert p.shape == x.shape[:2] and bool(((p > 0) & (p < 1)).all())
    z = head.logits(x)
    for it in range(p.shape[1]):  # a > 0: same order as the raw logits
        assert torch.equal(torch.argsort(p[:, it]), torch.argsort(z[:, it]))


def test_with_verifier_keeps_every_pose_tensor(plain, with_head):
    with safe_open(str(plain), "pt") as a, safe_open(str(with_head), "pt") as b:
        ka, kb = set(a.keys()), set(b.keys())
        assert ka <= kb and all(k.startswith("verifier.") for k in kb - ka)
        for k in ka:
            x, y = a.get_tensor(k), b.get_tensor(k)
            assert x.dtype == y.dtype and torch.equal(x, y)
    meta_a, meta_b = read_metadata(plain), read_metadata(with_head)
    assert "verifier" not in meta_a and json.loads(meta_b["verifier"])["hidden"] == 8
    assert json.loads(meta_b["extra"])["verifier"] == {"x": 1}
    assert load_checkpoint(plain).verifier is None
    assert isinstance(load_checkpoint(with_head).verifier, VerifierHead)
    again = with_verifier(with_head, with_head.with_name("none.safetensors"), None)  # and off again
    assert load_checkpoint(again).verifier is None


def test_a_head_for_another_network_is_refused(plain, tmp_path):
    loaded = load_checkpoint(plain)
    head = VerifierHead(VerifierConfig(n_iterations=loaded.config.n_refiners + 1, n_objects=len(loaded.objects),
                                       d_model=loaded.config.d_model))
    bad = with_verifier(plain, tmp_path / "bad.safetensors", head)
    with pytest.raises(ValueError, match="verification head was made for"):
        load_checkpoint(bad)


def test_confidences_through_the_core(plain, with_head):
    core0, _ = InferenceCore.from_checkpoint(plain, device="cpu", precision="fp32")
    core1, _ = InferenceCore.from_checkpoint(with_head, device="cpu", precision="fp32")
    assert not core0.has_confidence and core1.has_confidence
    crops = core1.dummy_inputs(4)
    a, _ = core0.run(crops)
    b, _ = core1.run(crops)
    for x, y in zip(a, b):
        assert np.array_equal(x.R, y.R) and np.array_equal(x.t, y.t)  # the head does not change the poses
        assert x.confidence is None
        assert y.confidence.shape == (len(y.R),) and np.all((y.confidence > 0) & (y.confidence < 1))
    for c in crops:
        c.until, c.min_update_deg, c.min_update_mm = "converged", 1e9, 1e9
    early, _ = core1.run(crops)
    for full, e in zip(b, early):  # a crop that stopped at step 1 has the confidences of its own poses
        assert e.iterations_run == 1 and np.allclose(e.confidence, full.confidence[:2], atol=1e-5)


def test_train_verifier_end_to_end(plain, tmp_path):
    from crt6d.model.data.synth import main as synth_main
    from crt6d.model.train_verifier import main as tv_main

    sets = []
    for seed in (11, 12):
        out = tmp_path / f"r{seed}"
        assert synth_main(["--models", "procedural", "--out", str(out), "--scenes", "1", "--images-per-scene", "2",
                           "--seed", str(seed), "--width", "160", "--height", "120", "--workers", "1",
                           "--no-progress"]) == 0
        sets.append(out)
    out = tmp_path / "trained.safetensors"
    report = tmp_path / "report.json"
    argv = ["--checkpoint", str(plain), "--data", str(sets[0]), "--calib-data", str(sets[1]), "--out", str(out),
            "--epochs", "20", "--hidden", "8", "--precision", "fp32", "--cache", str(tmp_path / "cache"),
            "--report", str(report), "--no-progress", "--threads", "1"]
    assert tv_main(argv) == 0
    rep = json.loads(report.read_text())
    assert rep["fit"]["crops"] > 0 and rep["calibration"]["crops"] > 0
    assert len(rep["calibration"]["platt"]) == load_checkpoint(plain).config.n_refiners + 1
    loaded = load_checkpoint(out)
    assert loaded.verifier is not None and loaded.verifier.config.groups == list(DEFAULT_GROUPS)
    with safe_open(str(plain), "pt") as a, safe_open(str(out), "pt") as b:
        assert all(torch.equal(a.get_tensor(k), b.get_tensor(k)) for k in a.keys())
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2  # the second run reads them
    assert tv_main([*argv[:-3], "--groups", "box", "update", "--no-progress"]) == 0
    assert load_checkpoint(out).verifier.config.groups == ["box", "update"]
    assert tv_main(["--checkpoint", str(plain), "--data", str(sets[0]), "--calib-data", str(sets[0]),
                    "--out", str(out)]) == 1  # calibrating on the fitting images is refused


def test_the_bundled_model_has_a_verification_head():
    from crt6d.model.checkpoint import default_checkpoint_path

    loaded = load_checkpoint(default_checkpoint_path())
    assert loaded.verifier is not None
    cfg = loaded.verifier.config
    assert (cfg.n_iterations, cfg.n_objects, cfg.d_model) == (loaded.config.n_refiners, len(loaded.objects),
                                                              loaded.config.d_model)
    assert json.loads(read_metadata(default_checkpoint_path())["extra"])["verifier"]["fit_data"]
