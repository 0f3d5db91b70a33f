"""The OpenAPI document states the limits the server enforces, at their boundaries too: bodies on either side
of each bound are valid under the served schema exactly when the server accepts them. Also the documented
statuses and media types, ``Allow`` on 405 and the multipart parts."""

from __future__ import annotations

import base64
import json

import pytest

torch = pytest.importorskip("torch")
httpx = pytest.importorskip("httpx")
jsonschema_rs = pytest.importorskip("jsonschema_rs")

from test_service import CAM, PNG, ServerThread, _config  # noqa: E402

from crt6d.service.core import K_BOUNDS  # noqa: E402
from crt6d.service.engine import load_engine  # noqa: E402

IMAGE = base64.b64encode(PNG).decode()
ROT = [1.0, 0, 0, 0, 1, 0, 0, 0, 1]
K = [572.4, 0, 325.3, 0, 573.6, 242.0, 0, 0, 1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from crt6d.model.checkpoint import make_random_checkpoint

    torch.set_num_threads(1)
    ck = make_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random-cpu.safetensors", preset="cpu")
    with ServerThread(_config(), load_engine(ck, device="cpu")) as s:
        yield s


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def spec(http) -> dict:
    return http.get("/openapi.json").json()


def _validator(spec: dict, name: str):
    return jsonschema_rs.validator_for({"$ref": f"#/components/schemas/{name}", "components": spec["components"]})


def test_request_limits_are_documented(spec, server):
    comps = spec["components"]["schemas"]
    camera = comps["CameraModel"]
    assert [b["title"] for b in camera["oneOf"]] == ["K", "fx, fy, cx, cy"]
    assert set(camera["oneOf"][1]["required"]) == {"fx", "fy", "cx", "cy"}
    k_items = camera["oneOf"][0]["properties"]["K"]["prefixItems"]
    assert [(i["minimum"], i["maximum"]) for i in k_items] == [tuple(b) for b in K_BOUNDS]
    det = comps["DetectionModel"]["properties"]
    assert det["obj_id"]["enum"] == [int(o) for o in server.service.engine.objects.obj_ids]
    assert [(i["minimum"], i["maximum"]) for i in det["bbox"]["prefixItems"][2:]] == [(1.0, 1e6)] * 2
    t = comps["PoseModel"]["properties"]["t"]["prefixItems"]
    assert (t[2]["minimum"], t[2]["maximum"]) == (1.0, 1e6) and t[0]["minimum"] == -1e6
    body = comps["EstimateBody"]["properties"]
    assert body["detections"]["maxItems"] == 8  # _config(max_detections=8)
    assert body["image"]["minLength"] >= 1 and body["image"]["maxLength"] == 4 * -(-300_000 // 3)
    assert comps["OptionsModel"]["properties"]["iterations"]["maximum"] == server.service.max_iterations


def test_statuses_and_media_types_are_documented(spec):
    paths = spec["paths"]
    estimate = paths["/v1/estimate"]["post"]["responses"]
    assert {"200", "400", "404", "413", "415", "422", "429", "500", "503", "504"} <= set(estimate)
    assert estimate["429"]["headers"]["Retry-After"]["required"] is True
    assert "401" not in estimate and "securitySchemes" not in spec["components"]  # no token file configured
    metrics = paths["/metrics"]["get"]["responses"]["200"]["content"]
    assert [m.split(";")[0] for m in metrics] == ["text/plain"] and "version=" in next(iter(metrics))
    assert set(paths["/readyz"]["get"]["responses"]) >= {"200", "503"}
    multipart = paths["/v1/estimate"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert multipart["additionalProperties"] is False


def _body(**kw) -> dict:
    det = {"obj_id": 1, "bbox": [10, 10, 40, 40]}
    det.update(kw.pop("det", {}))
    return {"image": IMAGE, "camera": kw.pop("camera", dict(CAM)), "detections": [det], **kw}


# name: body; each is sent and validated against the served schema
BOUNDARY_BODIES = {
    "K_last_row_low": _body(camera={"K": K[:8] + [1 - 1e-6]}),
    "K_last_row_below": _body(camera={"K": K[:8] + [1 - 1.1e-6]}),
    "K_below_fx": _body(camera={"K": K[:3] + [1e-9] + K[4:]}),
    "K_below_fx_over": _body(camera={"K": K[:3] + [1.1e-9] + K[4:]}),
    "K_and_fx": _body(camera={"K": K, "fx": -5.0}),  # K wins, fx is not used
    "K_empty_fx": _body(camera={"K": [], **CAM}),
    "fx_1": _body(camera=dict(CAM, fx=1.0)),
    "fx_0.999": _body(camera=dict(CAM, fx=0.999)),
    "fx_string": _body(camera=dict(CAM, fx="572.4")),
    "no_fy": _body(camera={"fx": 500.0, "cx": 1.0, "cy": 1.0}),
    "bbox_w_1": _body(det={"bbox": [10, 10, 1, 40]}),
    "bbox_w_0.999": _body(det={"bbox": [10, 10, 0.999, 40]}),
    "bbox_5_numbers": _body(det={"bbox": [10, 10, 40, 40, 1]}),
    "tz_1": _body(det={"initial_pose": {"R": ROT, "t": [0, 0, 1.0]}}),
    "tz_0.999": _body(det={"initial_pose": {"R": ROT, "t": [0, 0, 0.999]}}),
    "tx_1km": _body(det={"initial_pose": {"R": ROT, "t": [1e6, 0, 500]}}),
    "tx_over_1km": _body(det={"initial_pose": {"R": ROT, "t": [1.000001e6, 0, 500]}}),
    "obj_id_1.0": _body(det={"obj_id": 1.0}),
    "obj_id_string": _body(det={"obj_id": "1"}),
    "trace_1": _body(options={"trace": 1}),
    "frame_id_max": _body(frame_id=2**64 - 1),
    "frame_id_over": _body(frame_id=2**64),
    "request_id_256": _body(request_id="r" * 256),
    "request_id_257": _body(request_id="r" * 257),
    "deadline_0": _body(options={"deadline_ms": 0}),
    "empty_image": _body(image=""),
    "extra_field": _body(extra=1),
}


@pytest.mark.parametrize("name", sorted(BOUNDARY_BODIES))
def test_schema_and_server_agree_at_the_boundaries(http, spec, name):
    b = BOUNDARY_BODIES[name]
    valid = _validator(spec, "EstimateBody").is_valid(b)
    r = http.post("/v1/estimate", content=json.dumps(b), headers={"content-type": "application/json"})
    assert (r.status_code == 200) == valid, (valid, r.status_code, r.text[:300])
    if not valid:
        err = r.json()["error"]
        assert r.status_code == 400 and err["field"], err


def test_405_lists_the_allowed_methods(http):
    for method, path, allow in (("TRACE", "/healthz", "GET"), ("DELETE", "/v1/estimate", "POST"),
                                ("OPTIONS", "/metrics", "GET"), ("GET", "/v1/estimate", "POST")):  # fmt: skip
        r = http.request(method, path)
        assert r.status_code == 405 and r.headers["allow"] == allow, (method, path, r.headers)
        assert r.json()["error"]["reason"] == "method_not_allowed"


def test_multipart_has_exactly_image_and_request(http):
    meta = json.dumps({"camera": CAM, "detections": [{"obj_id": 1, "bbox": [10, 10, 40, 40]}]})
    ok = http.post("/v1/estimate", files={"image": ("x.png", PNG, "image/png")}, data={"request": meta})
    assert ok.status_code == 200, ok.text
    extra = http.post("/v1/estimate", files={"image": ("x.png", PNG, "image/png")}, data={"request": meta, "x": "1"})
    assert extra.status_code == 400 and "'x'" in extra.json()["error"]["message"]
    image = ("x.png", PNG, "image/png")
    twice = http.post("/v1/estimate", files=[("image", image), ("image", image)], data={"request": meta})
    assert twice.status_code == 400 and twice.json()["error"]["field"] == "image"
