"""Tracking on a gRPC stream (``options.track``): boxes once, poses every frame (docs/tracking.md).

A :class:`TrackSet` belongs to one ``StreamEstimate`` call and dies with it. It holds at most
``stream_max_tracks`` tracks, one per object instance: the last pose, confidence, box and score. A
tracking frame (``options.track`` true) is estimated by :func:`run_tracked`:

1. the image is decoded at once (overlapping the previous frame's model work);
2. the frame waits for its turn: tracking frames of a stream update the tracks strictly in frame order
   (:class:`FrameTurn`; a frame that fails or is cancelled passes its turn on only after the frame
   before it is done);
3. the plan (:meth:`TrackSet.plan`, pure): each detection of the frame is matched to a live track of
   the same object by box overlap (greedy, IoU of the detection box and the track's box projected with
   this frame's K, at least :data:`MATCH_IOU`); a matched track goes on under its id, its pose by the
   ``track_on_detection`` setting: refined from its last pose in the detection's box (``continue``),
   estimated afresh from the coarse head (``reanchor``), or both and the more confident pose stays
   (``best``, the default; ``continue`` without a verification head). A detection with its own
   ``initial_pose`` starts from that. An unmatched detection starts a new track. A frame's detections of an object stand for every instance of it in view: the
   object's tracks that none of them matched end (``superseded``). Every other live track is refined from
   its last pose (the ``initial_pose`` path) in the box of its model projected with that pose, unless
   that box has left the image; with ``track_refresh`` N (and a verification head) every N-th frame
   of a track also runs a fresh estimate in that box, and the more confident pose stays;
4. the crops run in groups that batch together: detections (and, with ``best``, their tracks'
   continuations) with ``options.iterations`` (default all), tracked poses with ``options.iterations``
   or, unset, the server's ``track_iterations``;
5. the update (:meth:`TrackSet.commit`) moves each tracked pose ``track_smoothing`` of the way from its
   last pose to the refined one (:meth:`TrackSet.smooth`; 1, the default, takes the refined pose),
   applies the rules below, numbers new tracks (ids > 0, never reused within a stream)
   and returns the poses (detections first, in request order, then one per other live track by id),
   each with its ``track_id``, and ``lost_tracks``.

Only a frame that succeeds changes the tracks: a frame with an error (bad input, a full queue, a
deadline) is reported in-band and leaves every track as it was; a frame that the ``latest`` stream mode
drops never runs, so it advances no track (its detections are dropped with it).

A track ends (``LostTrack.reason``) when, after this frame's estimate,

* ``low_confidence``: the pose has a confidence (a checkpoint with a verification head) below
  ``options.track_min_confidence`` (default ``--track-min-confidence``), or the pose went to
  ``rejected`` (``options.min_confidence``);
* ``left_image``: less than :data:`MIN_INSIDE` of its projected box lies inside the image (checked
  before the frame runs too: such a track gets no crop);
* ``implausible``: the pose fails the sanity rule: depth below 1 mm or non-finite, a projected box
  smaller than :data:`MIN_BOX_PX` or larger than :data:`MAX_BOX_IMAGES` image sizes, or a tracked
  (not re-detected) pose that moved more than :data:`MAX_JUMP_DIAMETERS` object diameters in one frame;
* ``superseded``: the frame has detections of its object and none of them matched it (see 3.; a caller
  that adds one new instance of an object already tracked sends the tracked instances' boxes too);
* ``duplicate``: another track of the same object overlaps it by :data:`DUPLICATE_IOU` or more and was
  confirmed by a detection more recently;
* ``evicted``: the stream holds ``stream_max_tracks`` tracks and a new detection needs one: the track that
  a detection confirmed longest ago (not in this frame) makes room. When every track was confirmed in this
  frame, the new detection's pose comes back without a track (``track_id`` 0) and with a warning.

Without a confidence (checkpoints without the head, such as the tiny test models) only the box and
sanity rules apply. The frame's pose of an ended track is still returned; the object's next
detection starts a new track.
"""

from __future__ import annotations

import asyncio
import copy
import dataclasses
import time

import cv2
import numpy as np

from crt6d.service.errors import DeadlineExceeded, NonFinitePose
from crt6d.service.images import decode_image
from crt6d.service.motion import (FlowPoints, FlowSettings, Motion, occluder_masks, projected_box, propagate_pose,
                                  rotation_angle_deg, structure_map, to_gray)
from crt6d.service.schemas import DetectionInput, EstimateResult, ImageInput, LostTrack, PoseResult, Timing

#: a detection continues a track of its object when their boxes overlap by at least this IoU
MATCH_IOU = 0.2
#: a track ends when less than this share of its projected box lies inside the image
MIN_INSIDE = 0.25
#: sanity: a projected box side below this (px) or above this many image sizes ends a track
MIN_BOX_PX = 2.0
MAX_BOX_IMAGES = 4.0
#: sanity: a tracked pose that moved more than this many diameters in one frame ends its track
MAX_JUMP_DIAMETERS = 1.0
#: two tracks of one object whose boxes overlap this much are one instance: the older confirmation ends
DUPLICATE_IOU = 0.5
#: model points projected for a track's box (a subsample of the object set's points)
BOX_POINTS = 256

REASONS = ("low_confidence", "left_image", "implausible", "superseded", "duplicate", "evicted")


# ------------------------------------------------------------------------------------------ geometry
def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two [x, y, w, h] boxes."""
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else 0.0


def inside_fraction(box: np.ndarray, width: int, height: int) -> float:
    """Share of the box's area inside the image (pixel centres at integers: the image spans
    [-0.5, W - 0.5] x [-0.5, H - 0.5])."""
    x0, y0 = max(box[0], -0.5), max(box[1], -0.5)
    x1, y1 = min(box[0] + box[2], width - 0.5), min(box[1] + box[3], height - 0.5)
    area = box[2] * box[3]
    return float(max(0.0, x1 - x0) * max(0.0, y1 - y0) / area) if area > 0 else 0.0


def interpolate_rotation(Ra: np.ndarray, Rb: np.ndarray, w: float) -> np.ndarray:
    """The rotation ``w`` of the way from ``Ra`` to ``Rb`` along the geodesic (``w`` in [0, 1])."""
    rv, _ = cv2.Rodrigues(np.ascontiguousarray(Ra.T @ Rb))
    step, _ = cv2.Rodrigues(rv * w)
    return Ra @ step


# ---------------------------------------------------------------------------------------------- tracks
@dataclasses.dataclass
class Track:
    track_id: int
    obj_idx: int  # index into the model's object set
    obj_id: int
    R: np.ndarray  # [3,3] last pose, model -> camera
    t: np.ndarray  # [3] mm
    box: np.ndarray  # [4] the model's projected box at the last pose
    score: float  # the score of the detection that started or last confirmed it
    confidence: float | None
    frames: int = 1  # frames it has a pose in
    since_detection: int = 0  # frames since a detection last confirmed it
    since_fresh: int = 0  # frames since its pose last came from a fresh estimate (a detection or a refresh)
    flow_points: FlowPoints | None = None  # the motion model's followed points (None: seed them from the pose)


@dataclasses.dataclass
class PlannedCrop:
    obj_idx: int
    bbox: np.ndarray  # [4] the crop's box: the detection's, or the track's projected box
    score: float
    det_index: int | None  # index of the frame's detection; None: a tracked pose (no detection)
    track: Track | None  # the track it continues (matched or tracked); None: a new detection
    init: object | None = None  # ValidPose of the start (tracked: the last pose; a detection: its initial_pose)
    motion: Motion | None = None  # the motion model's prediction this start came from


@dataclasses.dataclass
class Plan:
    detections: list[PlannedCrop]  # one per detection of the frame, in request order
    tracked: list[PlannedCrop]  # live tracks without a detection, by track id
    left: list[Track]  # tracks whose projected box left the image before the frame ran
    superseded: list[Track] = dataclasses.field(default_factory=list)  # unmatched, their object re-detected
    #: ``best``: a matched detection's second hypothesis, (its index in ``detections``, the crop: its
    #: track's last pose in the detection's box)
    alternates: list[tuple[int, PlannedCrop]] = dataclasses.field(default_factory=list)
    #: ``track_refresh``: a fresh estimate beside a tracked pose, (its index in ``tracked``, the crop)
    refresh: list[tuple[int, PlannedCrop]] = dataclasses.field(default_factory=list)


class FrameTurn:
    """One tracking frame's place in its stream's order: :meth:`wait` returns when the tracking frame
    before it is done; :meth:`release` passes the turn on (once that one is done too)."""

    def __init__(self, prev: asyncio.Future | None, mine: asyncio.Future) -> None:
        self._prev, self._mine = prev, mine

    async def wait(self) -> None:
        if self._prev is not None and not self._prev.done():
            await asyncio.wait({self._prev})  # never cancels the previous frame's future

    def release(self) -> None:
        prev, mine = self._prev, self._mine
        self._prev = None
        if mine.done():
            return
        if prev is None or prev.done():
            mine.set_result(None)
        else:  # an early failure: the next frame still waits for the one before this
            prev.add_done_callback(lambda _: mine.done() or mine.set_result(None))


class TrackSet:
    """The tracks of one stream (see the module docstring). ``objects``: the model's object set;
    ``metrics``: ServiceMetrics (tracks gauge, lost counter) or None."""

    def __init__(self, objects, max_tracks: int, metrics=None, smoothing: float = 1.0,
                 on_detection: str = "continue", refresh: int = 0, motion: str = "none") -> None:
        if on_detection not in ("continue", "reanchor", "best"):
            raise ValueError(f"on_detection must be continue, reanchor or best, got {on_detection!r}")
        if motion not in ("flow", "none"):
            raise ValueError(f"motion must be flow or none, got {motion!r}")
        self.objects = objects
        self.max_tracks = int(max_tracks)
        self.metrics = metrics
        self.smoothing = float(smoothing)
        self.on_detection = on_detection
        self.refresh = int(refresh)
        self.motion = motion
        self.flow = FlowSettings()
        #: the last committed tracking frame, grey, and its K (the motion model's previous frame)
        self.prev_gray: np.ndarray | None = None
        self.prev_K: np.ndarray | None = None
        self.tracks: dict[int, Track] = {}
        self.next_id = 1
        self._tail: asyncio.Future | None = None
        self._points: dict[int, np.ndarray] = {}

    @classmethod
    def for_service(cls, service) -> "TrackSet":
        cfg = service.config
        mode, refresh = cfg.track_on_detection, cfg.track_refresh
        if not service.engine.info.confidence:  # no confidence to choose by
            mode, refresh = ("continue" if mode == "best" else mode), 0
        return cls(service.engine.objects, cfg.stream_max_tracks, service.metrics, cfg.track_smoothing, mode,
                   refresh, cfg.track_motion)

    def turn(self) -> FrameTurn:
        """The next tracking frame's turn (call in frame order, before the frame starts)."""
        mine = asyncio.get_running_loop().create_future()
        turn = FrameTurn(self._tail, mine)
        self._tail = mine
        return turn

    def close(self) -> None:
        """The stream ended: its tracks go."""
        if self.metrics is not None and self.tracks:
            self.metrics.tracks.dec(len(self.tracks))
        self.tracks.clear()
        self._tail = None
        self.prev_gray = self.prev_K = None

    def points(self, obj_idx: int) -> np.ndarray:
        if obj_idx not in self._points:
            pts = np.asarray(self.objects.model_points[obj_idx], np.float64)
            step = max(1, len(pts) // BOX_POINTS)
            self._points[obj_idx] = pts[::step]
        return self._points[obj_idx]

    def box_of(self, obj_idx: int, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray | None:
        return projected_box(self.points(obj_idx), R, t, K)

    # ----------------------------------------------------------------------------------------- motion
    def predict(self, gray: np.ndarray, K: np.ndarray) -> dict[int, Motion]:
        """The live tracks' poses carried from the previous tracking frame into this one (``gray`` [H,W]
        uint8, ``K`` its intrinsics) by :func:`crt6d.service.motion.propagate_pose`, each track's model
        masked where another track lies in front of it, following the points the track kept. -> {track id:
        Motion} for the tracks whose motion was found (changes nothing; empty with ``motion`` none or
        without a previous frame)."""
        if self.motion != "flow" or self.prev_gray is None or not self.tracks:
            return {}
        if self.prev_gray.shape != gray.shape:
            return {}
        h, w = gray.shape
        live = list(self.tracks.values())
        pts = [np.asarray(self.objects.model_points[tr.obj_idx], np.float64) for tr in live]
        occ = occluder_masks(pts, [(tr.R, tr.t) for tr in live], self.prev_K, w, h)
        out = {}
        eig = None
        for tr, p, o in zip(live, pts, occ):
            if eig is None and (tr.flow_points is None or len(tr.flow_points.uv) < self.flow.reseed_below):
                eig = structure_map(self.prev_gray)  # once per frame, for every track that seeds points
            try:
                m = propagate_pose(self.prev_gray, gray, self.prev_K, K, p, tr.R, tr.t,
                                   float(self.objects.diameters[tr.obj_idx]), self.flow, occluders=o,
                                   followed=tr.flow_points, structure=eig)
            except (cv2.error, ValueError, np.linalg.LinAlgError):  # a degenerate frame: this track has no motion
                m = None
            if m is not None:
                out[tr.track_id] = m
        return out

    def grey_and_predict(self, image: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, dict[int, Motion]]:
        """The frame's grey image and :meth:`predict` on it (one trip to a worker thread)."""
        gray = to_gray(image)
        return gray, self.predict(gray, K)

    # ------------------------------------------------------------------------------------------- plan
    def plan(self, parsed, K: np.ndarray, width: int, height: int,
             predicted: dict[int, Motion] | None = None) -> Plan:
        """Match the frame's detections to the tracks and list the crops to run (changes nothing).
        ``predicted``: poses carried into this frame by the motion model (:meth:`predict`); a track
        without one starts from its last pose."""
        from crt6d.service.core import ValidPose  # noqa: PLC0415 - core imports this module

        predicted = predicted or {}
        start = {tid: (predicted[tid].R, predicted[tid].t) if tid in predicted else (tr.R, tr.t)
                 for tid, tr in self.tracks.items()}
        boxes_now: dict[int, np.ndarray | None] = {
            tid: self.box_of(tr.obj_idx, *start[tid], K) for tid, tr in self.tracks.items()
        }
        pairs = []
        for i, (oi, b) in enumerate(zip(parsed.obj_idx, parsed.bboxes)):
            for tid, tr in self.tracks.items():
                tb = boxes_now[tid]
                if tr.obj_idx == oi and tb is not None:
                    o = iou(b, tb)
                    if o >= MATCH_IOU:
                        pairs.append((-o, i, tid))
        matched: dict[int, int] = {}  # detection -> track id
        taken: set[int] = set()
        for _, i, tid in sorted(pairs):
            if i not in matched and tid not in taken:
                matched[i], taken = tid, taken | {tid}
        dets, alternates = [], []
        for i in range(len(parsed.obj_idx)):
            tr = self.tracks.get(matched.get(i, -1))
            crop = PlannedCrop(obj_idx=parsed.obj_idx[i], bbox=np.asarray(parsed.bboxes[i], np.float64),
                               score=parsed.scores[i], det_index=i, track=tr, init=parsed.init[i])
            if tr is not None and crop.init is None and self.on_detection != "reanchor":
                last = ValidPose(*start[tr.track_id], None)
                if self.on_detection == "continue":
                    crop.init = last
                else:  # best: the coarse estimate here, the continuation beside it
                    alternates.append((i, dataclasses.replace(crop, init=last)))
            dets.append(crop)
        tracked, left, superseded, refresh = [], [], [], []
        detected_objects = set(parsed.obj_idx)
        for tid in sorted(self.tracks):
            if tid in taken:
                continue
            tr, box = self.tracks[tid], boxes_now[tid]
            if tr.obj_idx in detected_objects:
                superseded.append(tr)
                continue
            if box is None or inside_fraction(box, width, height) < MIN_INSIDE:
                left.append(tr)
                continue
            crop = PlannedCrop(obj_idx=tr.obj_idx, bbox=box, score=tr.score, det_index=None, track=tr,
                               init=ValidPose(*start[tid], None), motion=predicted.get(tid))
            if self.refresh > 0 and tr.since_fresh + 1 >= self.refresh:
                refresh.append((len(tracked), dataclasses.replace(crop, init=None)))
            tracked.append(crop)
        return Plan(dets, tracked, left, superseded, alternates, refresh)

    # ----------------------------------------------------------------------------------------- commit
    def _check(self, crop: PlannedCrop, pose: PoseResult | None, K, width: int, height: int,
               min_confidence: float) -> tuple[str | None, np.ndarray | None]:
        """(reason the track ends or None, the pose's projected box)."""
        if pose is None:
            return "low_confidence", None
        R = np.asarray(pose.R, np.float64).reshape(3, 3)
        t = np.asarray(pose.t, np.float64)
        box = self.box_of(crop.obj_idx, R, t, K) if np.all(np.isfinite(t)) and np.all(np.isfinite(R)) else None
        conf = getattr(pose, "confidence", None)
        if conf is not None and conf < min_confidence:
            return "low_confidence", box
        if box is None or t[2] < 1.0:
            return "implausible", box
        side = max(box[2], box[3])
        if min(box[2], box[3]) < MIN_BOX_PX or side > MAX_BOX_IMAGES * max(width, height):
            return "implausible", box
        if crop.det_index is None and crop.track is not None:
            diameter = float(self.objects.diameters[crop.obj_idx])
            ref = crop.track.t if crop.init is None else np.asarray(crop.init.t, np.float64)
            if np.linalg.norm(t - ref) > MAX_JUMP_DIAMETERS * diameter:
                return "implausible", box
        if inside_fraction(box, width, height) < MIN_INSIDE:
            return "left_image", box
        return None, box

    def smooth(self, crop: PlannedCrop, pose: PoseResult) -> None:
        """A tracked pose in place: ``smoothing`` of the way from the crop's start (the track's last pose,
        or the motion model's prediction of it) to the refined one (rotation along the geodesic), which
        damps the refiner's frame-to-frame noise."""
        a = self.smoothing
        start_R, start_t = np.asarray(crop.init.R, np.float64), np.asarray(crop.init.t, np.float64)
        R = np.asarray(pose.R, np.float64).reshape(3, 3)
        t = np.asarray(pose.t, np.float64)
        if a >= 1.0 or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            return  # (the sanity rule ends a non-finite one)
        pose.R = interpolate_rotation(start_R, R, a).reshape(9).tolist()
        pose.t = ((1.0 - a) * start_t + a * t).tolist()

    def commit(self, plan: Plan, det_poses: list[PoseResult | None], track_poses: list[PoseResult | None],
               K: np.ndarray, width: int, height: int,
               min_confidence: float, fresh: set[int] = frozenset()) -> tuple[list[PoseResult], list[LostTrack]]:
        """Apply one frame's estimates (``None``: the pose went to ``rejected``; ``fresh``: indices of
        ``track_poses`` that are a refresh's fresh estimate). -> (poses in response order, each with its
        track id, and the tracks that ended)."""
        lost: list[LostTrack] = []

        def end(tr: Track, reason: str) -> None:
            if self.tracks.pop(tr.track_id, None) is not None:
                lost.append(LostTrack(track_id=tr.track_id, obj_id=tr.obj_id, reason=reason))
                if self.metrics is not None:
                    self.metrics.tracks.dec()
                    self.metrics.tracks_lost.labels(reason=reason).inc()

        for tr in plan.left:
            end(tr, "left_image")
        for tr in plan.superseded:
            end(tr, "superseded")
        out: list[PoseResult] = []
        detected = {c.track.track_id for c in plan.detections if c.track is not None}  # re-anchored this frame
        for crop, pose in zip(plan.detections, det_poses):
            reason, box = self._check(crop, pose, K, width, height, min_confidence)
            tr = crop.track
            if tr is None:  # a new object instance
                if pose is None:  # rejected (options.min_confidence): no track to start
                    continue
                if len(self.tracks) >= self.max_tracks:  # make room: the longest-unconfirmed other track
                    stale = [t for t in self.tracks.values() if t.track_id not in detected and t.since_detection > 0]
                    if stale:
                        end(max(stale, key=lambda t: (t.since_detection, -t.track_id)), "evicted")
                if len(self.tracks) >= self.max_tracks:
                    pose.warnings = [*(pose.warnings or []), f"not tracked: the stream holds its limit of "
                                     f"{self.max_tracks} tracks (server setting stream_max_tracks)"]
                    out.append(pose)
                    continue
                tr = Track(self.next_id, crop.obj_idx, int(self.objects.obj_ids[crop.obj_idx]), np.eye(3),
                           np.zeros(3), crop.bbox, crop.score, None, frames=0)
                self.next_id += 1
                self.tracks[tr.track_id] = tr
                if self.metrics is not None:
                    self.metrics.tracks.inc()
            self._apply(tr, pose, box, crop.score, detection=True)
            detected.add(tr.track_id)  # (a new track)
            if pose is not None:
                pose.track_id = tr.track_id
                out.append(pose)
            if reason is not None:
                end(tr, reason)
        refreshed = {k for k, _ in plan.refresh}
        for k, (crop, pose) in enumerate(zip(plan.tracked, track_poses)):
            tr = crop.track
            if pose is not None and k not in fresh:
                self.smooth(crop, pose)
            reason, box = self._check(crop, pose, K, width, height, min_confidence)
            if pose is not None:
                pose.track_id = tr.track_id
                if hasattr(pose, "detection"):
                    pose.detection = 0  # no detection of this frame: the track id names it
                out.append(pose)
            if tr.track_id not in self.tracks:  # evicted for a new detection of this frame
                continue
            self._apply(tr, pose, box, tr.score, detection=False)
            if k in refreshed:
                tr.since_fresh = 0  # a refresh ran (whichever pose stayed)
            tr.flow_points = self._kept_points(crop, pose, k in fresh)
            if reason is not None:
                end(tr, reason)
        # one instance, two tracks: the one a detection confirmed more recently stays
        live = sorted(self.tracks.values(), key=lambda tr: (tr.since_detection, -tr.track_id))
        for i, keep in enumerate(live):
            if keep.track_id not in self.tracks:
                continue
            for other in live[i + 1:]:
                if other.track_id not in self.tracks or other.obj_idx != keep.obj_idx:
                    continue
                if keep.track_id in detected and other.track_id in detected:
                    continue  # two detections of one object in one frame: the caller says two instances
                if iou(keep.box, other.box) >= DUPLICATE_IOU:
                    end(other, "duplicate")
        return out, lost

    @staticmethod
    def _kept_points(crop: PlannedCrop, pose: PoseResult | None, fresh: bool) -> FlowPoints | None:
        """The motion model's points follow on only while the track's pose is the one they gave (a
        refinement step, smoothing or a fresh estimate that moved it by more than 0.1 mm or 0.01 degree
        makes them seed anew from the new pose)."""
        m = crop.motion
        if m is None or m.points is None or pose is None or fresh:
            return None
        R = np.asarray(pose.R, np.float64).reshape(3, 3)
        t = np.asarray(pose.t, np.float64)
        if np.linalg.norm(t - m.t) > 0.1 or rotation_angle_deg(m.R, R) > 0.01:
            return None
        return m.points

    @staticmethod
    def _apply(tr: Track, pose: PoseResult | None, box: np.ndarray | None, score: float, detection: bool) -> None:
        if pose is not None:
            tr.R = np.asarray(pose.R, np.float64).reshape(3, 3)
            tr.t = np.asarray(pose.t, np.float64)
            tr.confidence = getattr(pose, "confidence", None)
        if box is not None:
            tr.box = box
        tr.score = score
        tr.frames += 1
        tr.since_detection = 0 if detection else tr.since_detection + 1
        tr.since_fresh = 0 if detection else tr.since_fresh + 1
        if detection:
            tr.flow_points = None


# ------------------------------------------------------------------------------------- the frame path
def track_min_confidence(options, default: float) -> float:
    from crt6d.service.core import validate_probability  # noqa: PLC0415 - core imports this module

    v = options.track_min_confidence
    return float(default) if v is None else validate_probability(v, "options.track_min_confidence")


def _decode_checked(service, request, parsed) -> np.ndarray:
    """Decode thread: the image, and the frame's detection boxes checked against its size."""
    from crt6d.service.core import check_bbox_in_image  # noqa: PLC0415 - core imports this module

    cfg = service.config
    image = decode_image(request.image, max_bytes=cfg.max_image_bytes, max_pixels=cfg.max_image_pixels)
    h, w = image.shape[:2]
    for i, b in enumerate(parsed.bboxes):
        check_bbox_in_image(b, w, h, f"detections[{i}].bbox")
    return image


async def _run_group(service, request, parsed, crops: list[PlannedCrop], n_iter: int,
                     image_input: ImageInput) -> EstimateResult | None:
    """Run ``crops`` as one request of the core (they batch with everything else)."""
    if not crops:
        return None
    sub = copy.copy(parsed)  # keeps K, deadline and every other per-request setting
    sub.n_iter = n_iter
    sub.obj_idx = [c.obj_idx for c in crops]
    sub.bboxes = np.stack([c.bbox for c in crops])
    sub.scores = [c.score for c in crops]
    sub.init = [c.init for c in crops]
    req = dataclasses.replace(
        request, image=image_input,
        detections=[DetectionInput(obj_id=int(service.engine.objects.obj_ids[c.obj_idx]), bbox=c.bbox.tolist(),
                                   score=c.score) for c in crops],
    )
    reservation = service.batcher.reserve(len(crops))
    try:  # the raw image "decodes" at once; stage metrics count from here, not from the turn's wait
        return await service._decode_and_run(req, request.options, sub, reservation, time.monotonic())
    finally:
        reservation.release()


def keep_more_confident(poses: list[PoseResult | None], seconds: list[tuple[int, PlannedCrop]],
                        second_poses: list[PoseResult | None]) -> set[int]:
    """Two hypotheses of one crop (``best``: a detection's fresh estimate and its track's continuation;
    ``track_refresh``: a tracked pose's continuation and a fresh estimate): where the second's confidence
    is higher, it replaces ``poses[k]`` in place (a tie keeps the first). -> the indices replaced."""
    taken = set()
    for (k, _), new in zip(seconds, second_poses):
        first = poses[k]
        if new is None or new.confidence is None:
            continue
        if first is None or first.confidence is None or new.confidence > first.confidence:
            new.detection = first.detection if first is not None else k
            poses[k] = new
            taken.add(k)
    return taken


def _by_detection(result: EstimateResult | None, n: int) -> list[PoseResult | None]:
    """The group's poses by its crop index (a pose in ``rejected`` is None)."""
    if result is None:
        return [None] * n
    out: list[PoseResult | None] = [None] * n
    rejected = {getattr(r, "detection", -1) for r in getattr(result, "rejected", None) or ()}
    poses = iter(result.poses)
    for i in range(n):
        if i in rejected:
            continue
        out[i] = next(poses, None)
    return out


async def run_tracked(service, request, parsed, turn: FrameTurn, tracks: TrackSet, started: float) -> EstimateResult:
    """One tracking frame (see the module docstring); ``parsed``: the core's validated request."""
    opts = request.options
    cfg = service.config
    min_conf = track_min_confidence(opts, cfg.track_min_confidence)
    n_det = parsed.n_iter
    n_track = parsed.n_iter if opts.iterations is not None else min(cfg.track_iterations, service.max_iterations)
    image = await service.offload(_decode_checked, service, request, parsed)
    decoded = time.monotonic()
    await turn.wait()
    if parsed.deadline is not None and time.monotonic() >= parsed.deadline:
        raise DeadlineExceeded("deadline expired while the stream's previous tracking frame ran")
    h, w = image.shape[:2]
    gray = predicted = None
    if tracks.motion == "flow":
        gray, predicted = await service.offload(tracks.grey_and_predict, image, parsed.K)
    plan = tracks.plan(parsed, parsed.K, w, h, predicted)
    raw = ImageInput(raw_rgb=np.ascontiguousarray(image).reshape(-1), raw_width=w, raw_height=h)
    tasks = [asyncio.ensure_future(_run_group(service, request, parsed, plan.detections, n_det, raw)),
             asyncio.ensure_future(_run_group(service, request, parsed, plan.tracked, n_track, raw)),
             asyncio.ensure_future(_run_group(service, request, parsed, [c for _, c in plan.alternates], n_det,
                                              raw)),
             asyncio.ensure_future(_run_group(service, request, parsed, [c for _, c in plan.refresh], n_det, raw))]
    try:
        await asyncio.wait(tasks)
    finally:
        for task in tasks:
            task.cancel()  # no-op when done; a cancelled frame stops every group
    groups = [task.exception() or task.result() for task in tasks]
    for g in (2, 3):
        if isinstance(groups[g], NonFinitePose):
            groups[g] = None  # a second hypothesis that is not finite loses to the first
    for g, res in enumerate(groups):
        if isinstance(res, BaseException):
            if g == 1 and isinstance(res, NonFinitePose) and res.field.startswith("detections["):
                i = int(res.field[len("detections["):].split("]")[0])
                tr = plan.tracked[i].track
                raise NonFinitePose(f"the model's estimate for track {tr.track_id} (obj_id {tr.obj_id}) is not "
                                    "finite; the tracks are kept", field=f"tracks[{tr.track_id}]") from None
            raise res
    det_res, track_res, alt_res, fresh_res = groups
    det_poses = _by_detection(det_res, len(plan.detections))
    continued = keep_more_confident(det_poses, plan.alternates, _by_detection(alt_res, len(plan.alternates)))
    track_poses = _by_detection(track_res, len(plan.tracked))
    fresh = keep_more_confident(track_poses, plan.refresh, _by_detection(fresh_res, len(plan.refresh)))
    poses, lost = tracks.commit(plan, det_poses, track_poses, parsed.K, w, h, min_conf, fresh)
    if gray is not None:  # the motion model's previous frame: the last one that changed the tracks
        tracks.prev_gray, tracks.prev_K = gray, np.asarray(parsed.K, np.float64)
    done = [r for r in groups if r is not None]
    rejected = list(getattr(det_res, "rejected", None) or []) if det_res is not None else []
    rejected = [r for r in rejected if getattr(r, "detection", -1) not in continued]
    timing = Timing(
        decode_ms=(decoded - started) * 1e3,
        queue_ms=max((r.timing.queue_ms for r in done), default=0.0),
        compute_ms=max((r.timing.compute_ms for r in done), default=0.0),
        total_ms=(time.monotonic() - started) * 1e3,
    )
    result = EstimateResult(poses=poses, timing=timing, model=service.engine.info, request_id=request.request_id,
                            frame_id=request.frame_id, lost_tracks=lost)
    if rejected and hasattr(result, "rejected"):
        result.rejected = rejected
    return result
