"""Tracking on gRPC streams against per-frame estimation (docs/tracking.md), through a real ``crt6d serve``.

    crt6d synth --models ../shared/lmo/models --out data/track_seq --trajectory --scenes 1 \\
                --images-per-scene 300 --targets 5 5 --seed 3           # the rendered sequence (once)
    python scripts/bench_tracking.py --seq data/track_seq --lmo ../shared/lmo [--iterations 1 3] [--json out.json]

Sequences: the rendered one (``--seq``: a BOP scene of ``crt6d synth --trajectory``, consecutive frames of a
static scene, ``--frames`` of them) and LM-O real-dev + real-val ordered by image id (``--lmo``: a sparse but
real sequence; skipped when absent). Runs, each one gRPC stream over the sequence:

* ``per-frame``: ground-truth boxes (``bbox_visib``) of every instance at least 10 % visible on every frame,
  no tracking, all refinement iterations (the reference);
* ``track, N it``: ``options.track`` with ground-truth boxes only on the first frame (rendered) or on every
  ``--real-box-every``-th frame (real), ``options.iterations`` N for every crop of the frame (``--iterations``;
  -1 leaves it unset: tracked poses run the server's ``--track-iterations``, detections and refreshes all);
* ``track 1 it, min conf C``: one step, ``options.track_min_confidence`` C (``--min-confidence C ...``;
  with a checkpoint that has a verification head);
* ``track N it from the true first poses`` (``--from-truth``): as ``track, N it``, but the first frame's
  detections carry their true poses as ``initial_pose`` (how long a right start stays right);
* ``track 1 it, smoothing A``: the same with one step, on a second server started with
  ``--track-smoothing A`` (``--smoothing A ...``).

Per run: ADD(-S)@0.1d over every (frame, visible instance) target (a frame without a pose of the object is a
miss; with several tracks of one object, the newest track's pose counts), frame-to-frame jitter of the
estimated pose in the world frame (the scene is static, so the truth does not move: the median, over
consecutive frames of one object, of the mean model-point displacement, ADD-S style for symmetric
objects; rendered only: the real photos are too far apart), frames/s of the whole stream (client side, first
frame sent to last result), and for tracking the tracks lost (by reason), the objects re-found by a later
detection, and the share of object-frames without a live track (after the object's first box; worst object
in brackets). The server is started here (bundled model unless ``--checkpoint``) on free localhost ports
under ``nice``; with ``--server HOST:PORT`` a running one is used instead. The speed of a shared machine
drifts within minutes, so ``--speed-repeat N`` (default 3) then runs per-frame and one-step tracking on the
rendered sequence N times more, alternating, and prints each one's frames/s and their medians. Prints
markdown tables; ``--json`` writes the rows.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MIN_VISIB = 0.1


@dataclass
class Target:
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    bbox: list[float]


@dataclass
class SeqFrame:
    key: str  # scene/im id
    image: bytes
    K: np.ndarray
    targets: list[Target]
    T_w2c: np.ndarray | None = None  # the camera pose (rendered sequences), for the world-frame jitter


@dataclass
class Run:
    name: str
    results: list = field(default_factory=list)  # StreamResult per frame
    seconds: float = 0.0


# ------------------------------------------------------------------------------------------- sequences
def load_scene(scene_dir: Path, limit: int | None = None) -> list[SeqFrame]:
    gt = json.loads((scene_dir / "scene_gt.json").read_text())
    info = json.loads((scene_dir / "scene_gt_info.json").read_text())
    cams = json.loads((scene_dir / "scene_camera.json").read_text())
    rgb = {p.stem: p for p in (scene_dir / "rgb").iterdir()}
    out = []
    for k in sorted(gt, key=int)[:limit]:
        targets = [
            Target(g["obj_id"], np.reshape(g["cam_R_m2c"], (3, 3)), np.asarray(g["cam_t_m2c"], np.float64),
                   [float(v) for v in i["bbox_visib"]])
            for g, i in zip(gt[k], info[k]) if i.get("visib_fract", 1.0) >= MIN_VISIB and i["bbox_visib"][2] > 0
        ]
        c = cams[k]
        T = None
        if "cam_R_w2c" in c:
            T = np.eye(4)
            T[:3, :3] = np.reshape(c["cam_R_w2c"], (3, 3))
            T[:3, 3] = c["cam_t_w2c"]
        out.append(SeqFrame(f"{scene_dir.name}/{int(k)}", rgb[f"{int(k):06d}"].read_bytes(),
                            np.reshape(c["cam_K"], (3, 3)), targets, T))
    return out


def load_real(lmo: Path) -> list[SeqFrame]:
    """real-dev + real-val, every scene, ordered by image id."""
    frames = []
    for split in ("real-dev", "real-val"):
        for scene in sorted(p for p in (lmo / split).iterdir() if (p / "scene_gt.json").is_file()):
            for f in load_scene(scene):
                f.T_w2c = None
                frames.append((int(f.key.split("/")[1]), split, f))
    return [f for _, _, f in sorted(frames, key=lambda x: (x[0], x[1]))]


def scene_dir_of(seq: Path) -> Path:
    if (seq / "scene_gt.json").is_file():
        return seq
    scenes = sorted(p for p in seq.iterdir() if (p / "scene_gt.json").is_file())
    if not scenes:
        raise SystemExit(f"bench_tracking: no BOP scene in {seq}")
    return scenes[0]


# ------------------------------------------------------------------------------------------- server
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _steps(n: int) -> str:
    return f"{n} it" if n >= 0 else "server's it"


def start_server(checkpoint: str | None, nice: int, flags: list[str] = ()) -> tuple[subprocess.Popen, str]:
    from crt6d.client import GrpcClient

    gp = _free_port()
    cmd = ["nice", "-n", str(nice), sys.executable, "-m", "crt6d.client.cli", "serve", "--host", "127.0.0.1",
           "--http-port", str(_free_port()), "--grpc-port", str(gp), "--log-level", "warning", *flags]
    if checkpoint:
        cmd += ["--checkpoint", checkpoint]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    target = f"127.0.0.1:{gp}"
    deadline = time.monotonic() + 300
    with GrpcClient(target) as c:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited: {proc.stderr.read()}")
            if c.ready(timeout=1.0):
                return proc, target
            time.sleep(0.5)
    proc.kill()
    raise RuntimeError("server did not become ready")


def stop_server(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()


# ------------------------------------------------------------------------------------------- runs
def stream_run(target: str, name: str, frames: list[SeqFrame], track: bool, box_every: int | None,
               iterations: int | None, min_confidence: float | None = None, from_truth: bool = False) -> Run:
    """One stream over ``frames``: boxes on every frame (``box_every`` None) or every ``box_every``-th;
    ``from_truth``: the first frame's detections carry their true pose as ``initial_pose``."""
    from crt6d.client import Camera, Detection, EstimateRequest, GrpcClient, Options, RigidPose

    opts = Options(iterations=iterations if track and iterations is not None and iterations >= 0 else None,
                   track=track, track_min_confidence=min_confidence)

    def requests():
        for i, f in enumerate(frames):
            boxes = box_every is None or i % box_every == 0
            dets = tuple(Detection(t.obj_id, t.bbox, initial_pose=RigidPose(t.R, t.t) if from_truth and i == 0
                                   else None) for t in f.targets) if boxes else ()
            yield EstimateRequest(image=f.image, camera=Camera(f.K), detections=dets, options=opts,
                                  request_id=f.key, frame_id=i + 1)

    run = Run(name)
    with GrpcClient(target, timeout=None) as c:
        t0 = time.perf_counter()
        for r in c.stream(requests(), timeout=None, mode="in_order"):
            run.results.append(r)
        run.seconds = time.perf_counter() - t0
    errors = [r for r in run.results if not r.ok]
    if errors:
        print(f"  {name}: {len(errors)} frames failed, first: {errors[0].error}", file=sys.stderr)
    return run


def _pose_for(resp, obj_id: int):
    """The pose of ``obj_id`` (several: the newest track's, or the first untracked one)."""
    cands = [p for p in resp.poses if p.obj_id == obj_id]
    if not cands:
        return None
    return max(cands, key=lambda p: p.track_id)


def score(run: Run, frames: list[SeqFrame], objs: dict, track: bool) -> dict:
    from crt6d.model.eval.metrics import add_s_auto

    hits, n = 0, 0
    world: dict[int, list[tuple[int, np.ndarray | None]]] = {}  # obj -> (frame, estimated model->world)
    lost: dict[str, int] = {}
    first_track: dict[int, int] = {}  # obj -> first frame it had a track
    missing: dict[int, list[int]] = {}  # obj -> [frames without a live track, frames since its first track]
    track_ids: dict[int, list[int]] = {}  # obj -> its track ids in order
    conf: dict[bool, list[float]] = {True: [], False: []}  # confidences of the scored poses, right / wrong
    for i, (f, r) in enumerate(zip(frames, run.results)):
        resp = r.response if r.ok else None
        ended = {x.track_id for x in resp.lost_tracks} if resp is not None else set()
        if resp is not None:
            for x in resp.lost_tracks:
                lost[x.reason] = lost.get(x.reason, 0) + 1
            for q in resp.poses:
                ids = track_ids.setdefault(q.obj_id, [])
                if q.track_id and q.track_id not in ids:
                    ids.append(q.track_id)
        for tg in f.targets:
            o = objs[tg.obj_id]
            n += 1
            p = _pose_for(resp, tg.obj_id) if resp is not None else None
            if p is not None:
                hit = add_s_auto(p.R, p.t, tg.R, tg.t, o.points, o.symmetric) < 0.1 * o.diameter
                hits += int(hit)
                if p.confidence is not None:
                    conf[bool(hit)].append(p.confidence)
            if track:
                if p is not None and p.track_id:
                    first_track.setdefault(tg.obj_id, i)
                if tg.obj_id in first_track:
                    alive = p is not None and p.track_id > 0 and p.track_id not in ended
                    m = missing.setdefault(tg.obj_id, [0, 0])
                    m[0] += int(not alive)
                    m[1] += 1
            if f.T_w2c is not None:
                T = None
                if p is not None:
                    T_c = np.eye(4)
                    T_c[:3, :3], T_c[:3, 3] = p.R, p.t
                    T = np.linalg.inv(f.T_w2c) @ T_c
                world.setdefault(tg.obj_id, []).append((i, T))
    jit = []
    for oid, seq in world.items():
        o = objs[oid]
        for (i0, a), (i1, b) in zip(seq, seq[1:]):
            if a is None or b is None or i1 != i0 + 1:
                continue
            # mean displacement of the model points between consecutive world poses (ADD-S style if symmetric)
            jit.append(add_s_auto(b[:3, :3], b[:3, 3], a[:3, :3], a[:3, 3], o.points, o.symmetric) / o.diameter)
    frames_n = len(run.results)
    out = {
        "run": run.name, "frames": frames_n, "targets": n, "add01": hits / max(1, n),
        "jitter_pct_d": 100 * float(np.median(jit)) if jit else None,
        "fps": frames_n / run.seconds if run.seconds else None,
        "errors": sum(not r.ok for r in run.results),
        # the server's view, median per frame: arrival to answer, and the model time of the frame's batches
        "server_total_ms": float(np.median([r.response.timing.total_ms for r in run.results if r.ok] or [np.nan])),
        "server_compute_ms": float(np.median([r.response.timing.compute_ms for r in run.results if r.ok] or [np.nan])),
        "crops_per_frame": float(np.mean([len(r.response.poses) for r in run.results if r.ok] or [np.nan])),
        # the verification head's confidence of the scored poses (None without a head): medians, right / wrong
        "confidence_right": float(np.median(conf[True])) if conf[True] else None,
        "confidence_wrong": float(np.median(conf[False])) if conf[False] else None,
    }
    if track:
        total = sum(t for _, t in missing.values())
        out.update(lost=lost, lost_total=sum(lost.values()),
                   refound=sum(max(0, len(v) - 1) for v in track_ids.values()),
                   untracked=sum(m for m, _ in missing.values()) / max(1, total),
                   untracked_worst=max((m / t for m, t in missing.values() if t), default=0.0))
    return out


def fmt_row(seq: str, s: dict) -> str:
    jit = f"{s['jitter_pct_d']:.2f} %" if s["jitter_pct_d"] is not None else "-"
    if "lost" in s:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(s["lost"].items())) or "none"
        tracks = (f"{s['lost_total']} lost ({reasons}), {s['refound']} re-found; untracked "
                  f"{100 * s['untracked']:.1f} % (worst {100 * s['untracked_worst']:.1f} %)")
    else:
        tracks = "-"
    return (f"| {seq} | {s['run']} | {s['frames']} | {s['targets']} | {100 * s['add01']:.1f} % | {jit} | "
            f"{s['fps']:.2f} | {tracks} |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", type=Path, default=ROOT / "data" / "track_seq", help="crt6d synth --trajectory output")
    p.add_argument("--frames", type=int, default=300, help="frames of the rendered sequence (default 300)")
    p.add_argument("--lmo", type=Path, default=ROOT.parent / "shared" / "lmo",
                   help="LM-O folder with real-dev, real-val and models_eval (skipped when absent)")
    p.add_argument("--real-box-every", type=int, default=10, help="real sequence: boxes on every N-th frame")
    p.add_argument("--real-frames", type=int, help="only the first N real frames (default: all 50)")
    p.add_argument("--iterations", type=int, nargs="+", default=[1, 3],
                   help="options.iterations of the tracking frames (every crop of them); -1: unset, so tracked poses "
                        "run the server's --track-iterations and detections and refreshes all iterations")
    p.add_argument("--min-confidence", type=float, nargs="*", default=[],
                   help="also track (1 step) with options.track_min_confidence C, for each C given")
    p.add_argument("--smoothing", type=float, nargs="*", default=[],
                   help="also track (1 step) on a server started with --track-smoothing A, for each A given")
    p.add_argument("--from-truth", action="store_true",
                   help="also track (each --iterations value, boxes on the first frame) from the true poses of the "
                        "first frame (its detections' initial_pose): how long a right start stays right")
    p.add_argument("--checkpoint", help="checkpoint to serve (default: the bundled model)")
    p.add_argument("--server", help="use this running gRPC server (host:port) instead of starting one")
    p.add_argument("--nice", type=int, default=10, help="niceness of the started server (default 10)")
    p.add_argument("--speed-repeat", type=int, default=3,
                   help="then alternate per-frame and 1-step tracking this many times for frames/s (0 = skip)")
    p.add_argument("--server-flags", default="",
                   help="more flags for every started server, one string (e.g. \"--track-motion none\")")
    p.add_argument("--json", type=Path, help="write the rows here")
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a started server is stopped on the way out

    from crt6d.model.eval.run import objects_from_bop_models

    seqs: list[tuple[str, list[SeqFrame], int | None]] = []
    if args.seq.exists():
        seqs.append(("rendered", load_scene(scene_dir_of(args.seq), args.frames), None))
    else:
        print(f"bench_tracking: no rendered sequence at {args.seq} (crt6d synth --trajectory makes one)",
              file=sys.stderr)
    if (args.lmo / "real-dev").is_dir() and args.real_frames != 0:
        seqs.append(("real-dev + real-val", load_real(args.lmo)[:args.real_frames], args.real_box_every))
    if not seqs:
        raise SystemExit("bench_tracking: no sequence to run")
    models = args.lmo / "models_eval" if (args.lmo / "models_eval").is_dir() else args.lmo / "models"
    if not models.is_dir():
        models = (args.seq / "models") if (args.seq / "models").is_dir() else args.seq.parent / "models"
    obj_ids = sorted({t.obj_id for _, fr, _ in seqs for f in fr for t in f.targets})
    objs = objects_from_bop_models(models, obj_ids)

    # the default server, then one per --smoothing value (its tracked runs only)
    servers = [(None, [])] + [(a, ["--track-smoothing", str(a)]) for a in args.smoothing]
    extra = args.server_flags.split()
    rows = []
    for smoothing, flags in servers:
        proc = None
        target = args.server
        if target is None or smoothing is not None:
            proc, target = start_server(args.checkpoint, args.nice, [*extra, *flags])
        try:
            for seq_name, frames, real_every in seqs:
                n_obj = max(len(f.targets) for f in frames)
                print(f"{seq_name}: {len(frames)} frames, up to {n_obj} objects a frame", file=sys.stderr)
                every = real_every if real_every is not None else len(frames) + 1
                box_note = "first frame" if real_every is None else f"every {real_every}th frame"
                if smoothing is None:
                    plan = [("per-frame, boxes every frame", False, None, None, None)]
                    plan += [(f"track {_steps(n)}, boxes {box_note}", True, every, n, None) for n in args.iterations]
                    plan += [(f"track 1 it, min conf {c:g}, boxes {box_note}", True, every, 1, c)
                             for c in args.min_confidence]
                else:
                    plan = [(f"track 1 it, smoothing {smoothing:g}, boxes {box_note}", True, every, 1, None)]
                plan = [(*x, False) for x in plan]
                if args.from_truth and smoothing is None:
                    plan += [(f"track {_steps(n)} from the true first poses, boxes {box_note}", True, every, n, None,
                              True) for n in args.iterations]
                for name, track, box_every, it, min_conf, from_truth in plan:
                    t0 = time.perf_counter()
                    run = stream_run(target, name, frames, track, box_every, it, min_conf, from_truth)
                    s = score(run, frames, objs, track)
                    s["sequence"] = seq_name
                    rows.append(s)
                    print(f"  {name}: {time.perf_counter() - t0:.0f} s  {fmt_row(seq_name, s)}", file=sys.stderr)
        finally:
            if proc is not None:
                stop_server(proc)
    rows.sort(key=lambda s: [q for q, _, _ in seqs].index(s["sequence"]))
    speed: dict[str, list[float]] = {}
    if args.speed_repeat > 0 and seqs[0][2] is None:  # the rendered sequence
        _, frames, _ = seqs[0]
        proc, target = (None, args.server) if args.server else start_server(args.checkpoint, args.nice, extra)
        try:
            for _ in range(args.speed_repeat):
                for name, track in (("per-frame, boxes every frame", False), ("track 1 it, boxes first frame", True)):
                    every = len(frames) + 1 if track else None
                    run = stream_run(target, name, frames, track, every, 1 if track else None)
                    speed.setdefault(name, []).append(len(run.results) / run.seconds)
                    print(f"  speed {name}: {speed[name][-1]:.2f} frames/s", file=sys.stderr)
        finally:
            if proc is not None:
                stop_server(proc)
    print(f"\n{time.strftime('%Y-%m-%d')}, {platform.machine()} {os.cpu_count()} cores, server "
          f"{'bundled model' if not args.checkpoint else args.checkpoint}\n")
    print("| sequence | run | frames | targets | ADD(-S)@0.1d | jitter (median, % of d) | frames/s | tracks |")
    print("|---|---|---|---|---|---|---|---|")
    for s in rows:
        print(fmt_row(s["sequence"], s))
    if speed:
        print(f"\nframes/s on the rendered sequence ({len(seqs[0][1])} frames), runs alternating:\n")
        print("| run | frames/s, each run | median |")
        print("|---|---|---|")
        for name, v in speed.items():
            print(f"| {name} | {', '.join(f'{x:.2f}' for x in v)} | {float(np.median(v)):.2f} |")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "speed": speed}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
