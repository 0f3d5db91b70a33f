"""REST transport (httpx): :class:`RestClient` (sync) and :class:`AsyncRestClient` (asyncio).

Both share the converters below (typed objects <-> the JSON of docs/architecture.md#rest) and the retry loop of
:mod:`crt6d.client._retry`; only the I/O differs. Pass ``transport=httpx.MockTransport(handler)`` (or
any httpx transport) to run the client without a server.
"""

from __future__ import annotations

import base64
import time
from typing import Any, Mapping

import httpx
import numpy as np

from ._config import RetryPolicy, Timeout, TLSConfig
from ._exceptions import ConnectError, CRT6DError, ProtocolError, ReadTimeout, error_for_http
from ._retry import acall_with_retry, call_with_retry
from .types import (
    EstimateRequest,
    EstimateResponse,
    ModelInfo,
    ObjectInfo,
    ObjectList,
    PoseResult,
    RejectedPose,
    Timing,
    TraceStep,
)

__all__ = ["RestClient", "AsyncRestClient", "request_to_json", "response_from_json", "objects_from_json"]

USER_AGENT = "crt6d-client"


# ------------------------------------------------------------------------------------------ converters
def encode_png(image_rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image_rgb[..., ::-1]))
    if not ok:  # pragma: no cover - cv2 only fails on invalid arrays, which types.py rejects
        raise ValueError("could not PNG-encode the image")
    return buf.tobytes()


def request_to_json(req: EstimateRequest, deadline_ms: int | None = None) -> dict[str, Any]:
    """The JSON body of ``POST /v1/estimate``. ``deadline_ms`` fills ``options.deadline_ms`` when the
    request sets none (the client's remaining budget)."""
    image = req.image if isinstance(req.image, bytes) else encode_png(req.image)
    dets = []
    for d in req.detections:
        item: dict[str, Any] = {"obj_id": d.obj_id, "bbox": list(d.bbox)}
        if d.score is not None:
            item["score"] = d.score
        if d.initial_pose is not None:
            item["initial_pose"] = {"R": d.initial_pose.R.ravel().tolist(), "t": d.initial_pose.t.tolist()}
        dets.append(item)
    o = req.options
    options: dict[str, Any] = {"trace": o.trace, "trace_keypoints": o.trace_keypoints}
    if o.iterations is not None:
        options["iterations"] = o.iterations
    dl = o.deadline_ms if o.deadline_ms is not None else deadline_ms
    if dl is not None:
        options["deadline_ms"] = int(dl)
    for name in ("until", "min_update_deg", "min_update_mm", "min_confidence"):
        if getattr(o, name) is not None:
            options[name] = getattr(o, name)
    if o.track:  # REST has no stream: the server refuses it with 400 naming options.track
        options["track"] = True
    body: dict[str, Any] = {
        "image": base64.b64encode(image).decode("ascii"),
        "camera": {"K": req.camera.K.ravel().tolist()},
        "detections": dets,
        "options": options,
    }
    if req.request_id:
        body["request_id"] = req.request_id
    if req.frame_id:
        body["frame_id"] = req.frame_id
    return body


def _model_from_json(m: Mapping[str, Any] | None) -> ModelInfo:
    m = m or {}
    known = ModelInfo.__dataclass_fields__
    return ModelInfo(**{k: v for k, v in m.items() if k in known})


def _trace_from_json(s: Mapping[str, Any]) -> TraceStep:
    c = s.get("confidence")
    return TraceStep(iteration=int(s["iteration"]), R=s["R"], t=s["t"], keypoints=s.get("keypoints"),
                     confidence=None if c is None else float(c))


def response_from_json(body: Mapping[str, Any], latency_ms: float = 0.0) -> EstimateResponse:
    try:
        poses = tuple(
            PoseResult(
                obj_id=int(p["obj_id"]),
                bbox=p["bbox"],
                R=p["R"],
                t=p["t"],
                score=float(p["score"]),
                iterations_run=int(p["iterations_run"]),
                trace=tuple(_trace_from_json(s) for s in (p.get("trace") or ())),
                warnings=tuple(p.get("warnings") or ()),
                confidence=None if p.get("confidence") is None else float(p["confidence"]),
                stop_reason=str(p.get("stop_reason") or "max_iterations"),
                detection=int(p.get("detection") or 0),
            )
            for p in body["poses"]
        )
        rejected = tuple(
            RejectedPose(detection=int(r["detection"]), obj_id=int(r["obj_id"]), bbox=tuple(r["bbox"]),
                         confidence=float(r["confidence"]), reason=str(r["reason"]))
            for r in body.get("rejected") or ()
        )
        tm = body.get("timing") or {}
        timing = Timing(**{k: float(v) for k, v in tm.items() if k in Timing.__dataclass_fields__})
        return EstimateResponse(
            poses=poses,
            timing=timing,
            model=_model_from_json(body.get("model")),
            request_id=str(body.get("request_id") or ""),
            frame_id=int(body.get("frame_id") or 0),
            rejected=rejected,
            latency_ms=latency_ms,
        )
    except (KeyError, TypeError, ValueError) as e:
        raise ProtocolError(f"malformed estimate response: {e!r}") from e


def objects_from_json(body: Mapping[str, Any]) -> ObjectList:
    try:
        items = body["objects"] if isinstance(body, Mapping) else body
        objects = tuple(
            ObjectInfo(
                obj_id=int(o["obj_id"]),
                name=str(o.get("name", "")),
                diameter=float(o["diameter"]),
                bbox_min=o["bbox_min"],
                bbox_size=o["bbox_size"],
                n_keypoints=int(o.get("n_keypoints", 0)),
                n_symmetries=int(o.get("n_symmetries", 1)),
            )
            for o in items
        )
        return ObjectList(objects=objects, model=_model_from_json(body.get("model")))
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ProtocolError(f"malformed object list: {e!r}") from e


def estimate_send_kwargs(req: EstimateRequest, deadline_ms: int | None, multipart: bool) -> dict[str, Any]:
    """httpx keyword arguments for ``POST /v1/estimate``: a JSON body with the image in base64, or
    (``multipart``) the raw image file part ``image`` plus a JSON part ``request`` (a third less data)."""
    body = request_to_json(req, deadline_ms)
    if not multipart:
        return {"json": body}
    import json

    image = base64.b64decode(body.pop("image"))
    return {
        "files": {
            "image": ("image", image, "application/octet-stream"),
            "request": ("request.json", json.dumps(body).encode(), "application/json"),
        }
    }


# ----------------------------------------------------------------------------------------- I/O helpers
def _attempt_timeout(timeout: Timeout, remaining: float | None) -> httpx.Timeout:
    connect = timeout.connect if remaining is None else min(timeout.connect, remaining)
    return httpx.Timeout(remaining, connect=connect)


def _raise_for(response: httpx.Response) -> None:
    if response.status_code < 400:
        return
    try:
        body: Any = response.json()
    except ValueError:
        body = response.text
    raise error_for_http(response.status_code, body, response.headers)


def _json(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError as e:
        raise ProtocolError(f"response is not JSON: {response.text[:200]!r}") from e


def _convert_httpx_error(e: httpx.HTTPError) -> CRT6DError:
    if isinstance(e, httpx.ConnectTimeout):
        return ConnectError(f"connect timeout: {e}")
    if isinstance(e, httpx.TimeoutException):
        return ReadTimeout(f"client deadline exceeded: {e}")
    if isinstance(e, (httpx.NetworkError, httpx.RemoteProtocolError)):
        return ConnectError(f"{type(e).__name__}: {e}")
    return ProtocolError(f"{type(e).__name__}: {e}")


def _budget(call_timeout: float | None | object, default: Timeout) -> float | None:
    return default.request if call_timeout is _DEFAULT else call_timeout  # type: ignore[return-value]


_DEFAULT = object()


def _deadline_ms(remaining: float | None) -> int | None:
    return None if remaining is None else max(1, int(remaining * 1000))


class _RestBase:
    def __init__(
        self,
        base_url: str,
        timeout: Timeout | float | None,
        retry: RetryPolicy,
        tls: TLSConfig | None,
        headers: Mapping[str, str] | None,
        multipart: bool = False,
        token: str | None = None,
    ) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"REST base_url must start with http:// or https://, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.timeout = Timeout.coerce(timeout)
        self.retry = retry
        self.tls = tls
        self.multipart = multipart
        self._headers = {"user-agent": USER_AGENT, **(headers or {})}
        if token:
            self._headers["authorization"] = f"Bearer {token}"

    def _client_kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = {"base_url": self.base_url, "headers": self._headers}
        if self.tls is not None:
            kw["verify"] = self.tls.httpx_verify()
        return kw


class RestClient(_RestBase):
    """Synchronous REST client::

    ``multipart=True`` uploads the image as a raw file part instead of base64 JSON; ``token`` is sent
    as ``Authorization: Bearer <token>`` (servers started with ``--auth-token-file``).

        with RestClient("http://localhost:8080") as c:
            resp = c.estimate(EstimateRequest(image=load_image("img.png"), camera=cam, detections=dets))
            resp.poses[0].R  # (3, 3)
    """

    def __init__(
        self,
        base_url: str = "http://localhost:8080",
        *,
        timeout: Timeout | float | None = Timeout(),
        retry: RetryPolicy = RetryPolicy(),
        tls: TLSConfig | None = None,
        headers: Mapping[str, str] | None = None,
        transport: httpx.BaseTransport | None = None,
        multipart: bool = False,
        token: str | None = None,
        sleep=time.sleep,
    ) -> None:
        super().__init__(base_url, timeout, retry, tls, headers, multipart, token)
        self._sleep = sleep
        self._http = httpx.Client(transport=transport, **self._client_kwargs())

    # -- plumbing
    def _send(self, method: str, path: str, remaining: float | None, **kw: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, timeout=_attempt_timeout(self.timeout, remaining), **kw)
        except httpx.HTTPError as e:
            raise _convert_httpx_error(e) from e
        _raise_for(response)
        return response

    def _call(self, fn, timeout):
        return call_with_retry(fn, self.retry, _budget(timeout, self.timeout), sleep=self._sleep)

    # -- API
    def estimate(self, request: EstimateRequest, *, timeout: float | None | object = _DEFAULT) -> EstimateResponse:
        """``POST /v1/estimate``; ``timeout`` (s) bounds the whole call, retries included."""

        def attempt(remaining: float | None) -> EstimateResponse:
            kw = estimate_send_kwargs(request, _deadline_ms(remaining), self.multipart)
            t0 = time.perf_counter()
            response = self._send("POST", "/v1/estimate", remaining, **kw)
            return response_from_json(_json(response), (time.perf_counter() - t0) * 1000.0)

        return self._call(attempt, timeout)

    def list_objects(self, *, timeout: float | None | object = _DEFAULT) -> ObjectList:
        """``GET /v1/objects``: the objects the served model knows (ids, names, diameters, boxes)."""
        return self._call(lambda rem: objects_from_json(_json(self._send("GET", "/v1/objects", rem))), timeout)

    def ready(self, *, timeout: float = 2.0) -> bool:
        """``GET /readyz`` answered 200 (no retries)."""
        try:
            return self._send("GET", "/readyz", timeout).status_code == 200
        except CRT6DError:
            return False

    def live(self, *, timeout: float = 2.0) -> bool:
        """``GET /healthz`` answered 200 (no retries)."""
        try:
            return self._send("GET", "/healthz", timeout).status_code == 200
        except CRT6DError:
            return False

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "RestClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncRestClient(_RestBase):
    """asyncio REST client; the same methods as :class:`RestClient`, awaitable."""

    def __init__(
        self,
        base_url: str = "http://localhost:8080",
        *,
        timeout: Timeout | float | None = Timeout(),
        retry: RetryPolicy = RetryPolicy(),
        tls: TLSConfig | None = None,
        headers: Mapping[str, str] | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        multipart: bool = False,
        token: str | None = None,
        sleep=None,
    ) -> None:
        super().__init__(base_url, timeout, retry, tls, headers, multipart, token)
        self._sleep = sleep
        self._http = httpx.AsyncClient(transport=transport, **self._client_kwargs())

    async def _send(self, method: str, path: str, remaining: float | None, **kw: Any) -> httpx.Response:
        try:
            response = await self._http.request(
                method, path, timeout=_attempt_timeout(self.timeout, remaining), **kw
            )
        except httpx.HTTPError as e:
            raise _convert_httpx_error(e) from e
        _raise_for(response)
        return response

    async def _call(self, fn, timeout):
        kw = {"sleep": self._sleep} if self._sleep is not None else {}
        return await acall_with_retry(fn, self.retry, _budget(timeout, self.timeout), **kw)

    async def estimate(
        self, request: EstimateRequest, *, timeout: float | None | object = _DEFAULT
    ) -> EstimateResponse:
        async def attempt(remaining: float | None) -> EstimateResponse:
            kw = estimate_send_kwargs(request, _deadline_ms(remaining), self.multipart)
            t0 = time.perf_counter()
            response = await self._send("POST", "/v1/estimate", remaining, **kw)
            return response_from_json(_json(response), (time.perf_counter() - t0) * 1000.0)

        return await self._call(attempt, timeout)

    async def list_objects(self, *, timeout: float | None | object = _DEFAULT) -> ObjectList:
        async def attempt(remaining: float | None) -> ObjectList:
            return objects_from_json(_json(await self._send("GET", "/v1/objects", remaining)))

        return await self._call(attempt, timeout)

    async def ready(self, *, timeout: float = 2.0) -> bool:
        try:
            return (await self._send("GET", "/readyz", timeout)).status_code == 200
        except CRT6DError:
            return False

    async def live(self, *, timeout: float = 2.0) -> bool:
        try:
            return (await self._send("GET", "/healthz", timeout)).status_code == 200
        except CRT6DError:
            return False

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> "AsyncRestClient":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
