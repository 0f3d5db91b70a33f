"""``crt6d predict``: send one image to a running server, print the poses, draw an overlay.

::

    crt6d predict --server http://localhost:8080 --image img.png --camera K.json \\
                  --detections dets.json --out overlay.png [--trace] [--iterations N]
    crt6d predict --server grpc://localhost:50051 --sample [--out overlay.png]

``--server`` (default ``$CRT6D_SERVER``, else the local ``crt6d serve``'s REST port) picks the transport: ``http(s)://`` -> REST, ``grpc(s)://`` (or bare ``host:port``) -> gRPC.
``--sample`` sends the bundled sample (``crt6d/client/samples/sample_request.json`` + ``sample.png``).
File formats: see :mod:`crt6d.client._cli_io`. Exit status: 0 ok, 1 the server returned an error,
2 bad command line / files.
"""

from __future__ import annotations

import argparse
import dataclasses
import base64
import json
import os
import sys
from pathlib import Path
from typing import Sequence, TextIO

import numpy as np

from ._cli_io import add_connection_args, client_kwargs, load_camera, load_detection_table
from ._exceptions import CRT6DError
from .types import Camera, Detection, EstimateRequest, EstimateResponse, ObjectInfo, Options

DEFAULT_SERVER = "http://127.0.0.1:8080"  # REST port of a local `crt6d serve` (service.config)

SAMPLES = Path(__file__).resolve().parent / "samples"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="crt6d predict", description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("--server", default=os.environ.get("CRT6D_SERVER", DEFAULT_SERVER),
                   help="http://host:8080 (REST) or grpc://host:50051 (gRPC); default $CRT6D_SERVER, else "
                        f"{DEFAULT_SERVER} (a local `crt6d serve`)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", help="image file (PNG/JPEG), sent as is")
    src.add_argument("--sample", action="store_true", help="send the bundled sample request")
    p.add_argument("--camera", help="camera JSON (fx, fy, cx, cy or K[9])")
    p.add_argument("--detections", help="detections JSON [{obj_id, bbox [x,y,w,h], score?, initial_pose?}]")
    p.add_argument("--out", help="write the overlay here (PNG/JPEG)")
    p.add_argument("--trace", action="store_true", help="ask for and draw every refinement iteration")
    p.add_argument("--keypoints", action="store_true", help="with --trace: also the projected keypoints")
    p.add_argument("--iterations", type=int, help="refinement iterations (default: all)")
    p.add_argument("--json", action="store_true", help="print the poses as JSON instead of a table")
    add_connection_args(p)
    return p


def sample_request(options: Options) -> tuple[EstimateRequest, bytes]:
    """The bundled sample as a request (+ the image bytes for the overlay)."""
    req_path, img_path = SAMPLES / "sample_request.json", SAMPLES / "sample.png"
    if not req_path.exists():
        raise SystemExit(f"crt6d: the bundled sample is missing ({req_path})")
    data = json.loads(req_path.read_text())
    image = base64.b64decode(data["image"]) if data.get("image") else img_path.read_bytes()
    meta = {k: v for k, v in data.items() if k != "image"}
    meta.setdefault("options", {})
    base = EstimateRequest.from_dict(meta, image=image)
    return _with_options(base, options, data.get("options") or {}), image


def _with_options(req: EstimateRequest, options: Options, given: dict) -> EstimateRequest:
    merged = Options(
        iterations=options.iterations if options.iterations is not None else given.get("iterations"),
        trace=options.trace or bool(given.get("trace", False)),
        trace_keypoints=options.trace_keypoints or bool(given.get("trace_keypoints", False)),
        deadline_ms=given.get("deadline_ms"),
    )
    return EstimateRequest(req.image, req.camera, req.detections, merged, req.request_id, req.frame_id)


def _axis_angle_deg(R: np.ndarray) -> tuple[np.ndarray, float]:
    import cv2

    rvec, _ = cv2.Rodrigues(np.asarray(R, np.float64))
    angle = float(np.linalg.norm(rvec))
    axis = rvec.ravel() / angle if angle > 1e-12 else np.array([0.0, 0.0, 1.0])
    return axis, float(np.degrees(angle))


def _conf(p) -> str:
    c = getattr(p, "confidence", None)
    return "-" if c is None else f"{c:.2f}"


def format_table(resp: EstimateResponse, objects: dict[int, ObjectInfo] | None = None) -> str:
    objects = objects or {}
    header = f"{'#':>2}  {'obj':>4}  {'name':<12} {'score':>5} {'conf':>5} {'it':>2}  {'tx':>8} {'ty':>8} {'tz':>8}  {'angle':>6}  axis"
    lines = [header, "-" * len(header)]
    for i, p in enumerate(resp.poses):
        axis, angle = _axis_angle_deg(p.R)
        name = objects[p.obj_id].name if p.obj_id in objects else ""
        lines.append(
            f"{i:>2}  {p.obj_id:>4}  {name[:12]:<12} {p.score:>5.2f} {_conf(p):>5} {p.iterations_run:>2}  "
            f"{p.t[0]:>8.1f} {p.t[1]:>8.1f} {p.t[2]:>8.1f}  {angle:>6.1f}  "
            f"[{axis[0]:+.2f} {axis[1]:+.2f} {axis[2]:+.2f}]"
        )
    tm, m = resp.timing, resp.model
    lines.append("")
    lines.append("t in mm, rotation as axis-angle (deg) of R (model -> camera)")
    lines.append(
        f"latency {resp.latency_ms:.1f} ms (server: total {tm.total_ms:.1f}, decode {tm.decode_ms:.1f}, "
        f"queue {tm.queue_ms:.1f}, compute {tm.compute_ms:.1f} ms)"
    )
    lines.append(f"model {m.name} preset={m.preset} s={m.input_size} refiners={m.n_refiners} "
                 f"{m.device} {m.precision} checkpoint={m.checkpoint}")  # fmt: skip
    if m.random_weights:
        lines.append("WARNING: the server runs a random-weight stand-in checkpoint; poses are meaningless")
    lines.extend(f"WARNING: pose {i}: {w}" for i, p in enumerate(resp.poses) for w in p.warnings)
    return "\n".join(lines)


def response_to_json(resp: EstimateResponse) -> dict:
    return {
        "poses": [
            {
                "obj_id": p.obj_id, "bbox": list(p.bbox), "R": p.R.ravel().tolist(), "t": p.t.tolist(),
                "score": p.score, "confidence": p.confidence, "iterations_run": p.iterations_run,
                "stop_reason": p.stop_reason, "detection": p.detection,
                "trace": [{"iteration": s.iteration, "R": s.R.ravel().tolist(), "t": s.t.tolist(),
                           "confidence": s.confidence} for s in p.trace],
                **({"warnings": list(p.warnings)} if p.warnings else {}),
            }  # fmt: skip
            for p in resp.poses
        ],
        "rejected": [dataclasses.asdict(r) for r in resp.rejected],
        "timing": dataclasses.asdict(resp.timing),
        "latency_ms": resp.latency_ms,
    }


def write_overlay(path: str | Path, image_bytes: bytes, resp: EstimateResponse, camera: Camera,
                  objects: dict[int, ObjectInfo], trace: bool) -> None:  # fmt: skip
    import cv2

    from .overlay import draw_response

    img = cv2.imdecode(np.frombuffer(image_bytes, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise SystemExit("crt6d: cannot decode the image for the overlay")
    out = draw_response(img, resp, camera, objects, trace=trace)
    if not cv2.imwrite(str(path), out):
        raise SystemExit(f"crt6d: cannot write {path}")


def image_detections(table: list[Detection] | dict[str, list[Detection]], stem: str, source: str) -> list[Detection]:
    """The detections of the image whose file name (without extension) is ``stem``: a list is every image's;
    a mapping is looked up by ``stem``, then by its number (BOP files key image ids without leading zeros:
    ``000007.png`` -> ``"7"``). An image the mapping does not name is an error, not an empty request."""
    if isinstance(table, list):
        return table
    keys = [stem] + ([str(int(stem))] if stem.isdigit() else [])
    for key in keys:
        if key in table:
            return table[key]
    known = ", ".join(sorted(table, key=lambda k: (len(k), k))[:5]) + (", ..." if len(table) > 5 else "")
    raise SystemExit(f"crt6d predict: {source} has no detections for image {stem!r} (it names: {known or 'none'})")


def main(argv: Sequence[str] | None = None, stdout: TextIO | None = None) -> int:
    stdout = stdout or sys.stdout
    args = build_parser().parse_args(argv)
    options = Options(iterations=args.iterations, trace=args.trace, trace_keypoints=args.keypoints and args.trace)
    if args.sample:
        request, image_bytes = sample_request(options)
    else:
        if not (args.camera and args.detections):
            raise SystemExit("crt6d predict: --image needs --camera and --detections")
        image_bytes = Path(args.image).read_bytes()
        table = load_detection_table(args.detections)
        dets = image_detections(table, Path(args.image).stem, args.detections)
        request = EstimateRequest(
            image=image_bytes, camera=load_camera(args.camera, Path(args.image).stem), detections=tuple(dets),
            options=options,
        )  # fmt: skip

    from . import connect

    try:
        with connect(args.server, **client_kwargs(args)) as client:
            resp = client.estimate(request)
            try:
                objects = client.list_objects().by_id()
            except CRT6DError as e:
                print(f"crt6d: could not list objects ({e}); overlay without 3D boxes", file=sys.stderr)
                objects = {}
    except CRT6DError as e:
        print(f"crt6d predict: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(response_to_json(resp), indent=1), file=stdout)
    else:
        print(format_table(resp, objects), file=stdout)
    if args.out:
        write_overlay(args.out, image_bytes, resp, request.camera, objects, trace=args.trace)
        print(f"overlay written to {args.out}", file=sys.stderr if args.json else stdout)  # keep --json parseable
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
