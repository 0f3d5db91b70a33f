"""File formats and frame sources of `crt6d predict` / `crt6d stream` (no server needed)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from crt6d.client._cli_io import detections_for, load_camera, load_detection_table
from crt6d.client.stream import iter_frames, percentile


def test_camera_formats(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"fx": 572.4, "fy": 573.6, "cx": 325.3, "cy": 242.0, "width": 640, "height": 480}))
    assert load_camera(f).fx == 572.4
    f.write_text(json.dumps({"K": [[500, 0, 10], [0, 501, 20], [0, 0, 1]]}))
    assert load_camera(f).fy == 501 and load_camera(f).cx == 10
    f.write_text(json.dumps({"3": {"cam_K": [400, 0, 1, 0, 401, 2, 0, 0, 1]}, "7": {"cam_K": [700, 0, 1, 0, 701, 2, 0, 0, 1]}}))
    assert load_camera(f, "000007").fx == 700 and load_camera(f, "999").fx == 400
    f.write_text(json.dumps({"nope": 1}))
    with pytest.raises(SystemExit):
        load_camera(f)


def test_detection_tables(tmp_path):
    f = tmp_path / "d.json"
    f.write_text(json.dumps([{"obj_id": 1, "bbox": [1, 2, 3, 4], "initial_pose": {"R": np.eye(3).ravel().tolist(), "t": [0, 0, 500]}}]))
    t = load_detection_table(f)
    assert isinstance(t, list) and t[0].initial_pose.t[2] == 500
    assert detections_for(t, "anything", 5) is t
    f.write_text(json.dumps({"detections": [{"obj_id": 2, "bbox": [1, 2, 3, 4]}], "camera": {"fx": 1}}))
    assert load_detection_table(f)[0].obj_id == 2
    f.write_text(json.dumps({"000001": [{"obj_id": 3, "bbox": [1, 2, 3, 4]}], "2": [{"obj_id": 4, "bbox": [1, 2, 3, 4]}]}))
    t = load_detection_table(f)
    assert detections_for(t, "000001", 1)[0].obj_id == 3 and detections_for(t, "frame_000002", 2)[0].obj_id == 4
    assert detections_for(t, "000009", 9) == []
    d = tmp_path / "dets"
    d.mkdir()
    (d / "a.json").write_text(json.dumps([{"obj_id": 5, "bbox": [1, 2, 3, 4]}]))
    assert detections_for(load_detection_table(d), "a", 1)[0].obj_id == 5
    f.write_text(json.dumps([{"obj_id": 1, "bbox": [1, 2, 0, 4]}]))
    with pytest.raises(SystemExit):
        load_detection_table(f)


def test_bop_scene_detections(tmp_path):
    (tmp_path / "scene_gt.json").write_text(json.dumps({"0": [{"obj_id": 1}, {"obj_id": 5}, {"obj_id": 6}]}))
    (tmp_path / "scene_gt_info.json").write_text(json.dumps({"0": [
        {"bbox_visib": [10, 20, 30, 40], "visib_fract": 0.9},
        {"bbox_visib": [-1, -1, -1, -1], "visib_fract": 0.0},
        {"bbox_visib": [1, 2, 3, 4], "visib_fract": 0.05}]}))  # fmt: skip
    t = load_detection_table(tmp_path / "scene_gt_info.json")
    dets = detections_for(t, "000000", 1)
    assert [(d.obj_id, d.bbox) for d in dets] == [(1, (10.0, 20.0, 30.0, 40.0))]


def test_predict_finds_a_bop_image_by_its_number(tmp_path, monkeypatch):
    """``crt6d predict --image .../rgb/000000.png --detections .../scene_gt_info.json`` sends that image's
    boxes (BOP keys it "0"; the lookup by file name alone once sent none); an image the file does not name
    stops before any call."""
    import crt6d.client
    from crt6d.client import predict

    (tmp_path / "scene_gt.json").write_text(json.dumps({"0": [{"obj_id": 3}], "12": [{"obj_id": 7}]}))
    (tmp_path / "scene_gt_info.json").write_text(json.dumps({
        "0": [{"bbox_visib": [10, 20, 30, 40], "visib_fract": 0.9}],
        "12": [{"bbox_visib": [5, 6, 7, 8], "visib_fract": 0.5}]}))  # fmt: skip
    (tmp_path / "cam.json").write_text(json.dumps({"fx": 500, "fy": 500, "cx": 80, "cy": 60}))
    ok, buf = cv2.imencode(".png", np.zeros((120, 160, 3), np.uint8))
    for stem in ("000000", "000012", "000005"):
        (tmp_path / f"{stem}.png").write_bytes(buf.tobytes())
    sent = []

    class Client:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def estimate(self, request):
            sent.append(request)
            raise crt6d.client.CRT6DError("stop here")

    monkeypatch.setattr(crt6d.client, "connect", lambda *a, **kw: Client())
    args = ["--camera", str(tmp_path / "cam.json"), "--detections", str(tmp_path / "scene_gt_info.json")]
    assert predict.main(["--image", str(tmp_path / "000000.png"), *args]) == 1
    assert predict.main(["--image", str(tmp_path / "000012.png"), *args]) == 1
    assert [[(d.obj_id, d.bbox) for d in r.detections] for r in sent] == [[(3, (10.0, 20.0, 30.0, 40.0))],
                                                                          [(7, (5.0, 6.0, 7.0, 8.0))]]
    with pytest.raises(SystemExit, match="no detections for image '000005'"):
        predict.main(["--image", str(tmp_path / "000005.png"), *args])
    assert len(sent) == 2


def test_frames_from_directory_and_video(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for name in ("b.png", "a.png", "notes.txt"):
        (d / name).write_bytes(b"x")
    assert [f.stem for f in iter_frames(d)] == ["a", "b"]
    video = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    if not w.isOpened():
        pytest.skip("OpenCV build cannot write MJPG video")
    for i in range(4):
        w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    w.release()
    frames = list(iter_frames(video, "png"))
    assert [f.index for f in frames] == [1, 2, 3, 4] and frames[0].stem == "frame_000001"
    img = cv2.imdecode(np.frombuffer(frames[2].image, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (48, 64, 3) and abs(int(img.mean()) - 80) < 6
    raw = list(iter_frames(video, "raw", limit=2))
    assert len(raw) == 2 and raw[0].image.shape == (48, 64, 3)
    with pytest.raises(SystemExit):
        list(iter_frames(tmp_path / "missing.mp4"))


def test_percentile_and_stream_rejects_rest():
    assert percentile([1, 2, 3, 4], 50) == 2.5 and np.isnan(percentile([], 99))
    from crt6d.client import stream

    with pytest.raises(SystemExit):
        stream.main(["--server", "http://x:1", "--frames", ".", "--camera", "c", "--detections", "d"])


def test_predict_server_defaults_to_local_serve(monkeypatch):
    from crt6d.client import predict

    monkeypatch.delenv("CRT6D_SERVER", raising=False)
    assert predict.build_parser().parse_args(["--sample"]).server == "http://127.0.0.1:8080"
    monkeypatch.setenv("CRT6D_SERVER", "grpc://pose-host:50051")
    assert predict.build_parser().parse_args(["--sample"]).server == "grpc://pose-host:50051"
    assert predict.build_parser().parse_args(["--sample", "--server", "http://x:1"]).server == "http://x:1"


def test_predict_json_carries_confidence_stop_reason_and_rejected():
    import json

    import numpy as np

    from crt6d.client.predict import response_to_json
    from crt6d.client.types import EstimateResponse, PoseResult, RejectedPose, TraceStep

    pose = PoseResult(obj_id=1, bbox=(1, 2, 3, 4), R=np.eye(3), t=np.array([0.0, 0, 500]), score=0.9, iterations_run=1,
                      trace=(TraceStep(0, np.eye(3), np.zeros(3), confidence=0.2),
                             TraceStep(1, np.eye(3), np.zeros(3), confidence=0.7)),
                      confidence=0.7, stop_reason="converged", detection=1)
    resp = EstimateResponse(poses=(pose,), rejected=(RejectedPose(0, 5, (0, 0, 9, 9), 0.05, "below"),))
    out = json.loads(json.dumps(response_to_json(resp)))
    p = out["poses"][0]
    assert (p["confidence"], p["stop_reason"], p["detection"], p["score"]) == (0.7, "converged", 1, 0.9)
    assert [s["confidence"] for s in p["trace"]] == [0.2, 0.7]
    assert out["rejected"] == [{"detection": 0, "obj_id": 5, "bbox": [0, 0, 9, 9], "confidence": 0.05, "reason": "below"}]
