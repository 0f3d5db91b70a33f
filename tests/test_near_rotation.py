"""Initial rotations from other systems that are orthonormal only to a few digits (BOP's own LM-O ground
truth among them) are accepted within ``rotation_tolerance``, projected onto the nearest rotation, and the
pose says so (``warnings``) on both transports; beyond the tolerance they stay refused."""

from __future__ import annotations

import sys
from pathlib import Path as _Path

sys.path.insert(0, str(_Path(__file__).resolve().parent))

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
httpx = pytest.importorskip("httpx")
grpc = pytest.importorskip("grpc")

from conftest import SHARED_LMO  # noqa: E402
from test_service import DETS, ServerThread, _config, body, to_proto  # noqa: E402

from crt6d.client import Camera, Detection, EstimateRequest, GrpcClient, Options, RestClient, RigidPose  # noqa: E402
from crt6d.proto.crt6d.v1 import pose_service_pb2_grpc  # noqa: E402
from crt6d.service import errors as E  # noqa: E402
from crt6d.service.core import ORTHONORMAL_EPS, nearest_rotation, validate_pose  # noqa: E402
from crt6d.service.schemas import PoseInput  # noqa: E402

TOL = 1e-2  # the default rotation_tolerance
T0 = [-40.0, -20.0, 700.0]  # mm: in front of the camera, inside DETS[0]'s box


def _err(R) -> float:
    R = np.asarray(R, np.float64).reshape(3, 3)
    return float(np.abs(R.T @ R - np.eye(3)).max())


def _rotation(seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def _near_rotation(seed: int, noise: float = 3e-3) -> np.ndarray:
    R = _rotation(seed) + np.random.default_rng(seed + 1).uniform(-noise, noise, (3, 3))
    assert 1e-3 < _err(R) < TOL  # refused before, accepted now
    return R


# ------------------------------------------------------------------------------------------ pure function
def test_nearest_rotation_and_validate_pose():
    R = _near_rotation(0)
    P = nearest_rotation(R)
    assert _err(P) < 1e-12 and np.linalg.det(P) > 0
    # the nearest rotation: no other rotation is closer (Frobenius), e.g. the exact one the noise was added to
    assert np.linalg.norm(P - R) <= np.linalg.norm(_rotation(0) - R) + 1e-12
    v = validate_pose(PoseInput(R=R.ravel().tolist(), t=T0), "detections[0].initial_pose", TOL)
    np.testing.assert_allclose(v.R, P, atol=1e-12)
    assert v.warning.startswith("detections[0].initial_pose.R: not orthonormal") and f"{_err(R):.2g}" in v.warning
    exact = _rotation(1)
    v = validate_pose(PoseInput(R=exact.ravel().tolist(), t=T0), "p", TOL)
    assert v.warning is None and np.array_equal(v.R, exact) and _err(exact) <= ORTHONORMAL_EPS  # used as given
    with pytest.raises(E.InvalidPose, match=r"p\.R.*max \|R\^T R - I\| = 0\.5"):
        validate_pose(PoseInput(R=[1, 0, 0, 0, 1, 0, 0, 0.5, 1], t=T0), "p", TOL)
    with pytest.raises(E.InvalidPose, match=r"tolerance 0\.001"):  # a stricter server refuses it
        validate_pose(PoseInput(R=R.ravel().tolist(), t=T0), "p", 1e-3)


# ------------------------------------------------------------------------------------------- the server
@pytest.fixture(scope="module")
def server():
    from crt6d.model.checkpoint import make_random_checkpoint
    from crt6d.service.engine import load_engine
    import tempfile

    torch.set_num_threads(1)
    path = make_random_checkpoint(Path(tempfile.mkdtemp()) / "random-cpu.safetensors", preset="cpu")
    with ServerThread(_config(), load_engine(path, device="cpu")) as s:
        yield s


def _dets(rotations) -> list[dict]:
    return [dict(DETS[0], initial_pose={"R": np.asarray(R).ravel().tolist(), "t": T0}) for R in rotations]


def _check_iteration0(given, R0, warnings, i: int) -> None:
    """The returned iteration 0 is the nearest rotation of what was sent, and the pose says so."""
    R0 = np.asarray(R0, np.float64).reshape(3, 3)
    given = np.asarray(given, np.float64).reshape(3, 3)
    assert _err(R0) < 1e-6, _err(R0)
    assert np.abs(R0 - given).max() < TOL
    np.testing.assert_allclose(R0, nearest_rotation(given), atol=1e-5)  # float32 inside the model
    assert len(warnings) == 1 and warnings[0].startswith(f"detections[{i}].initial_pose.R: not orthonormal")


def _send_both(server, rotations) -> None:
    """Every rotation as an initial pose (8 per request) over REST and gRPC; iteration 0 checked on both."""
    options = {"iterations": 0, "trace": True}
    with httpx.Client(base_url=server.url, timeout=60) as http, grpc.insecure_channel(server.target) as ch:
        stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
        for k in range(0, len(rotations), 8):
            chunk = rotations[k:k + 8]
            b = body(dets=_dets(chunk), options=options)
            r = http.post("/v1/estimate", json=b)
            assert r.status_code == 200, r.text
            g = stub.Estimate(to_proto(b), timeout=60)
            for i, (R, p, q) in enumerate(zip(chunk, r.json()["poses"], g.poses)):
                _check_iteration0(R, p["trace"][0]["R"], p["warnings"], i)
                _check_iteration0(R, list(q.trace[0].r), list(q.warnings), i)


def test_hand_made_near_rotations_are_projected(server):
    _send_both(server, [_near_rotation(seed) for seed in range(10, 16)])


def test_exact_rotations_carry_no_warning(server):
    b = body(dets=_dets([_rotation(3)]), options={"iterations": 0, "trace": True})
    p = httpx.post(f"{server.url}/v1/estimate", json=b, timeout=60).json()["poses"][0]
    assert "warnings" not in p  # the response of an exact rotation is unchanged
    np.testing.assert_allclose(np.reshape(p["trace"][0]["R"], (3, 3)), _rotation(3), atol=1e-5)
    with grpc.insecure_channel(server.target) as ch:
        assert list(pose_service_pb2_grpc.PoseEstimatorStub(ch).Estimate(to_proto(b), timeout=60).poses[0].warnings) == []


def test_clients_expose_the_warning(server):
    R = _near_rotation(20)
    req = EstimateRequest(
        image=__import__("base64").b64decode(body()["image"]),
        camera=Camera.from_intrinsics(572.4, 573.6, 325.3, 242.0),
        detections=(Detection(obj_id=1, bbox=(140, 140, 120, 120), initial_pose=RigidPose(R, T0)),
                    Detection(obj_id=1, bbox=(140, 140, 120, 120), initial_pose=RigidPose(_rotation(4), T0))),
        options=Options(iterations=0, trace=True),
    )
    for client in (RestClient(server.url), GrpcClient(server.target)):
        with client:
            resp = client.estimate(req)
        _check_iteration0(R, resp.poses[0].trace[0].R, resp.poses[0].warnings, 0)
        assert resp.poses[1].warnings == ()


def test_beyond_the_tolerance_stays_refused(server):
    bad = np.array([[1, 0, 0], [0, 1, 0], [0, 0.5, 1]], np.float64)
    assert _err(bad) == 0.5
    b = body(dets=[DETS[0], *_dets([bad])])
    r = httpx.post(f"{server.url}/v1/estimate", json=b, timeout=60)
    assert r.status_code == 400, r.text
    err = r.json()["error"]
    assert err["field"] == "detections[1].initial_pose.R" and "max |R^T R - I| = 0.5" in err["message"]
    with grpc.insecure_channel(server.target) as ch:
        with pytest.raises(grpc.RpcError) as info:
            pose_service_pb2_grpc.PoseEstimatorStub(ch).Estimate(to_proto(b), timeout=60)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert dict(info.value.trailing_metadata())["crt6d-field"] == "detections[1].initial_pose.R"


# ------------------------------------------------------------------------------------- BOP's own matrices
def _bop_near_rotations() -> list[np.ndarray]:
    files = sorted(SHARED_LMO.glob("real-*/*/scene_gt.json"))
    if not files:
        pytest.skip(f"no LM-O scene_gt.json under {SHARED_LMO}")
    out = []
    for f in files:
        for gts in json.loads(f.read_text()).values():
            for g in gts:
                R = np.asarray(g["cam_R_m2c"], np.float64).reshape(3, 3)
                if _err(R) > 1e-3:
                    out.append(R)
    return out


def test_bop_ground_truth_rotations_are_accepted(server):
    rotations = _bop_near_rotations()
    assert rotations, "no LM-O ground-truth rotation misses 1e-3 (the data changed?)"
    assert max(_err(R) for R in rotations) < TOL
    _send_both(server, rotations)
