"""The client's one error table: every gRPC code and HTTP error status maps to a class, and the
service's own table (crt6d.service.errors) lands on the matching client class."""

from __future__ import annotations

import http

import grpc
import pytest

from crt6d.client import _exceptions as E
from crt6d.client._config import RetryPolicy, Timeout, TLSConfig


def test_every_grpc_code_is_mapped():
    names = {c.name for c in grpc.StatusCode if c is not grpc.StatusCode.OK}
    assert names == set(E.GRPC_CODE_NAMES)
    for name in names:
        cls = E.error_class_for_grpc(name)
        assert issubclass(cls, E.StatusError)
        assert name in {c for row in E.STATUS_TABLE for c in row.grpc}, name


def test_every_http_error_status_is_mapped():
    for status in list(http.HTTPStatus) + [499]:
        status = int(status)
        if status < 400:
            continue
        cls = E.error_class_for_http(status)
        assert issubclass(cls, E.StatusError)
        if status >= 500:
            assert cls in (E.InternalError, E.Unavailable, E.DeadlineExceeded, E.Unimplemented)


def test_table_has_no_duplicates():
    https = [s for row in E.STATUS_TABLE for s in row.http]
    codes = [c for row in E.STATUS_TABLE for c in row.grpc]
    assert len(https) == len(set(https))
    assert len(codes) == len(set(codes))


@pytest.mark.parametrize(
    "status,cls",
    [(400, E.InvalidArgument), (422, E.InvalidArgument), (404, E.NotFound), (413, E.PayloadTooLarge),
     (429, E.Overloaded), (504, E.DeadlineExceeded), (503, E.Unavailable), (500, E.InternalError),
     (418, E.RequestError), (599, E.InternalError)],
)  # fmt: skip
def test_design_table_http(status, cls):
    assert E.error_class_for_http(status) is cls


def test_resource_exhausted_is_disambiguated():
    assert E.error_class_for_grpc("RESOURCE_EXHAUSTED") is E.ResourceExhausted
    assert E.error_class_for_grpc("RESOURCE_EXHAUSTED", {"retry-after": "1"}) is E.Overloaded
    assert E.error_class_for_grpc("RESOURCE_EXHAUSTED", {"crt6d-reason": "queue_full"}) is E.Overloaded
    assert E.error_class_for_grpc("RESOURCE_EXHAUSTED", {"crt6d-reason": "image_too_large"}) is E.PayloadTooLarge
    e = E.error_for_grpc("RESOURCE_EXHAUSTED", "full", {"retry-after": "2", "crt6d-reason": "queue_full"})
    assert isinstance(e, E.Overloaded) and e.status == 429 and e.retry_after == 2.0 and e.reason == "queue_full"


def test_service_table_maps_onto_client_classes():
    errors = pytest.importorskip("crt6d.service.errors")
    for svc_cls, m in errors.ERROR_TABLE.items():
        by_http = E.error_class_for_http(m.http_status)
        by_grpc = E.error_class_for_grpc(m.code_name, {"crt6d-reason": m.reason})
        assert by_http is by_grpc, (svc_cls.__name__, by_http, by_grpc)
        # 415 / 422 share InvalidArgument (400), 405 shares Unimplemented (501)
        assert by_http.http_status == m.http_status or m.http_status in (400, 405, 415, 422, 500)


def test_error_bodies():
    e = E.error_for_http(
        400,
        {"error": {"code": "INVALID_ARGUMENT", "http_status": 400, "reason": "invalid_bbox",
                   "message": "detections[0].bbox: w must be > 0", "field": "detections[0].bbox"}},
    )  # fmt: skip
    assert isinstance(e, E.InvalidArgument)
    assert e.field == "detections[0].bbox" and e.reason == "invalid_bbox" and e.code == "INVALID_ARGUMENT"
    e = E.error_for_http(422, {"detail": [{"loc": ["body", "detections", 0, "bbox"], "msg": "bad"}]})
    assert isinstance(e, E.InvalidArgument) and e.field == "detections.0.bbox"
    e = E.error_for_http(429, {"error": {"message": "full", "retry_after_s": 0.5}}, {"Retry-After": "3"})
    assert isinstance(e, E.Overloaded) and e.retry_after == 3.0
    e = E.error_for_http(429, {"error": {"message": "full", "retry_after_s": 0.5}})
    assert e.retry_after == 0.5
    e = E.error_for_http(502, "<html>bad gateway</html>")
    assert isinstance(e, E.Unavailable) and "bad gateway" in e.message
    assert E.parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0
    assert E.parse_retry_after("junk") is None
    s = E.error_for_stream("INVALID_ARGUMENT", "bad", http_status=400, field="camera.K", reason="invalid_camera")
    assert isinstance(s, E.InvalidArgument) and s.field == "camera.K"


def test_read_timeout_is_both_transport_and_deadline():
    e = E.ReadTimeout("slow")
    assert isinstance(e, E.TransportError) and isinstance(e, E.DeadlineExceeded) and e.status == 504


def test_config_validation_and_backoff():
    with pytest.raises(ValueError):
        Timeout(connect=0)
    with pytest.raises(ValueError):
        RetryPolicy(max_attempts=0)
    with pytest.raises(ValueError):
        RetryPolicy(jitter=2)
    with pytest.raises(ValueError):
        TLSConfig(client_cert="a.pem")
    with pytest.raises(ValueError):
        TLSConfig(insecure=True, root_certs=b"x")
    p = RetryPolicy(initial_backoff=0.1, multiplier=2, max_backoff=0.5, jitter=0.0)
    assert [round(p.backoff(n), 6) for n in (1, 2, 3, 4)] == [0.1, 0.2, 0.4, 0.5]
    lo = RetryPolicy(jitter=0.5, rng=lambda: 0.0).backoff(1)
    hi = RetryPolicy(jitter=0.5, rng=lambda: 1.0).backoff(1)
    assert lo == pytest.approx(0.05) and hi == pytest.approx(0.15)
    e = E.Overloaded("full", retry_after=2.0)
    assert p.backoff(1, e) == 2.0
    assert RetryPolicy(max_retry_after=1.0).backoff(1, e) == 1.0
    assert p.should_retry(E.Unavailable("x"), 1) and not p.should_retry(E.Unavailable("x"), 4)
    assert not p.should_retry(E.InvalidArgument("x"), 1)
    assert p.should_retry(E.ConnectError("x"), 1)
