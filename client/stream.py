"""``crt6d stream``: stream frames to a running server over gRPC ``StreamEstimate``.

::

    crt6d stream --server localhost:50051 --frames DIR|VIDEO --camera K.json \\
                 --detections D.json|DIR [--out DIR] [--fps N] [--mode in_order|latest] [--track]

Frames are sent in order (files of DIR sorted by name; or every frame of a video file) and results come
back in order; each frame's latency (send -> result) is printed, overlays are written to ``--out``,
and the run ends with frames/s and p50 / p99 latency. ``--fps`` paces sending like a camera would (default:
as fast as the server's stream window allows). A frame the server rejects is reported and the stream
goes on. ``--mode latest`` (live cameras) lets the server skip stale frames while it is behind: they are
listed as dropped and the newest frame is answered. Image files are sent as they are; video frames are encoded as ``--encoding`` (jpg by default).

``--track``: the server tracks the objects (docs/tracking.md): detections are sent only for the frames the
detections file names (a single list, meant for every frame, goes with the first frame only), every frame
gets a pose per live track, and the per-frame line lists the track ids and the tracks that ended.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Iterator, Sequence, TextIO

import numpy as np

from ._cli_io import (
    load_json,
    add_connection_args,
    camera_from_json,
    client_kwargs,
    detections_for,
    load_detection_table,
)
from ._exceptions import CRT6DError
from .types import STREAM_MODES, EstimateRequest, Options

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


@dataclasses.dataclass(frozen=True)
class Frame:
    index: int  # 1-based, the frame_id sent
    stem: str  # file stem or frame_000123
    image: bytes | np.ndarray  # encoded bytes, or an RGB array (--encoding raw)


def iter_frames(source: str | Path, encoding: str = "jpg", limit: int | None = None) -> Iterator[Frame]:
    """Frames of a directory of images (sorted by name) or of a video file."""
    src = Path(source)
    n = 0
    if src.is_dir():
        files = sorted(f for f in src.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise SystemExit(f"crt6d stream: no images in {src}")
        for f in files:
            if limit is not None and n >= limit:
                return
            n += 1
            yield Frame(n, f.stem, f.read_bytes())
        return
    import cv2

    cap = cv2.VideoCapture(str(src))
    if not cap.isOpened():
        raise SystemExit(f"crt6d stream: cannot open {src} (not a directory or a readable video)")
    try:
        while limit is None or n < limit:
            ok, bgr = cap.read()
            if not ok:
                break
            n += 1
            if encoding == "raw":
                image: bytes | np.ndarray = np.ascontiguousarray(bgr[..., ::-1])
            else:
                ok, buf = cv2.imencode("." + encoding, bgr)
                image = buf.tobytes()
            yield Frame(n, f"frame_{n:06d}", image)
    finally:
        cap.release()


def percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q)) if len(values) else float("nan")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crt6d stream", description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("--server", required=True, help="host:port or grpc(s)://host:port of the gRPC endpoint")
    p.add_argument("--frames", required=True, help="directory of images, or a video file")
    p.add_argument("--camera", required=True, help="camera JSON (fx, fy, cx, cy or K[9]; BOP scene_camera.json)")
    p.add_argument("--detections", required=True,
                   help="one JSON for every frame, a JSON keyed by frame stem/index, a directory of "
                        "<stem>.json, or a BOP scene_gt_info.json")  # fmt: skip
    p.add_argument("--out", help="write an overlay per frame into this directory")
    p.add_argument("--fps", type=float, help="send at most this many frames per second")
    p.add_argument("--iterations", type=int, help="refinement iterations (default: all)")
    p.add_argument("--trace", action="store_true", help="ask for every iteration's pose and draw it")
    p.add_argument("--encoding", choices=("jpg", "png", "raw"), default="jpg", help="video frames: how to send")
    p.add_argument("--limit", type=int, help="stop after this many frames")
    p.add_argument("--mode", choices=STREAM_MODES,
                   help="in_order: every frame answered, in order; latest (live cameras): while the server is "
                        "behind, only the newest frame is answered and the skipped ones are reported "
                        "(default: the server's --stream-mode)")  # fmt: skip
    p.add_argument("--track", action="store_true",
                   help="track the objects: boxes only where the detections file gives them (a single list: "
                        "the first frame), a pose per live track on every frame (docs/tracking.md)")
    p.add_argument("--quiet", action="store_true", help="no per-frame lines")
    add_connection_args(p)
    return p


def main(argv: Sequence[str] | None = None, stdout: TextIO | None = None) -> int:
    stdout = stdout or sys.stdout
    args = build_parser().parse_args(argv)
    if args.server.startswith(("http://", "https://")):
        raise SystemExit("crt6d stream: streaming is gRPC only; pass host:port or grpc://host:port")
    # read and check every input before the stream opens (errors inside the request iterator would
    # surface as a cancelled stream)
    if not Path(args.frames).exists():
        raise SystemExit(f"crt6d stream: {args.frames} does not exist")
    camera_data = load_json(args.camera)
    camera_from_json(camera_data, None)
    table = load_detection_table(args.detections)
    options = Options(iterations=args.iterations, trace=args.trace, track=args.track)
    out_dir = Path(args.out) if args.out else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)

    frames: dict[int, Frame] = {}
    cameras = {}

    def requests() -> Iterator[EstimateRequest]:
        period = 1.0 / args.fps if args.fps else 0.0
        next_t = time.monotonic()
        for fr in iter_frames(args.frames, args.encoding, args.limit):
            if period:
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                next_t = max(next_t + period, time.monotonic() - period)
            camera = camera_from_json(camera_data, fr.stem)
            frames[fr.index] = fr
            cameras[fr.index] = camera
            if args.track and isinstance(table, list):  # one list: the objects of the first frame
                dets = table if fr.index == 1 else []
            else:
                dets = detections_for(table, fr.stem, fr.index)
            yield EstimateRequest(
                image=fr.image, camera=camera, detections=tuple(dets),
                options=options, request_id=fr.stem, frame_id=fr.index,
            )  # fmt: skip

    from ._grpc import GrpcClient

    kw = client_kwargs(args)
    latencies: list[float] = []
    errors = 0
    dropped = 0
    lost = 0  # tracks ended (--track)
    objects: dict = {}
    t_start = time.perf_counter()
    try:
        with GrpcClient(args.server, **kw) as client:
            if out_dir is not None:
                try:
                    objects = client.list_objects().by_id()
                except CRT6DError as e:
                    print(f"crt6d stream: could not list objects ({e}); overlays without 3D boxes", file=sys.stderr)
            t_start = time.perf_counter()
            for res in client.stream(requests(), timeout=None, mode=args.mode, track=args.track):
                fr = frames.pop(res.frame_id, None)
                camera = cameras.pop(res.frame_id, None)
                name = fr.stem if fr else res.request_id
                for f in res.dropped_frame_ids:  # skipped by the server (--mode latest): never answered
                    skipped = frames.pop(f, None)
                    cameras.pop(f, None)
                    dropped += 1
                    if not args.quiet:
                        print(f"frame {f:>6} {skipped.stem if skipped else '':<20} dropped (stale)", file=stdout)
                if res.error is not None:
                    errors += 1
                    print(f"frame {res.frame_id:>6} {name:<20} ERROR {res.error.code}: {res.error.message}",
                          file=stdout)  # fmt: skip
                    continue
                latencies.append(res.latency_ms)
                resp = res.response
                lost += len(resp.lost_tracks)
                if not args.quiet:
                    tracking = ""
                    if args.track:
                        tracking = "  tracks " + (",".join(str(p.track_id) for p in resp.poses if p.track_id) or "-")
                        tracking += "".join(f"  lost {x.track_id} ({x.reason})" for x in resp.lost_tracks)
                    print(
                        f"frame {res.frame_id:>6} {name:<20} {len(resp.poses):>2} poses  latency "
                        f"{res.latency_ms:7.1f} ms  (server {resp.timing.total_ms:6.1f} ms){tracking}",
                        file=stdout,
                    )
                if out_dir is not None and fr is not None and camera is not None:
                    _write_overlay(out_dir / f"{name}.png", fr, resp, camera, objects, args.trace)
    except CRT6DError as e:
        print(f"crt6d stream: {type(e).__name__}: {e}", file=sys.stderr)
        _summary(stdout, latencies, errors, time.perf_counter() - t_start, dropped, lost if args.track else None)
        return 1
    _summary(stdout, latencies, errors, time.perf_counter() - t_start, dropped, lost if args.track else None)
    return 0 if latencies or not errors else 1


def _write_overlay(path: Path, fr: Frame, resp, camera, objects, trace: bool) -> None:
    import cv2

    from .overlay import draw_response

    if isinstance(fr.image, np.ndarray):
        bgr = np.ascontiguousarray(fr.image[..., ::-1])
    else:
        bgr = cv2.imdecode(np.frombuffer(fr.image, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            return
    cv2.imwrite(str(path), draw_response(bgr, resp, camera, objects, trace=trace))


def _summary(stdout: TextIO, latencies: list[float], errors: int, elapsed: float, dropped: int = 0,
             lost: int | None = None) -> None:
    n = len(latencies) + errors
    fps = n / elapsed if elapsed > 0 else float("nan")
    skipped = f", {dropped} dropped as stale" if dropped else ""
    skipped += f", {lost} tracks lost" if lost is not None else ""
    print(
        f"\n{n} frames answered ({errors} errors{skipped}) in {elapsed:.2f} s: {fps:.1f} frames/s; latency "
        f"p50 {percentile(latencies, 50):.1f} ms, p99 {percentile(latencies, 99):.1f} ms, "
        f"max {max(latencies) if latencies else float('nan'):.1f} ms",
        file=stdout,
    )


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
