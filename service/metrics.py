"""Prometheus metrics of the pose service, on a per-service :class:`CollectorRegistry` (no global state).

Names follow the Prometheus conventions: ``crt6d_`` prefix, base units (``_seconds``), counters end in
``_total``, labels are low-cardinality (transport, code, stage, reason).

=====================================  =========  ========================================================
name                                   type       labels / meaning
=====================================  =========  ========================================================
crt6d_requests_total                   counter    transport (rest|grpc|grpc_stream), code (gRPC code name)
crt6d_request_duration_seconds         histogram  transport, code; arrival to response
crt6d_stage_duration_seconds           histogram  stage: decode (image decode + validation + crops),
                                                  queue (per crop), backbone (model.encode, per batch),
                                                  refiners (model.decode: coarse head + cascade, per
                                                  batch), total (per request)
crt6d_batch_size                       histogram  crops per model call
crt6d_queue_depth                      gauge      queue slots in use: crops of admitted requests (reserved
                                                  before their image is decoded) plus queued crops
crt6d_inflight_requests                gauge      requests being served
crt6d_crops_total                      counter    crops run through the model
crt6d_rejected_requests_total          counter    reason (queue_full, deadline_exceeded, draining, ...)
crt6d_model_info                       info       preset, checkpoint, device, precision, ...
=====================================  =========  ========================================================
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info
from prometheus_client.exposition import CONTENT_TYPE_LATEST, generate_latest

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 0.75, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 12, 16, 24, 32, 48, 64, 128)

STAGES = ("decode", "queue", "backbone", "refiners", "total")


class ServiceMetrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "crt6d_requests", "Requests served, by transport and status code.", ("transport", "code"), registry=r
        )
        self.request_duration = Histogram(
            "crt6d_request_duration_seconds",
            "Request latency, arrival to response, by transport and status code.",
            ("transport", "code"),
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.stage_duration = Histogram(
            "crt6d_stage_duration_seconds",
            "Time per pipeline stage (decode, queue and total per request/crop; backbone, refiners per batch).",
            ("stage",),
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "crt6d_batch_size", "Crops per model call.", buckets=BATCH_BUCKETS, registry=r
        )
        self.queue_depth = Gauge(
            "crt6d_queue_depth",
            "Queue slots in use: crops of admitted requests, reserved before decoding, plus crops waiting in the batcher.",
            registry=r,
        )
        self.inflight = Gauge("crt6d_inflight_requests", "Requests being served.", registry=r)
        self.crops = Counter("crt6d_crops", "Crops run through the model.", registry=r)
        self.rejected = Counter(
            "crt6d_rejected_requests", "Requests rejected without a result, by reason.", ("reason",), registry=r
        )
        self.model_info = Info("crt6d_model", "The served model.", registry=r)
        self.tracks = Gauge("crt6d_tracks", "Live object tracks of gRPC streams (options.track).", registry=r)
        self.tracks_lost = Counter(
            "crt6d_tracks_lost", "Tracks that ended before their stream, by reason.", ("reason",), registry=r
        )
        for stage in STAGES:  # export every stage from the start (absent series confuse dashboards)
            self.stage_duration.labels(stage=stage)

    def observe_stage(self, stage: str, seconds: float) -> None:
        self.stage_duration.labels(stage=stage).observe(seconds)

    def observe_request(self, transport: str, code: str, seconds: float) -> None:
        self.requests.labels(transport=transport, code=code).inc()
        self.request_duration.labels(transport=transport, code=code).observe(seconds)

    def set_model_info(self, info: dict[str, str]) -> None:
        self.model_info.info({k: str(v) for k, v in info.items()})

    def render(self) -> bytes:
        return generate_latest(self.registry)
