"""The one inference path: from an image, a camera and detections (or ready crops) to poses and
per-iteration trajectories. ``crt6d serve`` (:mod:`crt6d.service.engine`), ``crt6d eval``
(:mod:`crt6d.model.eval.run`), ``crt6d bench-model`` and :func:`crt6d.model.data.dataset.make_test_input`
all go through this module, so an evaluation measures exactly the code that is served.

- **Crops** (docs/architecture.md#input-crops): a detection box ``[x, y, w, h]`` becomes the square crop
  box ``(cx, cy, side = BOX_SCALE * max(w, h))``, resized to ``s x s`` by one affine warp
  (:func:`crt6d.model.crop.crop_image`).
- **Tensors**: crops ``[B, s, s, 3]`` uint8 RGB become ``[B, 3, s, s]`` float32 in ``[0, 1]``,
  channels_last when the core is (the model is then channels_last too).
- **Precision** (docs/architecture.md#precision): :func:`resolve_precision` is the one rule for
  serving, evaluation, benchmarks and training: ``auto`` = bf16 autocast on CPUs with AMX
  (``amx_bf16``), bf16 on CUDA devices that support it (else fp16), fp32 otherwise.
- **Mixed batches**: one batch may hold crops that want different iteration counts and crops with an
  initial pose (refine-only). The backbone runs once over the whole batch; the decoder once per start
  mode (coarse head vs given pose) with that group's largest iteration count, and each crop's
  trajectory is cut to its own ``n_iter + 1`` poses. The cascade is per crop (no cross-sample ops in
  eval mode), so iteration k of a longer run equals a run stopped at k.
- **Warm-up**: :meth:`InferenceCore.dummy_inputs` are the warm-up crops (half of them refine-only), run
  by :meth:`InferenceCore.warmup` or, in the service, through the batcher.
- **Anytime refinement** (docs/architecture.md#anytime-refinement): a crop's ``until`` says when it stops
  refining: ``all`` (every step asked for), ``converged`` (its last update rotated it by less than
  ``min_update_deg`` and moved it by less than ``min_update_mm``) or ``deadline`` (before a step that would
  not end by its ``refine_deadline``, from the duration of the batch's previous step, or for the first
  step the running mean of first steps). When any crop of a start-mode group is not ``all``, the decoder
  runs with a :class:`crt6d.model.network.StopRule`: a crop that stops leaves the batch and the later
  steps run on the others only. A batch of ``all`` crops runs as before (the same operations, so the
  same poses).
- **Confidence**: with a verification head (:mod:`crt6d.model.verifier`) every pose of every trajectory
  gets a confidence (``CropOutput.confidence``); without one it is None.

Everything runs under ``torch.inference_mode``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils import _pytree as pytree

from crt6d.model.crop import crop_image, square_box_np

BOX_SCALE = 1.2  # test-time crop box = 1.2 x max(w, h) of the detection (the paper's enlargement)

PRECISIONS = ("auto", "fp32", "bf16", "fp16")
PRECISION_NAMES = {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}


# ---------------------------------------------------------------------------------- device / precision
def cpu_has_amx() -> bool:
    """The CPU has AMX bf16 tile instructions (where bf16 GEMM is several times fp32)."""
    try:
        return "amx_bf16" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


def resolve_device(device: str, local_rank: int | None = None) -> torch.device:
    """``auto`` = CUDA when available, else CPU. ``local_rank`` (distributed training) picks the GPU."""
    cuda = "cuda" if local_rank is None else f"cuda:{local_rank}"
    if device == "auto":
        return torch.device(cuda if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device {device} asked for but no CUDA device is available")
    return torch.device(cuda if device == "cuda" else device)


def resolve_precision(precision: str, device: torch.device | str) -> torch.dtype | None:
    """The autocast dtype for ``precision`` (auto, fp32, bf16, fp16) on ``device``; None = fp32."""
    device = torch.device(device)
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision == "fp16":
        return torch.float16
    if precision != "auto":
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16 if (device.type == "cpu" and cpu_has_amx()) else None


def autocast(device: torch.device, dtype: torch.dtype | None):
    """Autocast context for ``dtype`` (None: autocast off, fp32)."""
    if dtype is None:
        return torch.autocast(device.type, enabled=False)
    return torch.autocast(device.type, dtype=dtype)


# ------------------------------------------------------------------------------------------ crops
def crop_box(bbox_xywh, scale: float = BOX_SCALE) -> np.ndarray:
    """Detection box (x, y, w, h) -> square crop box (cx, cy, side) [3] float64."""
    return square_box_np(bbox_xywh, scale)


def crop_detections(image: np.ndarray, bboxes, s: int, scale: float = BOX_SCALE) -> tuple[list[np.ndarray], np.ndarray]:
    """image HxWx3 uint8, bboxes [N,4] xywh -> N crops [s,s,3] uint8 and crop boxes [N,3] (cx, cy, side)."""
    bboxes = np.asarray(bboxes, np.float64).reshape(-1, 4)
    if len(bboxes) == 0:
        return [], np.zeros((0, 3))
    boxes = np.stack([crop_box(b, scale) for b in bboxes])
    return [crop_image(image, tuple(b), s) for b in boxes], boxes


def pack_images(crops, device: torch.device | str = "cpu", channels_last: bool = True) -> torch.Tensor:
    """[B,s,s,3] uint8 RGB (array or list) -> [B,3,s,s] float32 in [0,1] on ``device``.

    For the CPU the conversion is numpy's (single-threaded, so a batch assembly thread starts no OpenMP
    team: crt6d.service.model_thread); NHWC memory viewed as NCHW is already channels_last."""
    arr = np.ascontiguousarray(np.stack(list(crops)) if not isinstance(crops, np.ndarray) else crops)
    if torch.device(device).type == "cpu":
        x = np.divide(arr, np.float32(255.0), dtype=np.float32)
        if not channels_last:
            x = np.ascontiguousarray(x.transpose(0, 3, 1, 2))
            return torch.from_numpy(x)
        return torch.from_numpy(x).permute(0, 3, 1, 2)
    x = torch.from_numpy(arr).to(device).permute(0, 3, 1, 2).float().div_(255.0)
    return x.contiguous(memory_format=torch.channels_last) if channels_last else x.contiguous()


@dataclasses.dataclass
class CropInput:
    """One crop for the model: ``crop`` [s,s,3] uint8 RGB, ``obj_idx`` (index into the model's object
    set), ``box`` [3] (cx, cy, side) and ``K`` [3,3] in full-image pixels, ``n_iter`` refinements,
    optional refine-only start ``init_R`` [3,3] / ``init_t`` [3] mm, ``keypoints``: return the
    projected keypoints. Anything with these attributes is accepted (the service's CropJob is one)."""

    crop: np.ndarray
    obj_idx: int
    box: np.ndarray
    K: np.ndarray
    n_iter: int
    init_R: np.ndarray | None = None
    init_t: np.ndarray | None = None
    keypoints: bool = False
    bbox: np.ndarray | None = None  # [4] the detection box (x, y, w, h) px, for the confidence (default: from box)
    until: str = "all"  # all | converged | deadline (see the module docstring)
    min_update_deg: float = 0.0
    min_update_mm: float = 0.0
    refine_deadline: float | None = None  # time.monotonic() by which a ``deadline`` crop's refinement must end
    features: bool = False  # also return the pooled refiner features (training the verification head)


UNTIL_MODES = ("all", "converged", "deadline")


@dataclasses.dataclass
class CropOutput:
    """R [T,3,3] float64, t [T,3] mm, T = iterations_run + 1 (index 0 = coarse or the given pose); kp2d
    [T,K,2] full-image px when asked; confidence [T] (with a verification head); stop_reason one of
    ``max_iterations``, ``converged``, ``deadline``; pooled [T,d] (when ``features`` was asked)."""

    R: np.ndarray
    t: np.ndarray
    kp2d: np.ndarray | None = None
    confidence: np.ndarray | None = None
    iterations_run: int = 0
    stop_reason: str = "max_iterations"
    pooled: np.ndarray | None = None


@dataclasses.dataclass
class BatchTiming:
    backbone_s: float  # model.encode
    refiners_s: float  # model.decode (coarse head + cascade), all groups
    total_s: float  # tensors in + encode + decode + results out


class InferenceCore:
    """The model on its device with its input/output conversion, precision and warm-up."""

    def __init__(self, model: torch.nn.Module, objects, device: torch.device | str = "cpu",
                 precision: str | torch.dtype | None = "auto", channels_last: bool = True,
                 compile: str = "off", verifier: torch.nn.Module | None = None) -> None:
        """``compile``: "off", or a ``torch.compile`` mode ("default", "reduce-overhead" = CUDA graphs on
        a GPU, "max-autotune") for the backbone; batches are then padded to the next power of two
        (:func:`compiled_batch_size`), so a few static shapes cover every batch size. ``verifier``: the
        checkpoint's verification head (None: no confidences)."""
        if compile not in COMPILE_MODES:
            raise ValueError(f"compile must be one of {COMPILE_MODES}, not {compile!r}")
        self.device = torch.device(device)
        self.autocast_dtype = (resolve_precision(precision, self.device) if isinstance(precision, str)
                               else precision)
        self.channels_last = bool(channels_last)
        model = model.to(self.device).eval()
        self.model = model.to(memory_format=torch.channels_last) if channels_last else model
        self.objects = objects
        self.input_size = int(model.input_size)
        self.n_refiners = model.n_iterations
        self._id_to_index = {int(o): i for i, o in enumerate(objects.obj_ids)}
        self.compile = compile
        self._encode = None if compile == "off" else compile_backbone(self.model.encode, compile)
        self.verifier = None if verifier is None else verifier.to(self.device).eval()
        self._first_step_s = 0.0  # running mean of the first refinement step's duration (deadline mode)
        self._diameters = torch.as_tensor(np.asarray(objects.diameters, np.float32), device=self.device)
        self._points = None  # the objects' model points for the verification head's edge features
        if self.verifier is not None and "edges" in self.verifier.config.groups:
            n = self.verifier.config.n_edge_points
            self._points = torch.as_tensor(np.asarray(objects.model_points, np.float32)[:, :n], device=self.device)

    @property
    def has_confidence(self) -> bool:
        """Whether poses get a confidence (the checkpoint has a verification head)."""
        return self.verifier is not None

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "auto", precision: str = "auto",
                        channels_last: bool = True, compile: str = "off") -> tuple["InferenceCore", object]:
        """Load ``path``; returns (core, the :class:`crt6d.model.checkpoint.Loaded` record)."""
        from crt6d.model.checkpoint import load_checkpoint

        dev = resolve_device(device)
        loaded = load_checkpoint(path, device=str(dev))
        return cls(loaded.model, loaded.objects, dev, precision, channels_last, compile, loaded.verifier), loaded

    @property
    def precision(self) -> str:
        return PRECISION_NAMES[self.autocast_dtype]

    def object_index(self, obj_id: int) -> int | None:
        return self._id_to_index.get(int(obj_id))

    # ----------------------------------------------------------------------------------- inputs
    def crop(self, image: np.ndarray, bboxes) -> tuple[list[np.ndarray], np.ndarray]:
        """image HxWx3 uint8, bboxes [N,4] xywh -> N crops [s,s,3] uint8 and boxes [N,3]."""
        return crop_detections(image, bboxes, self.input_size)

    def inputs(self, image: np.ndarray, K, obj_ids: Sequence[int], bboxes, n_iter: int | None = None,
               init_poses: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None) -> list[CropInput]:
        """The crops of one image's detections, ready for :meth:`run` (``n_iter`` None = every refiner)."""
        crops, boxes = self.crop(image, bboxes)
        n = self.n_refiners if n_iter is None else int(n_iter)
        K = np.asarray(K, np.float64)
        out = []
        for i, (c, b) in enumerate(zip(crops, boxes)):
            idx = self.object_index(obj_ids[i])
            if idx is None:
                raise KeyError(f"unknown obj_id {obj_ids[i]}; known: {list(self.objects.obj_ids)}")
            init = init_poses[i] if init_poses is not None else None
            out.append(CropInput(c, idx, b, K, n, None if init is None else init[0], None if init is None else init[1],
                                 bbox=np.asarray(bboxes[i], np.float64).reshape(4)))
        return out

    def dummy_inputs(self, batch: int) -> list[CropInput]:
        """Warm-up crops: mid-grey, a plausible box and camera, every refiner; odd ones refine-only."""
        s = self.input_size
        crop = np.full((s, s, 3), 127, np.uint8)
        K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
        box = np.array([320.0, 240.0, 200.0])
        return [CropInput(crop, 0, box, K, self.n_refiners,
                          np.eye(3) if i % 2 else None, np.array([0.0, 0.0, 800.0]) if i % 2 else None)
                for i in range(batch)]

    def warmup(self, batch_sizes: Sequence[int] = (1, 2)) -> None:
        """Run the warm-up crops once per batch size (first-call allocations, autotuning)."""
        for b in batch_sizes:
            self.run(self.dummy_inputs(b))

    # ------------------------------------------------------------------------------------ model
    def autocast(self):
        return autocast(self.device, self.autocast_dtype)

    def sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def pack(self, crops) -> torch.Tensor:
        return pack_images(crops, self.device, self.channels_last)

    def encode(self, images: torch.Tensor):
        with torch.inference_mode(), self.autocast():
            if self._encode is None:
                return self.model.encode(images)
            B = images.shape[0]
            P = compiled_batch_size(B)
            if P > B:  # pad with copies of the last crop; their features are cut off below
                images = torch.cat([images, images[-1:].expand(P - B, *images.shape[1:])])
                if self.channels_last:
                    images = images.contiguous(memory_format=torch.channels_last)
            if self.compile == "reduce-overhead":  # CUDA graphs: outputs of the last replay are consumed
                torch.compiler.cudagraph_mark_step_begin()
            feats = self._encode(images)
            return feats if P == B else _index_batch(feats, torch.arange(B, device=images.device), P)

    def warm_batch_sizes(self, max_batch: int) -> list[int]:
        """Batch sizes a warm-up should run: 1 and ``max_batch``, and with ``compile`` every padded size."""
        if self._encode is None:
            return sorted({1, int(max_batch)})
        return sorted({compiled_batch_size(b) for b in range(1, int(max_batch) + 1)})

    def decode(self, feats, obj_idx, box, K, init_R=None, init_t=None, n_iter: int | None = None,
               stop=None, return_features: bool = False):
        with torch.inference_mode(), self.autocast():
            return self.model.decode(feats, obj_idx, box, K, init_R=init_R, init_t=init_t, n_iter=n_iter,
                                     stop=stop, return_features=return_features)

    def _stop_rule(self, crops, idx):
        """The :class:`StopRule` of one start-mode group (``crops[i]`` for i in ``idx``), or None when all
        of them run every step asked for (``until`` = all)."""
        from crt6d.model.network import StopRule

        group = [crops[i] for i in idx]
        modes = [getattr(c, "until", "all") or "all" for c in group]
        if all(m == "all" for m in modes):
            return None
        dev = self.device
        max_iter = torch.tensor([int(c.n_iter) for c in group], dtype=torch.long, device=dev)
        conv = [m == "converged" for m in modes]
        nan = float("nan")
        min_deg = torch.tensor([float(c.min_update_deg) if m else nan for c, m in zip(group, conv)], device=dev)
        min_mm = torch.tensor([float(c.min_update_mm) if m else nan for c, m in zip(group, conv)], device=dev)
        deadlines = np.array([c.refine_deadline if (m == "deadline" and c.refine_deadline is not None) else np.inf
                              for c, m in zip(group, modes)], np.float64)
        before = None
        if np.isfinite(deadlines).any():
            last = {"t": None}

            def before(i, rows):
                self.sync()
                now = time.monotonic()
                if i == 0:
                    est = self._first_step_s
                else:
                    est = now - last["t"]
                    if i == 1:
                        self._first_step_s = est if self._first_step_s == 0 else 0.8 * self._first_step_s + 0.2 * est
                last["t"] = now
                return torch.from_numpy(now + est > deadlines[rows.cpu().numpy()])

        return StopRule(max_iter=max_iter, min_deg=min_deg if any(conv) else None,
                        min_mm=min_mm if any(conv) else None, before_step=before)

    def confidences(self, out, obj_idx: torch.Tensor, box: torch.Tensor, det_box: torch.Tensor,
                    images: torch.Tensor | None = None, K: torch.Tensor | None = None) -> torch.Tensor | None:
        """The verification head's confidence [B,T] for every pose of ``out`` (a PoseOutput), or None
        without a head. ``det_box`` [B,4] the detection boxes (x, y, w, h); ``images`` [B,3,s,s] the crops
        and ``K`` [B,3,3] (for a head that reads the image, the ``edges`` features)."""
        if self.verifier is None:
            return None
        from crt6d.model.verifier import features

        with torch.inference_mode(), autocast(self.device, None):
            x = features(self.verifier.config, out.R, out.t, out.kp2d, obj_idx, det_box,
                         self._diameters[obj_idx], out.pooled, images=images, box=box, K=K,
                         points=None if self._points is None else self._points[obj_idx])
            return self.verifier(x)

    def _tensor(self, arrays, dtype=torch.float32) -> torch.Tensor:
        return torch.from_numpy(np.stack([np.asarray(a) for a in arrays]).astype(np.float32)).to(self.device, dtype)

    def run(self, crops: Sequence[CropInput]) -> tuple[list[CropOutput], BatchTiming]:
        """Run the model on one batch of crops (see the module docstring for mixed batches)."""
        t0 = time.monotonic()
        dev = self.device
        with torch.inference_mode():
            images = self.pack([c.crop for c in crops])
            obj_idx = torch.tensor([int(c.obj_idx) for c in crops], dtype=torch.long, device=dev)
            box = self._tensor([c.box for c in crops])
            K = self._tensor([c.K for c in crops])
        return self.run_packed(crops, images, obj_idx, box, K, t0)

    def run_packed(self, crops: Sequence[CropInput], images: torch.Tensor, obj_idx: torch.Tensor, box: torch.Tensor,
                   K: torch.Tensor, t0: float | None = None,
                   on_done: Callable[[int, CropOutput], None] | None = None) -> tuple[list[CropOutput], BatchTiming]:
        """:meth:`run` after its packing step: ``images`` [B,3,s,s] on the device (as :meth:`pack` makes
        them), ``obj_idx`` [B] long, ``box`` [B,3], ``K`` [B,3,3]; ``crops`` give the per-crop iteration
        counts, initial poses and keypoint flags. ``t0``: start of the batch's timing (default now).
        ``on_done(i, output)``: called (on this thread) for crop ``i`` as soon as it stops refining while
        other crops of the batch go on (anytime refinement); every crop is in the returned list as well."""
        t0 = time.monotonic() if t0 is None else t0
        dev = self.device
        B = len(crops)
        with torch.inference_mode():
            feats = self.encode(images)
            self.sync()
            t1 = time.monotonic()
            refine = np.array([c.init_R is not None for c in crops])
            outs: list[CropOutput | None] = [None] * B
            want_pooled = any(getattr(c, "features", False) for c in crops) or (
                self.verifier is not None and "pooled" in self.verifier.config.groups)
            for mode in (False, True):
                idx = np.flatnonzero(refine == mode)
                if len(idx) == 0:
                    continue
                sel = None if len(idx) == B else torch.from_numpy(idx).to(dev)
                take = (lambda x: x) if sel is None else (lambda x, sel=sel: _index_batch(x, sel, B))
                init_R = init_t = None
                if mode:
                    init_R = self._tensor([crops[i].init_R for i in idx])
                    init_t = self._tensor([crops[i].init_t for i in idx])
                n_iter = max(int(crops[i].n_iter) for i in idx)
                g_obj, g_box, g_K = take(obj_idx), take(box), take(K)
                g = None  # what the verification head reads besides the poses: (det boxes, crops, K)
                if self.verifier is not None:
                    g = (self._tensor([_det_box(crops[i]) for i in idx]), take(images), g_K)
                stop = self._stop_rule(crops, idx)
                if stop is not None and on_done is not None:
                    def early(rows, part, idx=idx, g_obj=g_obj, g_box=g_box, g=g):
                        r = rows.cpu().numpy()
                        sub = None if g is None else tuple(x[rows] for x in g)
                        for i, o in zip(idx[r], self._outputs(crops, idx[r], part, g_obj[rows], g_box[rows], sub)):
                            on_done(int(i), o)

                    stop.on_stop = early
                out = self.decode(take(feats), g_obj, g_box, g_K, init_R, init_t, n_iter,
                                  stop=stop, return_features=want_pooled)
                for i, o in zip(idx, self._outputs(crops, idx, out, g_obj, g_box, g)):
                    outs[i] = o
            t2 = time.monotonic()
        return outs, BatchTiming(backbone_s=t1 - t0, refiners_s=t2 - t1, total_s=time.monotonic() - t0)

    def _outputs(self, crops, idx, out, obj_idx, box, g) -> list[CropOutput]:
        """CropOutputs of ``crops[i]`` for i in ``idx`` from their rows of the decoder's ``out``; ``g``: the
        verification head's other inputs (detection boxes, crops, K) or None."""
        from crt6d.model.network import STOP_REASONS

        conf = None
        if self.verifier is not None:
            det, images, K = g
            conf = self.confidences(out, obj_idx, box, det, images, K).float().cpu().numpy().astype(np.float64)
        R = out.R.float().cpu().numpy().astype(np.float64)
        t = out.t.float().cpu().numpy().astype(np.float64)
        want_kp = any(crops[i].keypoints for i in idx) and out.kp2d is not None
        kp = out.kp2d.float().cpu().numpy() if want_kp else None
        want_pooled = out.pooled is not None and any(getattr(crops[i], "features", False) for i in idx)
        pooled = out.pooled.float().cpu().numpy() if want_pooled else None
        n_run = None if out.n_run is None else out.n_run.cpu().numpy()
        codes = None if out.stop_code is None else out.stop_code.cpu().numpy()
        res = []
        for row, i in enumerate(idx):
            ran = int(crops[i].n_iter) if n_run is None else int(n_run[row])
            T = ran + 1
            res.append(CropOutput(
                R[row, :T], t[row, :T], kp[row, :T] if (kp is not None and crops[i].keypoints) else None,
                confidence=None if conf is None else conf[row, :T], iterations_run=ran,
                stop_reason=STOP_REASONS[0 if codes is None else int(codes[row])],
                pooled=pooled[row, :T] if (pooled is not None and getattr(crops[i], "features", False)) else None))
        return res

    def estimate(self, image: np.ndarray, K, obj_ids: Sequence[int], bboxes, n_iter: int | None = None,
                 init_poses=None) -> list[CropOutput]:
        """One image's detections in one batch: crops, model, trajectories."""
        crops = self.inputs(image, K, obj_ids, bboxes, n_iter, init_poses)
        return self.run(crops)[0] if crops else []


COMPILE_MODES = ("off", "default", "reduce-overhead", "max-autotune")


def _det_box(c) -> np.ndarray:
    """The detection box (x, y, w, h) of a crop: its ``bbox``, else the square its crop box came from."""
    b = getattr(c, "bbox", None)
    if b is not None:
        return np.asarray(b, np.float64).reshape(4)
    cx, cy, side = (float(v) for v in np.asarray(c.box).reshape(3))
    w = side / BOX_SCALE
    return np.array([cx - w / 2, cy - w / 2, w, w])


def compiled_batch_size(batch: int) -> int:
    """The padded batch a compiled backbone runs for ``batch`` crops: the next power of two."""
    return 1 << max(0, int(batch) - 1).bit_length()


def compile_backbone(fn, mode: str):
    """``torch.compile`` of the backbone call in ``mode``, static shapes."""
    return torch.compile(fn, mode=mode, dynamic=False)


def _index_batch(tree, sel: torch.Tensor, batch: int):
    """Select rows ``sel`` of every tensor in a pytree whose first dimension is the batch."""

    def pick(x):
        if isinstance(x, torch.Tensor) and x.dim() > 0 and x.shape[0] == batch:
            return x.index_select(0, sel)
        return x

    return pytree.tree_map(pick, tree)
