"""The inference engine: owns the model on its device; image decoding, square crops, batched inference.

Threads: :func:`decode_image` and :meth:`Engine.make_crops` are pure numpy/OpenCV and run in the core's
decode thread pool; :meth:`Engine.run_batch` (and :meth:`Engine.warmup`) run ONLY in the batcher's worker
thread, never on the event loop.

Precision: ``auto`` = bf16 autocast on CPUs with AMX (``amx_bf16``; bf16 GEMM is ~6x fp32 there, DESIGN.md
section 6), bf16 on CUDA devices that support it (else fp16), fp32 otherwise. Inputs are channels_last;
everything runs under ``torch.inference_mode``.

Mixed batches: one batch may hold crops that want different iteration counts and crops with an initial
pose (refine-only). The backbone (``model.encode``) runs once over the whole batch; ``model.decode`` runs
once per start mode (coarse head vs given pose; at most two calls) with the largest iteration count of
that group, and each crop's trajectory is sliced to its own ``n_iter + 1`` poses. The cascade is per-crop
(no cross-sample ops in eval mode), so iteration k of a longer run equals a run stopped at k.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils import _pytree as pytree

from crt6d.model import geometry
from crt6d.model.crop import crop_image
from crt6d.service.images import decode_image  # noqa: F401  (re-export)
from crt6d.service.schemas import CropJob, CropResult, ModelInfo, ObjectInfo

log = logging.getLogger(__name__)

BOX_SCALE = 1.2  # test-time crop box = 1.2 x max(w, h) of the detection (paper, experiments.tex)


# --------------------------------------------------------------------------------------- image decoding
# decode_image lives in crt6d.service.images (sizes bounded from the header before decoding); it is
# re-exported here for the callers that import it from the engine.


# ----------------------------------------------------------------------------------------- device choice
def _cpu_has_amx() -> bool:
    try:
        return "amx_bf16" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda but no CUDA device is available")
    return torch.device(device)


def resolve_precision(precision: str, device: torch.device) -> torch.dtype | None:
    """None = fp32 (no autocast)."""
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision == "fp16":
        return torch.float16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16 if _cpu_has_amx() else None


_PRECISION_NAMES = {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------ engine
@dataclasses.dataclass
class BatchTiming:
    backbone_s: float  # model.encode
    refiners_s: float  # model.decode (coarse head + cascade), all groups
    total_s: float  # tensors in + encode + decode + results out


class Engine:
    """The model plus its input/output conversion. Construct with :func:`load_engine` or directly."""

    def __init__(
        self,
        *,
        model: torch.nn.Module,
        objects,
        device: torch.device,
        autocast_dtype: torch.dtype | None,
        channels_last: bool = True,
        preset: str = "custom",
        checkpoint: str = "",
        checkpoint_sha256: str = "",
        random_weights: bool = False,
    ) -> None:
        self.model = model.to(device).eval()
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.objects = objects
        self.device = device
        self.autocast_dtype = autocast_dtype
        self.channels_last = channels_last
        self.input_size = int(model.input_size)
        self._id_to_index = {int(o): i for i, o in enumerate(objects.obj_ids)}
        self.n_refiners = self._count_refiners()
        self.info = ModelInfo(
            name="crt6d",
            preset=preset,
            input_size=self.input_size,
            n_refiners=self.n_refiners,
            checkpoint=checkpoint,
            checkpoint_sha256=checkpoint_sha256,
            device=str(device),
            precision=_PRECISION_NAMES[autocast_dtype],
            random_weights=random_weights,
        )

    # ------------------------------------------------------------------------------------------ queries
    def object_index(self, obj_id: int) -> int | None:
        return self._id_to_index.get(int(obj_id))

    def object_infos(self) -> list[ObjectInfo]:
        o = self.objects
        return [
            ObjectInfo(
                obj_id=int(o.obj_ids[i]),
                name=str(o.names[i]),
                diameter=float(o.diameters[i]),
                bbox_min=[float(v) for v in o.bbox_min[i]],
                bbox_size=[float(v) for v in o.bbox_size[i]],
                n_keypoints=int(o.keypoints.shape[1]),
                n_symmetries=int(len(o.symmetries[i])),
            )
            for i in range(len(o.obj_ids))
        ]

    def _count_refiners(self) -> int:
        for name in ("n_refiners", "num_refiners"):
            if isinstance(getattr(self.model, name, None), int):
                return int(getattr(self.model, name))
        refiners = getattr(self.model, "refiners", None)
        if isinstance(refiners, torch.nn.ModuleList):
            return len(refiners)
        out = self._forward_dummy(1, n_iter=None)  # fall back to asking the model: T = n_refiners + 1
        return int(out.R.shape[1]) - 1

    # ------------------------------------------------------------------------------------ preprocessing
    def make_crops(self, image: np.ndarray, bboxes: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """image HxWx3 uint8, bboxes [N,4] xywh -> N crops [s,s,3] uint8 and boxes [N,3] (cx, cy, side)."""
        if len(bboxes) == 0:
            return [], np.zeros((0, 3))
        boxes = geometry.square_box(torch.as_tensor(bboxes, dtype=torch.float64), scale=BOX_SCALE).numpy()
        crops = [crop_image(image, tuple(b), self.input_size) for b in boxes]
        return crops, boxes

    # -------------------------------------------------------------------------------------------- model
    def _autocast(self):
        if self.autocast_dtype is None:
            return torch.autocast(self.device.type, enabled=False)
        return torch.autocast(self.device.type, dtype=self.autocast_dtype)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def _images(self, crops: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(np.ascontiguousarray(crops)).to(self.device)  # [B,s,s,3] uint8
        x = x.permute(0, 3, 1, 2).float().div_(255.0)  # [B,3,s,s] in [0,1]
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x.contiguous()

    def _forward_dummy(self, batch: int, n_iter: int | None, refine: bool = False):
        s = self.input_size
        dev = self.device
        crops = np.full((batch, s, s, 3), 127, np.uint8)
        K = torch.tensor([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]], device=dev).expand(batch, 3, 3)
        box = torch.tensor([320.0, 240.0, 200.0], device=dev).expand(batch, 3)
        init_R = torch.eye(3, device=dev).expand(batch, 3, 3) if refine else None
        init_t = torch.tensor([0.0, 0.0, 800.0], device=dev).expand(batch, 3) if refine else None
        with torch.inference_mode():
            with self._autocast():
                feats = self.model.encode(self._images(crops))
                return self.model.decode(
                    feats, torch.zeros(batch, dtype=torch.long, device=dev), box, K,
                    init_R=init_R, init_t=init_t, n_iter=n_iter,
                )

    def warmup(self, batch_sizes: tuple[int, ...] = (1,)) -> None:
        """Run the model once per batch size, coarse and refine-only (first-call allocations, autotuning)."""
        for b in batch_sizes:
            self._forward_dummy(b, n_iter=self.n_refiners)
            self._forward_dummy(b, n_iter=self.n_refiners, refine=True)
        self._sync()

    def run_batch(self, jobs: list[CropJob]) -> tuple[list[CropResult], BatchTiming]:
        """Run the model on ``jobs`` (batcher thread only). See the module docstring for mixed batches."""
        t0 = time.monotonic()
        dev = self.device
        B = len(jobs)
        with torch.inference_mode():
            images = self._images(np.stack([j.crop for j in jobs]))
            obj_idx = torch.tensor([j.obj_idx for j in jobs], dtype=torch.long, device=dev)
            box = torch.from_numpy(np.stack([j.box for j in jobs]).astype(np.float32)).to(dev)
            K = torch.from_numpy(np.stack([j.K for j in jobs]).astype(np.float32)).to(dev)
            with self._autocast():
                feats = self.model.encode(images)
            self._sync()
            t1 = time.monotonic()
            refine = np.array([j.init_R is not None for j in jobs])
            out_R: list = [None] * B
            out_t: list = [None] * B
            out_kp: list = [None] * B
            for mode in (False, True):
                idx = np.flatnonzero(refine == mode)
                if len(idx) == 0:
                    continue
                sel = None if len(idx) == B else torch.from_numpy(idx).to(dev)
                take = (lambda x: x) if sel is None else (lambda x: _index_batch(x, sel, B))
                init_R = init_t = None
                if mode:
                    init_R = torch.from_numpy(np.stack([jobs[i].init_R for i in idx]).astype(np.float32)).to(dev)
                    init_t = torch.from_numpy(np.stack([jobs[i].init_t for i in idx]).astype(np.float32)).to(dev)
                n_iter = max(jobs[i].n_iter for i in idx)
                args = (take(feats), take(obj_idx), take(box), take(K))
                with self._autocast():
                    out = self.model.decode(*args, init_R=init_R, init_t=init_t, n_iter=n_iter)
                R = out.R.float().cpu().numpy().astype(np.float64)
                t = out.t.float().cpu().numpy().astype(np.float64)
                want_kp = any(jobs[i].keypoints for i in idx) and out.kp2d is not None
                kp = out.kp2d.float().cpu().numpy() if want_kp else None
                for row, i in enumerate(idx):
                    T = jobs[i].n_iter + 1
                    out_R[i] = R[row, :T]
                    out_t[i] = t[row, :T]
                    out_kp[i] = kp[row, :T] if (kp is not None and jobs[i].keypoints) else None
            t2 = time.monotonic()
        now = time.monotonic()
        results = [
            CropResult(
                R=out_R[i], t=out_t[i], kp2d=out_kp[i], queue_s=t0 - jobs[i].enqueued_at,
                compute_s=now - t0, batch_size=B,
            )
            for i in range(B)
        ]
        return results, BatchTiming(backbone_s=t1 - t0, refiners_s=t2 - t1, total_s=now - t0)


def _index_batch(tree, sel: torch.Tensor, batch: int):
    """Select rows ``sel`` of every tensor in a pytree whose first dimension is the batch."""

    def pick(x):
        if isinstance(x, torch.Tensor) and x.dim() > 0 and x.shape[0] == batch:
            return x.index_select(0, sel)
        return x

    return pytree.tree_map(pick, tree)


# ------------------------------------------------------------------------------------------------ loading
def load_engine(
    checkpoint: Path | None,
    *,
    device: str = "auto",
    precision: str = "auto",
    channels_last: bool = True,
) -> Engine:
    """Load ``checkpoint`` (None = the bundled default; when that is missing, a random-weight ``cpu`` preset
    checkpoint over the procedural objects, with a loud warning)."""
    from crt6d.model import checkpoint as ckpt

    random_weights = False
    if checkpoint is None:
        checkpoint = Path(ckpt.default_checkpoint_path())
        if not checkpoint.exists():
            tmp = Path(tempfile.mkdtemp(prefix="crt6d-serve-")) / "random-cpu.safetensors"
            log.warning(
                "\n%s\nNO TRAINED CHECKPOINT: %s does not exist. Serving a RANDOM-WEIGHT 'cpu' preset model "
                "(%s); its poses are meaningless. Pass --checkpoint PATH.\n%s",
                "!" * 100, checkpoint, tmp, "!" * 100,
            )
            ckpt.make_random_checkpoint(tmp, preset="cpu")
            checkpoint, random_weights = tmp, True
    checkpoint = Path(checkpoint)
    if not checkpoint.exists():
        raise FileNotFoundError(f"checkpoint {checkpoint} does not exist")
    dev = resolve_device(device)
    loaded = ckpt.load_checkpoint(checkpoint, device=str(dev))
    meta = loaded.meta if isinstance(loaded.meta, dict) else {}
    random_weights = random_weights or bool(meta.get("random_weights", False))
    return Engine(
        model=loaded.model,
        objects=loaded.objects,
        device=dev,
        autocast_dtype=resolve_precision(precision, dev),
        channels_last=channels_last,
        preset=_preset_name(loaded.config, meta),
        checkpoint=checkpoint.name,
        checkpoint_sha256=file_sha256(checkpoint),
        random_weights=random_weights,
    )


def _preset_name(config, meta: dict) -> str:
    if meta.get("preset"):
        return str(meta["preset"])
    from crt6d.model.config import PRESETS

    for name, preset in PRESETS.items():
        if preset.model_copy(update={"pretrained_backbone": None}) == config:
            return name
    return "custom"
