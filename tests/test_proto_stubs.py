"""The committed gRPC/protobuf stubs match the .proto files (regenerate into a tmp dir and compare)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytest.importorskip("grpc_tools")

from crt6d.proto import generate as gen  # noqa: E402

STUB_DIR = gen.PROTO_ROOT / "crt6d" / "v1"

# Lines that only record the generator's version; a different grpcio-tools must not count as "stale".
_VERSION_LINES = re.compile(
    r"^(# Protobuf Python Version:.*|GRPC_GENERATED_VERSION = .*|\s*\d+,\s*$|\s*'',\s*$)$", re.MULTILINE
)


def _normalise(text: str) -> str:
    return _VERSION_LINES.sub("", text)


def test_stubs_are_fresh(tmp_path: Path) -> None:
    fresh = {p.name: p for p in gen.generate(tmp_path)}
    committed = {p.name: p for p in STUB_DIR.iterdir() if p.name.endswith(gen.STUB_SUFFIXES)}
    assert sorted(fresh) == sorted(committed), "stub set differs: run `python proto/generate.py`"
    for name, path in fresh.items():
        assert _normalise(path.read_text()) == _normalise(committed[name].read_text()), (
            f"{name} is stale: run `python proto/generate.py` and commit the result"
        )


def test_imports_are_package_relative() -> None:
    for path in STUB_DIR.glob("*_pb2*.py"):
        assert not re.search(r"^from crt6d\.v1 import", path.read_text(), re.MULTILINE), path.name


def test_fix_imports() -> None:
    assert gen.fix_imports("from crt6d.v1 import pose_pb2 as x\n") == (
        "from crt6d.proto.crt6d.v1 import pose_pb2 as x\n"
    )


def test_stubs_import_and_round_trip() -> None:
    from crt6d.proto.crt6d.v1 import pose_pb2, pose_service_pb2, pose_service_pb2_grpc

    req = pose_pb2.EstimateRequest(
        encoded=b"png", camera=pose_pb2.Camera(fx=500, fy=500, cx=320, cy=240), frame_id=3
    )
    req.detections.add(obj_id=1, bbox=[1, 2, 3, 4])
    assert pose_pb2.EstimateRequest.FromString(req.SerializeToString()) == req
    service = pose_service_pb2.DESCRIPTOR.services_by_name["PoseEstimator"]
    assert {m.name for m in service.methods} == {"Estimate", "StreamEstimate", "ListObjects"}
    assert hasattr(pose_service_pb2_grpc, "PoseEstimatorStub")
