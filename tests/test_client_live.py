"""The clients against the real service over both transports (in-process server on free ports, random-
weight checkpoint). Skipped when the server side (torch, FastAPI, ...) is not installed.

:class:`LiveServer` is reused by tests/test_deploy.py (live /metrics)."""

from __future__ import annotations

import asyncio
import io
import json
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from crt6d.client import (
    AsyncGrpcClient,
    AsyncRestClient,
    Camera,
    Detection,
    EstimateRequest,
    GrpcClient,
    InvalidArgument,
    NotFound,
    Options,
    RestClient,
    RigidPose,
)

K = np.array([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])


class LiveServer:
    """``crt6d serve`` (service.main.Runner) in a background thread with its own event loop."""

    def __init__(self, checkpoint: Path, **overrides) -> None:
        from crt6d.service.config import ServiceConfig
        from crt6d.service.main import Runner

        cfg = dict(checkpoint=checkpoint, host="127.0.0.1", http_port=0, grpc_port=0, torch_threads=1, grace_s=1.0)
        cfg.update(overrides)
        self.runner = Runner(ServiceConfig(**cfg))
        self._stop = threading.Event()
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="live-server")

    def _run(self) -> None:
        async def main() -> None:
            try:
                await self.runner.start()
            except BaseException as e:  # noqa: BLE001 - reported to the test thread
                self._error = e
                self._started.set()
                return
            self._started.set()
            while not self._stop.is_set():
                await asyncio.sleep(0.05)
            await self.runner.shutdown()

        asyncio.run(main())

    def __enter__(self) -> "LiveServer":
        self._thread.start()
        if not self._started.wait(300):
            raise TimeoutError("live server did not start")
        if self._error is not None:
            raise self._error
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(30)

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.runner.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.runner.grpc_port}"


def start_live_server(tmp_path_factory) -> LiveServer:
    pytest.importorskip("torch")
    pytest.importorskip("fastapi")
    pytest.importorskip("uvicorn")
    try:
        from crt6d.model.checkpoint import make_random_checkpoint
        import crt6d.service.main  # noqa: F401
    except ImportError as e:
        pytest.skip(f"service not importable: {e}")
    import torch

    torch.set_num_threads(1)
    ck = make_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.safetensors")
    return LiveServer(ck)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    server = start_live_server(tmp_path_factory)
    with server:
        yield server


def _image() -> bytes:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes()


def _req(obj_ids=(1, 2), **kw) -> EstimateRequest:
    dets = [Detection(o, (60 + 40 * i, 50, 80, 90), score=0.9) for i, o in enumerate(obj_ids)]
    return EstimateRequest(image=_image(), camera=Camera(K), detections=tuple(dets), **kw)


def test_both_transports_same_answer(live):
    opts = Options(trace=True, trace_keypoints=True)
    with RestClient(live.http_url) as rc, GrpcClient(live.grpc_target) as gc:
        assert rc.ready() and rc.live() and gc.ready()
        a = rc.estimate(_req(options=opts))
        b = gc.estimate(_req(options=opts))
        oa, ob = rc.list_objects(), gc.list_objects()
    n_ref = a.model.n_refiners
    assert n_ref >= 1 and a.model == b.model and a.model.random_weights
    for pa, pb in zip(a.poses, b.poses):
        assert pa.obj_id == pb.obj_id and pa.R.shape == (3, 3) and pa.t.shape == (3,)
        assert pa.iterations_run == n_ref and len(pa.trace) == n_ref + 1
        assert pa.trace[-1].keypoints is not None and pa.trace[-1].keypoints.shape[1] == 2
        np.testing.assert_allclose(pa.R, pb.R, atol=2e-2)
        np.testing.assert_allclose(pa.t, pb.t, rtol=2e-2, atol=1.0)
        np.testing.assert_allclose(pa.R @ pa.R.T, np.eye(3), atol=1e-4)
    assert [o.obj_id for o in oa.objects] == [o.obj_id for o in ob.objects]
    o = oa.objects[0]
    assert o.diameter > 0 and np.all(o.bbox_size > 0)  # the listing carries box extents


def test_options_and_initial_pose(live):
    init = RigidPose(np.eye(3), [10.0, -5.0, 700.0])
    req = EstimateRequest(image=_image(), camera=Camera(K), detections=(Detection(1, (100, 60, 80, 90), initial_pose=init),),
                          options=Options(iterations=1, trace=True))  # fmt: skip
    for client in (RestClient(live.http_url), GrpcClient(live.grpc_target)):
        with client:
            p = client.estimate(req).poses[0]
        assert p.iterations_run == 1 and len(p.trace) == 2
        np.testing.assert_allclose(p.trace[0].t, [10.0, -5.0, 700.0], atol=1e-3)


def test_errors_are_the_same_on_both_transports(live):
    for client in (RestClient(live.http_url), GrpcClient(live.grpc_target)):
        with client:
            with pytest.raises(NotFound) as e1:
                client.estimate(_req(obj_ids=(1, 999)))
            bad = EstimateRequest(image=_image(), camera=Camera(K), detections=(Detection(1, (5000, 5000, 10, 10)),))
            with pytest.raises(InvalidArgument) as e2:
                client.estimate(bad)
        assert e1.value.field == "detections[1].obj_id", e1.value
        assert e2.value.field and e2.value.field.startswith("detections[0].bbox"), e2.value


def test_async_clients(live):
    async def go():
        async with AsyncRestClient(live.http_url) as rc, AsyncGrpcClient(live.grpc_target) as gc:
            a, b = await asyncio.gather(rc.estimate(_req()), gc.estimate(_req()))
            frames = [_req(), _req(obj_ids=(999,)), _req()]
            s = [r async for r in gc.stream(frames)]
            return a, b, s, await gc.ready()

    a, b, s, ready = asyncio.run(go())
    assert len(a.poses) == len(b.poses) == 2 and ready
    assert [r.frame_id for r in s] == [1, 2, 3] and [r.ok for r in s] == [True, False, True]
    assert isinstance(s[1].error, NotFound)


def test_predict_cli_both_transports(live, tmp_path):
    from crt6d.client import predict

    img = tmp_path / "img.png"
    img.write_bytes(_image())
    (tmp_path / "K.json").write_text(json.dumps({"fx": 500, "fy": 500, "cx": 160, "cy": 120}))
    (tmp_path / "d.json").write_text(json.dumps([{"obj_id": 1, "bbox": [60, 50, 80, 90]},
                                                 {"obj_id": 2, "bbox": [150, 60, 70, 70], "score": 0.5}]))  # fmt: skip
    for server in (live.http_url, f"grpc://{live.grpc_target}"):
        out = io.StringIO()
        png = tmp_path / f"overlay_{server[:4]}.png"
        rc = predict.main(["--server", server, "--image", str(img), "--camera", str(tmp_path / "K.json"),
                           "--detections", str(tmp_path / "d.json"), "--out", str(png), "--trace",
                           "--iterations", "2"], stdout=out)  # fmt: skip
        text = out.getvalue()
        assert rc == 0, text
        assert "random-weight" in text and text.count("\n") >= 5
        drawn = cv2.imread(str(png))
        assert drawn is not None and drawn.shape == (240, 320, 3)
        assert np.any(drawn != cv2.imdecode(np.frombuffer(_image(), np.uint8), cv2.IMREAD_COLOR))
    out = io.StringIO()
    assert predict.main(["--server", live.http_url, "--image", str(img), "--camera", str(tmp_path / "K.json"),
                         "--detections", str(tmp_path / "d.json"), "--json"], stdout=out) == 0  # fmt: skip
    assert len(json.loads(out.getvalue())["poses"]) == 2


@pytest.fixture(scope="module")
def bundled_live():
    from crt6d.model.checkpoint import default_checkpoint_path

    with LiveServer(default_checkpoint_path()) as server:
        yield server


def test_predict_sample(bundled_live, tmp_path):
    """`crt6d predict --sample` against the bundled default model, over REST and over gRPC."""
    from crt6d.client import predict

    outs = []
    for url in (bundled_live.http_url, f"grpc://{bundled_live.grpc_target}"):
        out = io.StringIO()
        png = tmp_path / f"s{len(outs)}.png"
        rc = predict.main(["--server", url, "--sample", "--out", str(png), "--json"], stdout=out)
        assert rc == 0 and png.exists(), out.getvalue()
        outs.append(json.loads(out.getvalue()))
    ids = [d["obj_id"] for d in json.loads((predict.SAMPLES / "sample_request.json").read_text())["detections"]]
    for o in outs:
        assert [p["obj_id"] for p in o["poses"]] == ids
    ta = np.array([p["t"] for p in outs[0]["poses"]])
    tb = np.array([p["t"] for p in outs[1]["poses"]])
    assert np.allclose(ta, tb, rtol=2e-2)


def test_stream_cli(live, tmp_path):
    from crt6d.client import stream

    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(5):
        (frames / f"{i:06d}.png").write_bytes(_image())
    (tmp_path / "K.json").write_text(json.dumps({"K": K.ravel().tolist()}))
    per_frame = {"000002": [{"obj_id": 999, "bbox": [10, 10, 20, 20]}]}  # one bad frame
    per_frame.update({f"{i:06d}": [{"obj_id": 1, "bbox": [60, 50, 80, 90]}] for i in (0, 1, 3, 4)})
    (tmp_path / "d.json").write_text(json.dumps(per_frame))
    out_dir = tmp_path / "out"
    buf = io.StringIO()
    rc = stream.main(["--server", live.grpc_target, "--frames", str(frames), "--camera", str(tmp_path / "K.json"),
                      "--detections", str(tmp_path / "d.json"), "--out", str(out_dir), "--fps", "50"], stdout=buf)  # fmt: skip
    text = buf.getvalue()
    assert rc == 0, text
    lines = [ln for ln in text.splitlines() if ln.startswith("frame")]
    assert [int(ln.split()[1]) for ln in lines] == [1, 2, 3, 4, 5]
    assert "ERROR NOT_FOUND" in lines[2]
    assert "5 frames answered (1 errors)" in text and "p50" in text and "p99" in text
    assert sorted(p.name for p in out_dir.iterdir()) == ["000000.png", "000001.png", "000003.png", "000004.png"]
