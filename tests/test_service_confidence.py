"""Confidence, iterations_run, stop_reason, min_confidence and ``until`` through both transports, on real
servers over loopback; and a checkpoint without a verification head still serves (no confidence)."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
httpx = pytest.importorskip("httpx")
grpc = pytest.importorskip("grpc")

from test_service import DETS, ServerThread, _config, body, to_proto  # noqa: E402

from crt6d.proto.crt6d.v1 import pose_pb2, pose_service_pb2_grpc  # noqa: E402
from crt6d.service.engine import load_engine  # noqa: E402


def proto(b: dict) -> pose_pb2.EstimateRequest:
    msg = to_proto(b)
    o = b.get("options", {})
    if "until" in o:
        msg.options.until = o["until"]
    for name in ("min_update_deg", "min_update_mm", "min_confidence"):
        if name in o:
            setattr(msg.options, name, o[name])
    return msg


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    from crt6d.model.checkpoint import load_checkpoint, make_random_checkpoint, with_verifier
    from crt6d.model.verifier import VerifierConfig, VerifierHead

    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("conf")
    plain = make_random_checkpoint(d / "plain.safetensors", preset="tiny", seed=1)
    loaded = load_checkpoint(plain)
    torch.manual_seed(0)
    head = VerifierHead(VerifierConfig(n_iterations=loaded.config.n_refiners, n_objects=len(loaded.objects),
                                       d_model=loaded.config.d_model, hidden=16))
    with torch.no_grad():  # a random head, spread so that the three detections get different confidences
        head.calib_a.fill_(20.0)
    return plain, with_verifier(plain, d / "head.safetensors", head)


@pytest.fixture(scope="module")
def servers(checkpoints):
    plain, head = checkpoints
    with ServerThread(_config(max_batch_size=4), load_engine(head, device="cpu")) as with_head, \
            ServerThread(_config(max_batch_size=4), load_engine(plain, device="cpu")) as without:
        yield with_head, without


@pytest.fixture(scope="module")
def clients(servers):
    out = []
    for s in servers:
        http = httpx.Client(base_url=s.url, timeout=60)
        ch = grpc.insecure_channel(s.target)
        out.append((http, pose_service_pb2_grpc.PoseEstimatorStub(ch), s))
    yield out
    for http, _, _ in out:
        http.close()


def test_confidence_on_both_transports(clients):
    http, stub, server = clients[0]
    n = server.service.engine.n_refiners
    js = http.post("/v1/estimate", json=body(options={"trace": True})).json()
    assert js["model"]["confidence"] is True and js["rejected"] == []
    for i, p in enumerate(js["poses"]):
        assert 0.0 <= p["confidence"] <= 1.0
        assert p["iterations_run"] == n and p["stop_reason"] == "max_iterations" and p["detection"] == i
        assert [s["iteration"] for s in p["trace"]] == list(range(n + 1))
        assert all(0.0 <= s["confidence"] <= 1.0 for s in p["trace"])
        assert p["trace"][-1]["confidence"] == p["confidence"]
    assert js["poses"][0]["score"] == pytest.approx(0.9)  # score stays the detector's
    g = stub.Estimate(proto(body(options={"trace": True})), timeout=60)
    assert g.model.confidence is True
    for p, pj in zip(g.poses, js["poses"]):
        assert p.HasField("confidence") and p.confidence == pytest.approx(pj["confidence"], abs=0.05)
        assert p.stop_reason == "max_iterations" and p.iterations_run == n
        assert all(s.HasField("confidence") for s in p.trace)
    assert stub.ListObjects(pose_pb2.ListObjectsRequest(), timeout=30).model.confidence is True
    assert http.get("/v1/objects").json()["model"]["confidence"] is True


def test_min_confidence_lists_rejected_poses(clients):
    http, stub, _ = clients[0]
    confs = [p["confidence"] for p in http.post("/v1/estimate", json=body()).json()["poses"]]
    cut = float(np.median(confs))
    for transport in ("rest", "grpc"):
        if transport == "rest":
            js = http.post("/v1/estimate", json=body(options={"min_confidence": cut})).json()
            kept = [(p["detection"], p["confidence"]) for p in js["poses"]]
            rej = [(r["detection"], r["confidence"], r["reason"], r["obj_id"], r["bbox"]) for r in js["rejected"]]
        else:
            g = stub.Estimate(proto(body(options={"min_confidence": cut})), timeout=60)
            kept = [(p.detection, p.confidence) for p in g.poses]
            rej = [(r.detection, r.confidence, r.reason, r.obj_id, list(r.bbox)) for r in g.rejected]
        assert sorted([d for d, _ in kept] + [r[0] for r in rej]) == [0, 1, 2]  # none dropped silently
        assert all(c >= cut - 1e-9 for _, c in kept) and rej
        for d, c, reason, obj_id, bbox in rej:
            assert c < cut and "below min_confidence" in reason
            assert obj_id == DETS[d]["obj_id"] and bbox == DETS[d]["bbox"]
    assert http.post("/v1/estimate", json=body(options={"min_confidence": 0.0})).json()["rejected"] == []


def test_a_checkpoint_without_the_head_serves(clients):
    http, stub, _ = clients[1]
    r = http.post("/v1/estimate", json=body(options={"trace": True}))
    assert r.status_code == 200, r.text
    js = r.json()
    assert js["model"]["confidence"] is False
    for p in js["poses"]:
        assert "confidence" not in p and p["stop_reason"] == "max_iterations"
        assert all("confidence" not in s for s in p["trace"])
    g = stub.Estimate(proto(body(options={"trace": True})), timeout=60)
    assert g.model.confidence is False and len(g.poses) == 3
    assert not any(p.HasField("confidence") for p in g.poses)
    r = http.post("/v1/estimate", json=body(options={"min_confidence": 0.5}))
    assert r.status_code == 400 and r.json()["error"]["field"] == "options.min_confidence"
    with pytest.raises(grpc.RpcError) as info:
        stub.Estimate(proto(body(options={"min_confidence": 0.5})), timeout=60)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert dict(info.value.trailing_metadata()).get("crt6d-field") == "options.min_confidence"


def test_until_converged_and_deadline_on_both_transports(clients):
    http, stub, server = clients[0]
    n = server.service.engine.n_refiners
    conv = {"until": "converged", "min_update_deg": 1e9, "min_update_mm": 1e9, "trace": True}
    js = http.post("/v1/estimate", json=body(options=conv)).json()
    g = stub.Estimate(proto(body(options=conv)), timeout=60)
    for p, q in zip(js["poses"], g.poses):
        assert p["iterations_run"] == 1 and p["stop_reason"] == "converged" and len(p["trace"]) == 2
        assert q.iterations_run == 1 and q.stop_reason == "converged" and len(q.trace) == 2
    still = http.post("/v1/estimate", json=body(options={"until": "converged", "min_update_deg": 0.0,
                                                          "min_update_mm": 0.0})).json()
    assert {p["iterations_run"] for p in still["poses"]} == {n}
    roomy = {"until": "deadline", "deadline_ms": 60000}
    js = http.post("/v1/estimate", json=body(options=roomy)).json()
    assert {(p["iterations_run"], p["stop_reason"]) for p in js["poses"]} == {(n, "max_iterations")}
    core = server.service.engine.core
    saved = core._first_step_s
    try:  # a refinement step that would not end before the deadline is not started: fewer steps, not a 504
        core._first_step_s = 1e4
        tight = {"until": "deadline", "deadline_ms": 20000}
        r = http.post("/v1/estimate", json=body(options=tight))
        assert r.status_code == 200, r.text
        assert {(p["iterations_run"], p["stop_reason"]) for p in r.json()["poses"]} == {(0, "deadline")}
        g = stub.Estimate(proto(body(options={"until": "deadline"})), timeout=20)  # the gRPC deadline counts
        assert {(p.iterations_run, p.stop_reason) for p in g.poses} == {(0, "deadline")}
        assert all(p.HasField("confidence") for p in g.poses)
    finally:
        core._first_step_s = saved


BAD = {
    "until": ({"until": "sometimes"}, "options.until"),
    "min_update_deg": ({"until": "converged", "min_update_deg": -1.0}, "options.min_update_deg"),
    "min_update_mm": ({"min_update_mm": float("inf")}, "options.min_update_mm"),
    "min_confidence": ({"min_confidence": 1.5}, "options.min_confidence"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_anytime_options(clients, case):
    http, stub, _ = clients[0]
    opts, field = BAD[case]
    r = http.post("/v1/estimate", content=json.dumps(body(options=opts)).replace("Infinity", "1e999"),
                  headers={"content-type": "application/json"})
    assert r.status_code == 400, r.text
    assert r.json()["error"]["field"] == field
    with pytest.raises(grpc.RpcError) as info:
        stub.Estimate(proto(body(options=opts)), timeout=60)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert dict(info.value.trailing_metadata()).get("crt6d-field") == field
