"""schemathesis hooks for ``POST /v1/estimate``: generated requests also meet the rules that no JSON Schema
can state, so that the schema-valid ones reach the model and each check tests what it names.

The OpenAPI document states every limit it can (types, required fields, ranges, lengths, the known
obj_ids, see ``request_limits`` in ``service/rest.py``); these rules are left to the server at run time:

* the image decodes (base64 of a PNG, JPEG, ... file within the pixel limit): it becomes a small PNG;
* each bbox overlaps the image: its x, y are moved into the image (w, h are kept);
* an initial R is a rotation (to ``rotation_tolerance``): it becomes the rotation nearest to it;
* a deadline leaves the model time to run: one under :data:`MIN_DEADLINE_MS` is dropped (a shorter one is
  valid, but its answer, 200 or 504, depends on the machine's speed).

A value is replaced only when it meets its own schema, by one that meets it too, so a schema-violating
(negative) case keeps its violation and a schema-valid (positive) one stays valid. Loaded by the
``schemathesis.toml`` beside this folder: ``schemathesis run http://HOST:8080/openapi.json -c all`` from
the repository root (``scripts/fuzz_service.py`` runs it so).
"""

from __future__ import annotations

import base64
import struct
import zlib
from functools import lru_cache

import jsonschema_rs
import numpy as np
import schemathesis

WIDTH, HEIGHT = 160, 120
MIN_DEADLINE_MS = 30_000.0


def _png(width: int, height: int) -> bytes:
    """An RGB gradient PNG of ``width`` x ``height``."""
    y, x = np.mgrid[0:height, 0:width]
    img = np.stack([x * 255 // width, y * 255 // height, np.full_like(x, 90)], -1).astype(np.uint8)
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


PNG = _png(WIDTH, HEIGHT)
PNG_B64 = base64.b64encode(PNG).decode()


class _Schemas:
    """Validators of the request properties this module replaces, from the served document."""

    def __init__(self, components: dict) -> None:
        self.components = components

    @lru_cache(maxsize=None)
    def validator(self, component: str, prop: str):
        schema = self.components.get(component, {}).get("properties", {}).get(prop)
        return None if schema is None else jsonschema_rs.validator_for(schema)

    def valid(self, component: str, prop: str, value) -> bool:
        v = self.validator(component, prop)
        return v is not None and v.is_valid(value)


def _nearest_rotation(values: list) -> list[float]:
    U, _, Vt = np.linalg.svd(np.asarray(values, dtype=np.float64).reshape(3, 3))
    return (U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt).reshape(9).tolist()


def meet_runtime_rules(request: dict, schemas: _Schemas, image_component: str | None) -> None:
    """Edit a generated estimate request (the JSON body, or the multipart ``request`` part) in place."""
    if image_component and schemas.valid(image_component, "image", request.get("image")):
        request["image"] = PNG_B64
    detections = request.get("detections")
    for det in detections if isinstance(detections, list) else ():
        if not isinstance(det, dict):
            continue
        bbox = det.get("bbox")
        if schemas.valid("DetectionModel", "bbox", bbox):
            x, y, w, h = bbox
            det["bbox"] = [min(max(x, 0.0), WIDTH - 1.0), min(max(y, 0.0), HEIGHT - 1.0), w, h]
        pose = det.get("initial_pose")
        if isinstance(pose, dict) and schemas.valid("PoseModel", "R", pose.get("R")):
            pose["R"] = _nearest_rotation(pose["R"])
    options = request.get("options")
    if isinstance(options, dict):
        d = options.get("deadline_ms")
        if schemas.valid("OptionsModel", "deadline_ms", d) and d is not None and d < MIN_DEADLINE_MS:
            options["deadline_ms"] = None


_SCHEMAS: dict[int, _Schemas] = {}


@schemathesis.hook
def map_case(context, case):
    if case.operation.path != "/v1/estimate" or not isinstance(case.body, dict):
        return case
    raw = case.operation.schema.raw_schema
    schemas = _SCHEMAS.setdefault(id(raw), _Schemas(raw.get("components", {}).get("schemas", {})))
    media = (case.media_type or "").split(";")[0].strip().lower()
    if media == "multipart/form-data":
        if isinstance(case.body.get("image"), (bytes, str)):
            case.body["image"] = PNG
        if isinstance(case.body.get("request"), dict):
            meet_runtime_rules(case.body["request"], schemas, None)
    else:
        meet_runtime_rules(case.body, schemas, "EstimateBody")
    return case
