"""gRPC StreamEstimate tracking (``options.track``, service/tracking.py) over a real server on loopback.

The core, batcher, gRPC server and client are the real ones; the engine is a random-weight ``cpu``
checkpoint whose model is replaced by a script (:class:`ScriptedEngine`), so poses are known: a crop
with a start pose (a tracked object) moves it by ``step`` mm, a crop without one (a detection) puts the
object at the box centre at 600 mm. One test runs the real random-weight model end to end through the
client (``client.stream(..., track=True)``).
"""

from __future__ import annotations

import asyncio
import threading

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
grpc = pytest.importorskip("grpc")

from crt6d.model.inference import BatchTiming  # noqa: E402
from crt6d.proto.crt6d.v1 import pose_pb2, pose_service_pb2_grpc  # noqa: E402
from crt6d.service.config import ServiceConfig  # noqa: E402
from crt6d.service.core import PoseService  # noqa: E402
from crt6d.service.engine import load_engine  # noqa: E402
from crt6d.service.grpc_server import build_grpc_server  # noqa: E402
from crt6d.service.schemas import CropResult  # noqa: E402
from crt6d.service.tracking import inside_fraction, iou, projected_box  # noqa: E402

W, H = 320, 240
K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
PNG = cv2.imencode(".png", np.full((H, W, 3), 90, np.uint8))[1].tobytes()
Z = 600.0


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    from crt6d.model.checkpoint import make_random_checkpoint

    torch.set_num_threads(1)
    ck = make_random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random-cpu.safetensors", preset="cpu")
    return load_engine(ck, device="cpu")


class ScriptedEngine:
    """The real engine (objects, crops, info) with the model replaced by the script of the module docstring.
    ``gate`` holds the model thread; ``runs`` counts crops by start mode."""

    def __init__(self, engine) -> None:
        self._engine = engine
        self.step = np.zeros(3)
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()
        self.runs = {"tracked": 0, "detected": 0}
        self.iterations: list[int] = []
        self.confidence: dict[str, float] | None = None  # by start mode: a scripted verification head

    @property
    def info(self):
        import dataclasses

        return dataclasses.replace(self._engine.info, confidence=self.confidence is not None)

    def __getattr__(self, name):
        return getattr(self._engine, name)

    def prepare(self, jobs):
        return jobs

    def run_batch(self, jobs):
        self.entered.set()
        assert self.gate.wait(30)
        out = []
        for j in jobs:
            if j.init_R is not None:
                R, t = np.asarray(j.init_R), np.asarray(j.init_t) + self.step
                self.runs["tracked"] += 1
            else:
                cx, cy, _ = j.box
                R, t = np.eye(3), np.array([(cx - j.K[0, 2]) * Z / j.K[0, 0], (cy - j.K[1, 2]) * Z / j.K[1, 1], Z])
                self.runs["detected"] += 1
            self.iterations.append(int(j.n_iter))
            n = int(j.n_iter) + 1
            conf = None
            if self.confidence is not None:
                conf = np.full(n, self.confidence["tracked" if j.init_R is not None else "detected"])
            out.append(CropResult(R=np.repeat(R[None], n, 0), t=np.repeat(t[None], n, 0), kp2d=None, queue_s=0.0,
                                  compute_s=0.001, batch_size=len(jobs), confidence=conf))
        return out, BatchTiming(0.0, 0.0, 0.001)


def _config(**kw) -> ServiceConfig:
    base = dict(device="cpu", warmup=False, max_batch_size=8, max_delay_ms=1, max_queue=64, stream_max_inflight=4)
    base.update(kw)
    return ServiceConfig(**base)


def serve(engine, cfg: ServiceConfig, body):
    """Run ``await body(stub, service)`` against a gRPC server on 127.0.0.1 (one event loop, no threads)."""

    async def main():
        svc = PoseService(engine, cfg)
        await svc.start()
        server = build_grpc_server(svc, host="127.0.0.1", port=0)
        await server.start()
        try:
            async with grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as ch:
                stub = pose_service_pb2_grpc.PoseEstimatorStub(ch)
                stub._port = server.port
                return await body(stub, svc)
        finally:
            await server.stop(0)
            await svc.close()

    return asyncio.run(main())


def frame(i: int, dets=(), track: bool = True, **options) -> pose_pb2.EstimateRequest:
    msg = pose_pb2.EstimateRequest(encoded=PNG, frame_id=i, request_id=f"f{i}")
    msg.camera.k.extend(K.ravel().tolist())
    for obj_id, bbox in dets:
        msg.detections.add(obj_id=obj_id, bbox=bbox)
    msg.options.track = track
    for k, v in options.items():
        setattr(msg.options, k, v)
    return msg


async def collect(stub, frames, metadata=()):
    return [r async for r in stub.StreamEstimate(iter(frames), timeout=60, metadata=metadata)]


def poses(r) -> list[tuple[int, int, np.ndarray]]:
    """(obj_id, track_id, t) of a stream result's poses."""
    assert r.WhichOneof("result") == "response", r
    return [(p.obj_id, p.track_id, np.array(p.t)) for p in r.response.poses]


def lost(r) -> list[tuple[int, int, str]]:
    return [(x.track_id, x.obj_id, x.reason) for x in r.response.lost_tracks]



def tracks_gauge(svc) -> float:
    return svc.metrics.tracks._value.get()


# ------------------------------------------------------------------------------------------- geometry
def test_box_helpers():
    pts = np.array([[-10.0, -10, 0], [10, 10, 0]])
    box = projected_box(pts, np.eye(3), np.array([0.0, 0, 300]), K)
    np.testing.assert_allclose(box, [159.5 - 10, 119.5 - 10, 20, 20])
    assert projected_box(pts, np.eye(3), np.array([0.0, 0, -5]), K) is None
    assert iou(np.array([0, 0, 10, 10.0]), np.array([5, 0, 10, 10.0])) == pytest.approx(1 / 3)
    assert inside_fraction(np.array([-0.5, -0.5, 10, 10.0]), 20, 20) == 1.0
    assert inside_fraction(np.array([14.5, -0.5, 10, 10.0]), 20, 20) == pytest.approx(0.5)


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_smooth_goes_part_of_the_way_along_the_geodesic():
    import types

    from crt6d.service.schemas import PoseResult
    from crt6d.service.core import ValidPose
    from crt6d.service.tracking import PlannedCrop, Track, TrackSet, interpolate_rotation

    np.testing.assert_allclose(interpolate_rotation(np.eye(3), _rz(40), 0.25), _rz(10), atol=1e-9)
    track = Track(1, 0, 1, _rz(0), np.array([0.0, 0, 400]), np.zeros(4), 1.0, None)
    # the crop's start (the motion model's prediction of the track's pose) is where smoothing starts from
    tr = PlannedCrop(0, np.zeros(4), 1.0, None, track, init=ValidPose(_rz(10), np.array([0.0, 0, 500]), None))
    p = PoseResult(obj_id=1, bbox=[0, 0, 1, 1], R=_rz(30).reshape(9).tolist(), t=[10.0, 0, 520], score=1.0,
                   iterations_run=1)
    TrackSet(types.SimpleNamespace(), 4, smoothing=0.5).smooth(tr, p)
    np.testing.assert_allclose(np.reshape(p.R, (3, 3)), _rz(20), atol=1e-9)
    np.testing.assert_allclose(p.t, [5.0, 0, 510])
    TrackSet(types.SimpleNamespace(), 4).smooth(tr, p)  # the default, 1: the refined pose as it is
    np.testing.assert_allclose(p.t, [5.0, 0, 510])


# ---------------------------------------------------------------------------------------------- streams
def test_boxes_on_frame_one_only(engine):
    eng = ScriptedEngine(engine)
    eng.step = np.array([2.0, 0.0, 0.0])

    async def body(stub, svc):
        out = await collect(stub, [frame(1, [(1, [110, 70, 100, 100])])] + [frame(i) for i in range(2, 7)])
        return out, tracks_gauge(svc)

    out, gauge_after = serve(eng, _config(), body)
    assert [r.frame_id for r in out] == list(range(1, 7))
    first = poses(out[0])
    assert [(o, tid) for o, tid, _ in first] == [(1, 1)]
    t1 = first[0][2]
    np.testing.assert_allclose(t1, [0.5 * Z / 300, 0.5 * Z / 300, Z], atol=1e-6)  # the box centre at 600 mm
    for k, r in enumerate(out[1:], start=1):
        (o, tid, t), = poses(r)
        assert (o, tid) == (1, 1) and not lost(r)
        np.testing.assert_allclose(t, t1 + k * eng.step, atol=1e-6)  # refined from the last pose, in order
        box = np.array(r.response.poses[0].bbox)  # the projected model's box, not a detection's
        assert box[2] > 5 and box[3] > 5
    assert eng.runs == {"detected": 1, "tracked": 5}
    assert eng.iterations[0] == engine.n_refiners and set(eng.iterations[1:]) == {1}  # --track-iterations
    assert gauge_after == 0  # the stream ended: its tracks went with it


def test_new_object_mid_stream_and_redetection_keeps_the_track(engine):
    eng = ScriptedEngine(engine)

    async def body(stub, svc):
        return await collect(stub, [
            frame(1, [(1, [40, 40, 80, 80])]),
            frame(2),
            frame(3, [(2, [200, 100, 60, 60])]),  # a new object
            frame(4),
            frame(5, [(1, [42, 41, 80, 80])]),  # object 1 again, on its track's box: continues track 1
            frame(6, [(1, [42, 41, 80, 80]), (2, [200, 100, 60, 60])], iterations=2),
        ])

    out = serve(eng, _config(), body)
    assert [[(o, tid) for o, tid, _ in poses(r)] for r in out] == [
        [(1, 1)], [(1, 1)], [(2, 2), (1, 1)], [(1, 1), (2, 2)], [(1, 1), (2, 2)], [(1, 1), (2, 2)]]
    assert not any(lost(r) for r in out)
    assert eng.iterations[-2:] == [2, 2]  # options.iterations applies to every crop of the frame


def test_lost_track_and_its_redetection(engine):
    eng = ScriptedEngine(engine)
    eng.step = np.array([60.0, 0.0, 0.0])  # 30 px a frame to the right

    async def body(stub, svc):
        frames = [frame(1, [(3, [150, 90, 60, 60])])] + [frame(i) for i in range(2, 9)]
        out = await collect(stub, frames)
        eng.step[:] = 0
        again = await collect(stub, [frame(1, [(3, [150, 90, 60, 60])]), frame(2)])
        return out, again, tracks_gauge(svc), svc.metrics.tracks_lost.labels(reason="left_image")._value.get()

    out, again, gauge, n_left = serve(eng, _config(), body)
    ended = [i for i, r in enumerate(out) if lost(r)]
    assert len(ended) == 1, [lost(r) for r in out]
    k = ended[0]
    assert lost(out[k]) == [(1, 3, "left_image")] and 2 <= k <= 7
    assert all(poses(r) == [] for r in out[k + 1:])  # nothing is tracked any more
    assert [(o, tid) for o, tid, _ in poses(again[0])] == [(3, 1)]  # a new stream numbers from 1 again
    assert n_left == 1 and gauge == 0


def test_redetection_after_loss_starts_a_new_track(engine):
    eng = ScriptedEngine(engine)

    async def body(stub, svc):
        frames = [frame(1, [(2, [150, 90, 60, 60])]), frame(2), frame(3), frame(4, [(2, [150, 90, 60, 60])])]

        async def gen():
            for i, f in enumerate(frames):
                eng.step[:] = [400.0, 0, 0] if i == 2 else 0  # frame 3 throws the object out of the image
                yield f
                while len(got) <= i:
                    await asyncio.sleep(0.01)

        got = []
        async for r in stub.StreamEstimate(gen(), timeout=60):
            got.append(r)
        return got

    out = serve(eng, _config(), body)
    assert [[(o, tid) for o, tid, _ in poses(r)] for r in out] == [[(2, 1)], [(2, 1)], [(2, 1)], [(2, 2)]]
    assert lost(out[2])[0][:2] == (1, 2) and lost(out[2])[0][2] in ("left_image", "implausible")


def test_detection_elsewhere_supersedes_the_objects_unmatched_track(engine):
    eng = ScriptedEngine(engine)

    async def body(stub, svc):
        return await collect(stub, [frame(1, [(1, [20, 20, 60, 60]), (2, [200, 100, 60, 60])]),
                                    frame(2, [(1, [220, 20, 60, 60])]), frame(3)])

    out = serve(eng, _config(), body)
    assert [[(o, tid) for o, tid, _ in poses(r)] for r in out] == [[(1, 1), (2, 2)], [(1, 3), (2, 2)],
                                                                   [(2, 2), (1, 3)]]
    assert lost(out[1]) == [(1, 1, "superseded")] and not lost(out[2])


def test_smoothing_on_the_stream(engine):
    """--track-smoothing 0.5: a tracked pose moves half of each refinement step; detections are taken whole."""
    eng = ScriptedEngine(engine)
    eng.step = np.array([4.0, 0.0, 0.0])

    async def body(stub, svc):
        return await collect(stub, [frame(1, [(1, [110, 70, 100, 100])]), frame(2), frame(3),
                                    frame(4, [(1, [110, 70, 100, 100])])])

    out = serve(eng, _config(track_smoothing=0.5), body)
    ts = [poses(r)[0][2] for r in out]
    for k in (1, 2):
        np.testing.assert_allclose(ts[k] - ts[k - 1], 0.5 * eng.step, atol=1e-6)
    np.testing.assert_allclose(ts[3] - ts[2], eng.step, atol=1e-6)  # a detection's continuation is taken whole


def _redetect(eng, cfg):
    """Object 1 detected on frame 1, tracked on 2 and 3 (4 mm a step), detected again on its box on frame 4:
    -> (x of its pose per frame, its track id per frame, crops run per start mode)."""
    eng.step = np.array([4.0, 0.0, 0.0])

    async def body(stub, svc):
        return await collect(stub, [frame(1, [(1, [110, 70, 100, 100])]), frame(2), frame(3),
                                    frame(4, [(1, [110, 70, 100, 100])])])

    out = serve(eng, cfg, body)
    return ([float(poses(r)[0][2][0]) for r in out], [poses(r)[0][1] for r in out], dict(eng.runs))


@pytest.mark.parametrize("mode", ["continue", "best"])
def test_a_redetection_continues_the_track_from_its_last_pose(engine, mode):
    """continue (and best without a confidence): frame 4's detection refines the track's last pose in its box."""
    eng = ScriptedEngine(engine)
    xs, ids, runs = _redetect(eng, _config(track_on_detection=mode))
    assert ids == [1, 1, 1, 1]
    assert np.allclose(np.diff(xs), 4.0)  # frame 4 went on from frame 3's pose
    assert runs == {"detected": 1, "tracked": 3}


def test_reanchor_estimates_a_redetection_afresh(engine):
    eng = ScriptedEngine(engine)
    xs, ids, runs = _redetect(eng, _config(track_on_detection="reanchor"))
    assert ids == [1, 1, 1, 1]
    assert xs[3] == pytest.approx(xs[0]) and xs[2] == pytest.approx(xs[0] + 8.0)  # the coarse pose again
    assert runs == {"detected": 2, "tracked": 2}


@pytest.mark.parametrize("tracked_conf, fresh_wins", [(0.9, False), (0.2, True)])
def test_best_keeps_the_more_confident_hypothesis(engine, tracked_conf, fresh_wins):
    """best with a verification head: both the fresh estimate and the continuation run; the more confident stays."""
    eng = ScriptedEngine(engine)
    eng.confidence = {"tracked": tracked_conf, "detected": 0.5}
    xs, ids, runs = _redetect(eng, _config(track_on_detection="best"))
    assert ids == [1, 1, 1, 1]
    assert runs == {"detected": 2, "tracked": 3}  # frame 4 ran both hypotheses
    assert xs[3] == pytest.approx(xs[0] if fresh_wins else xs[0] + 12.0)


def test_bad_frame_in_the_middle_keeps_the_tracks(engine):
    eng = ScriptedEngine(engine)
    eng.step = np.array([0.0, 1.0, 0.0])

    async def body(stub, svc):
        bad_camera = frame(3)
        bad_camera.camera.ClearField("k")
        bad_image = frame(4)
        bad_image.encoded = b"not an image"
        return await collect(stub, [frame(1, [(1, [110, 70, 100, 100])]), frame(2), bad_camera, bad_image,
                                    frame(5, [(7, [0, 0, 10, 10])]), frame(6)])

    out = serve(eng, _config(), body)
    kinds = [r.WhichOneof("result") for r in out]
    assert kinds == ["response", "response", "error", "error", "error", "response"]
    assert out[2].error.code == "INVALID_ARGUMENT" and out[2].error.field.startswith("camera")
    assert out[3].error.field == "image"
    assert out[4].error.code == "NOT_FOUND" and out[4].error.field == "detections[0].obj_id"
    (o, tid, t2), = poses(out[1])
    (o6, tid6, t6), = poses(out[5])
    assert (o6, tid6) == (1, 1)
    np.testing.assert_allclose(t6, t2 + eng.step, atol=1e-6)  # the failed frames advanced nothing


def test_cancellation_ends_the_tracks_and_frees_the_server(engine):
    eng = ScriptedEngine(engine)

    async def body(stub, svc):
        call = stub.StreamEstimate(timeout=60)
        await call.write(frame(1, [(1, [110, 70, 100, 100]), (2, [10, 10, 50, 50])]))
        first = await call.read()
        eng.entered.clear()
        eng.gate.clear()  # the next frame holds the model
        await call.write(frame(2))
        await call.write(frame(3))
        await asyncio.to_thread(eng.entered.wait, 10)
        during = tracks_gauge(svc)
        call.cancel()
        eng.gate.set()
        for _ in range(200):
            if svc.inflight == 0 and tracks_gauge(svc) == 0:
                break
            await asyncio.sleep(0.02)
        after = (svc.inflight, tracks_gauge(svc))
        again = await collect(stub, [frame(1, [(1, [110, 70, 100, 100])]), frame(2)])
        return first, during, after, again

    first, during, after, again = serve(eng, _config(), body)
    assert [tid for _, tid, _ in poses(first)] == [1, 2] and during == 2
    assert after == (0, 0)
    assert [[tid for _, tid, _ in poses(r)] for r in again] == [[1], [1]]


def test_latest_mode_drops_frames_without_advancing_tracks(engine):
    eng = ScriptedEngine(engine)
    eng.step = np.array([1.0, 0.0, 0.0])

    async def body(stub, svc):
        call = stub.StreamEstimate(timeout=60, metadata=(("crt6d-stream-mode", "latest"),))
        await call.write(frame(1, [(1, [110, 70, 100, 100])]))
        r1 = await call.read()
        eng.entered.clear()
        eng.gate.clear()
        await call.write(frame(2))
        await asyncio.to_thread(eng.entered.wait, 10)  # frame 2 holds the model; 3, 4 and 5 arrive meanwhile
        for i in (3, 4, 5):
            await call.write(frame(i))
        await asyncio.sleep(0.3)
        eng.gate.set()
        await call.done_writing()
        rest = []
        while (r := await call.read()) is not grpc.aio.EOF:
            rest.append(r)
        return [r1, *rest]

    out = serve(eng, _config(stream_max_inflight=1), body)
    assert [r.frame_id for r in out] == [1, 2, 5] and list(out[2].dropped_frame_ids) == [3, 4]
    t1, t2, t5 = (poses(r)[0][2] for r in out)
    np.testing.assert_allclose(t5 - t1, 2 * eng.step, atol=1e-6)  # two frames ran, the dropped ones did not


def test_track_limit_and_options(engine):
    eng = ScriptedEngine(engine)

    async def body(stub, svc):
        dets = [(1, [10, 10, 40, 40]), (2, [100, 10, 40, 40]), (3, [200, 10, 40, 40])]
        out = await collect(stub, [frame(1, dets), frame(2, track_min_confidence=0.5),
                                   frame(3, track_min_confidence=1.5), frame(4, track=False), frame(5, dets[2:])])
        unary = None
        try:
            await stub.Estimate(frame(1, dets[:1]), timeout=30)
        except grpc.aio.AioRpcError as e:
            unary = e
        return out, unary

    out, unary = serve(eng, _config(stream_max_tracks=2), body)
    first = out[0].response.poses
    assert [p.track_id for p in first] == [1, 2, 0]  # the third gets a pose without a track
    assert "stream_max_tracks" in first[2].warnings[-1]
    assert [p.track_id for p in out[1].response.poses] == [1, 2]  # no confidence (no head): the box rules only
    assert out[2].WhichOneof("result") == "error" and out[2].error.field == "options.track_min_confidence"
    assert out[3].response.poses == [] and not out[3].response.lost_tracks  # an untracked frame: its own detections
    # a new detection at the limit: the track a detection confirmed longest ago (track 1; 2 ties, newer) makes room
    assert [(p.obj_id, p.track_id) for p in out[4].response.poses] == [(3, 3), (1, 1), (2, 2)]
    assert lost(out[4]) == [(1, 1, "evicted")]
    assert unary.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert dict(unary.trailing_metadata())["crt6d-field"] == "options.track"


def test_rest_refuses_track_with_400(engine):
    httpx = pytest.importorskip("httpx")
    import base64

    from crt6d.service.rest import create_app

    async def main():
        svc = PoseService(ScriptedEngine(engine), _config())
        await svc.start()
        try:
            transport = httpx.ASGITransport(app=create_app(svc))
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
                body = {"image": base64.b64encode(PNG).decode(), "camera": {"K": K.ravel().tolist()},
                        "detections": [{"obj_id": 1, "bbox": [10, 10, 40, 40]}]}
                refused = await c.post("/v1/estimate", json={**body, "options": {"track": True}})
                plain = await c.post("/v1/estimate", json={**body, "options": {"track": False}})
                return refused, plain
        finally:
            await svc.close()

    refused, plain = asyncio.run(main())
    assert refused.status_code == 400, refused.text
    err = refused.json()["error"]
    assert err["field"] == "options.track" and "StreamEstimate" in err["message"]
    assert plain.status_code == 200 and "track_id" not in plain.json()["poses"][0]
    assert "lost_tracks" not in plain.json()


def test_client_stream_track_with_the_real_model(engine):
    """The client's ``stream(..., track=True)`` against the real (random-weight) model: every frame after the
    first has the track's pose, refined from the last one."""
    from crt6d.client import Camera, Detection, EstimateRequest
    from crt6d.client._grpc import AsyncGrpcClient

    img = np.zeros((H, W, 3), np.uint8)
    cv2.circle(img, (160, 120), 40, (200, 120, 40), -1)
    cam = Camera(K)

    async def main():
        svc = PoseService(engine, _config())
        await svc.start()
        server = build_grpc_server(svc, host="127.0.0.1", port=0)
        await server.start()
        try:
            reqs = [EstimateRequest(image=img, camera=cam,
                                    detections=(Detection(1, (120, 80, 80, 80)),) if i == 0 else ())
                    for i in range(4)]
            async with AsyncGrpcClient(f"127.0.0.1:{server.port}") as client:
                return [r async for r in client.stream(reqs, track=True)]
        finally:
            await server.stop(0)
            await svc.close()

    out = asyncio.run(main())
    assert [r.frame_id for r in out] == [1, 2, 3, 4] and all(r.ok for r in out)
    for r in out:
        lost_ids = {lt.track_id for lt in r.response.lost_tracks}
        assert all(p.track_id == 1 for p in r.response.poses)
        if lost_ids:  # random weights may throw the object away; then nothing is tracked after it
            break
        assert len(r.response.poses) == 1 and r.response.poses[0].iterations_run >= 1


def test_stream_cli_track(engine, tmp_path):
    """``crt6d stream --track``: detections only for the frames the file names, a pose per live track on
    every frame, track ids in the per-frame line and in the overlays."""
    import io
    import json

    from crt6d.client import stream

    eng = ScriptedEngine(engine)
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(4):
        (frames / f"{i:06d}.png").write_bytes(PNG)
    (tmp_path / "K.json").write_text(json.dumps({"K": K.ravel().tolist()}))
    (tmp_path / "d.json").write_text(json.dumps({"000000": [{"obj_id": 1, "bbox": [110, 70, 100, 100]}],
                                                 "000002": [{"obj_id": 2, "bbox": [10, 10, 60, 60]}]}))
    buf = io.StringIO()

    async def body(stub, svc):
        target = f"127.0.0.1:{stub._port}"
        return await asyncio.to_thread(stream.main, [
            "--server", target, "--frames", str(frames), "--camera", str(tmp_path / "K.json"),
            "--detections", str(tmp_path / "d.json"), "--track", "--out", str(tmp_path / "out")], buf)

    rc = serve(eng, _config(), body)
    text = buf.getvalue()
    assert rc == 0, text
    lines = [ln for ln in text.splitlines() if ln.startswith("frame")]
    assert [ln.split("tracks ")[1].split()[0] for ln in lines] == ["1", "1", "2,1", "1,2"], text
    assert "4 frames answered (0 errors, 0 tracks lost)" in text
    assert len(list((tmp_path / "out").glob("*.png"))) == 4
    assert eng.runs == {"detected": 2, "tracked": 4}


def test_overlay_labels_the_track():
    from crt6d.client.overlay import draw_pose
    from crt6d.client.types import PoseResult

    img = np.zeros((H, W, 3), np.uint8)
    kw = dict(obj_id=1, bbox=(100, 100, 50, 50), R=np.eye(3), t=np.array([0.0, 0, 600]), score=1.0, iterations_run=1)
    plain = draw_pose(img.copy(), PoseResult(**kw), K, axes=False)
    tracked = draw_pose(img.copy(), PoseResult(**kw, track_id=7), K, axes=False)
    assert (tracked != plain).any() and (tracked[:100, 140:] != plain[:100, 140:]).any()  # the label grew


def test_every_end_reason_is_documented():
    from pathlib import Path

    from crt6d.service.tracking import REASONS

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "tracking.md").read_text()
    proto = (root / "proto" / "crt6d" / "v1" / "pose.proto").read_text()
    for reason in REASONS:
        assert f"| `{reason}` |" in doc and f'"{reason}"' in proto, reason


@pytest.mark.parametrize("tracked_conf, refreshed", [(0.2, True), (0.9, False)])
def test_refresh_runs_a_fresh_estimate_every_nth_frame(engine, tracked_conf, refreshed):
    """--track-refresh 2: the second frame of a track also runs a fresh estimate in its projected box; the
    more confident pose stays, and the count starts again from there."""
    eng = ScriptedEngine(engine)
    eng.step = np.array([4.0, 0.0, 0.0])
    eng.confidence = {"tracked": tracked_conf, "detected": 0.5}

    async def body(stub, svc):
        return await collect(stub, [frame(1, [(1, [110, 70, 100, 100])]), frame(2), frame(3), frame(4), frame(5)])

    out = serve(eng, _config(track_refresh=2), body)
    xs = [float(poses(r)[0][2][0]) for r in out]
    assert [poses(r)[0][1] for r in out] == [1] * 5
    assert eng.runs == {"detected": 3, "tracked": 4}  # fresh estimates on frames 3 and 5
    steps = np.diff(xs)
    assert steps[0] == pytest.approx(4.0) and steps[2] == pytest.approx(4.0)  # frames 2 and 4: continuations
    assert (abs(steps[1] - 4.0) > 1e-3) == refreshed  # frame 3: the fresh pose only when it is more confident


def test_refresh_needs_a_confidence(engine):
    eng = ScriptedEngine(engine)
    eng.step = np.array([4.0, 0.0, 0.0])

    async def body(stub, svc):
        return await collect(stub, [frame(1, [(1, [110, 70, 100, 100])]), frame(2), frame(3), frame(4)])

    serve(eng, _config(track_refresh=1), body)
    assert eng.runs == {"detected": 1, "tracked": 3}  # no head: nothing to choose by, no fresh estimates


def test_overlay_label_shows_the_confidence():
    from crt6d.client.overlay import draw_pose
    from crt6d.client.types import PoseResult

    img = np.zeros((H, W, 3), np.uint8)
    kw = dict(obj_id=1, bbox=(100, 100, 50, 50), R=np.eye(3), t=np.array([0.0, 0, 600]), score=1.0, iterations_run=1)
    plain = draw_pose(img.copy(), PoseResult(**kw), K, axes=False)
    conf = draw_pose(img.copy(), PoseResult(**kw, confidence=0.12), K, axes=False)
    assert (conf[:100] != plain[:100]).any()  # "p=0.12" in place of the score "1.00"
