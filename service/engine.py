"""The service's engine: the shared inference core (:mod:`crt6d.model.inference`) plus what the
service reports about it (model info, object list).

Threads: :func:`decode_image` and :meth:`Engine.make_crops` are pure numpy/OpenCV and run in the core's
decode thread pool; :meth:`Engine.run_batch` runs ONLY in the batcher's worker thread, never on the
event loop. Crops, tensors, precision (docs/architecture.md#precision), channels_last, mixed batches and
the warm-up inputs are the inference core's, the same code ``crt6d eval`` runs.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from crt6d.model.checkpoint import file_sha256
from crt6d.model.inference import (  # noqa: F401  (resolve_* re-exported for callers of the engine)
    BatchTiming,
    CropInput,
    CropOutput,
    InferenceCore,
    resolve_device,
    resolve_precision,
)
from crt6d.service.images import decode_image  # noqa: F401  (re-export)
from crt6d.service.schemas import CropJob, CropResult, ModelInfo, ObjectInfo

log = logging.getLogger(__name__)


class Engine:
    """The inference core plus the service's view of it. Construct with :func:`load_engine` or directly."""

    def __init__(
        self,
        *,
        model: torch.nn.Module,
        objects,
        device: torch.device,
        autocast_dtype: torch.dtype | None,
        channels_last: bool = True,
        compile: str = "off",
        preset: str = "custom",
        checkpoint: str = "",
        checkpoint_sha256: str = "",
        random_weights: bool = False,
        verifier: torch.nn.Module | None = None,
    ) -> None:
        self.core = InferenceCore(model, objects, device, autocast_dtype, channels_last, compile, verifier)
        self._copy_stream = None  # CUDA: the host-to-device stream of the assembly thread
        self.model = self.core.model
        self.objects = objects
        self.device = self.core.device
        self.autocast_dtype = autocast_dtype
        self.channels_last = channels_last
        self.input_size = self.core.input_size
        self.n_refiners = self.core.n_refiners
        self.info = ModelInfo(
            name="crt6d",
            preset=preset,
            input_size=self.input_size,
            n_refiners=self.n_refiners,
            checkpoint=checkpoint,
            checkpoint_sha256=checkpoint_sha256,
            device=str(self.device),
            precision=self.core.precision,
            random_weights=random_weights,
            confidence=self.core.has_confidence,
        )

    # ------------------------------------------------------------------------------------------ queries
    def object_index(self, obj_id: int) -> int | None:
        return self.core.object_index(obj_id)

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

    # ------------------------------------------------------------------------------------------- work
    def make_crops(self, image: np.ndarray, bboxes: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """image HxWx3 uint8, bboxes [N,4] xywh -> N crops [s,s,3] uint8 and boxes [N,3] (cx, cy, side)."""
        return self.core.crop(image, bboxes)

    def warmup_inputs(self, batch: int) -> list[CropInput]:
        """The core's warm-up crops (the service runs them through its batcher)."""
        return self.core.dummy_inputs(batch)

    def prepare(self, jobs: list[CropJob]) -> "PreparedBatch":
        """Assembly thread: stack the crops and copy them and the per-crop tensors to the device, while the
        model thread computes the previous batch. On CUDA the crops go through pinned host memory with a
        non-blocking copy on a dedicated stream (the compute stream waits for it with an event); on the CPU
        it is the inference core's packing, unchanged."""
        out = PreparedBatch(jobs)
        core, dev = self.core, self.device
        stacked = np.stack([j.crop for j in jobs])
        event = None
        with torch.inference_mode():
            if dev.type == "cuda":
                if self._copy_stream is None:
                    self._copy_stream = torch.cuda.Stream(dev)
                host = torch.from_numpy(stacked).pin_memory()
                with torch.cuda.stream(self._copy_stream):
                    x = host.to(dev, non_blocking=True).permute(0, 3, 1, 2).float().div_(255.0)
                    images = x.contiguous(memory_format=torch.channels_last) if self.channels_last else x.contiguous()
                    tensors = self._small_tensors(jobs)
                    event = torch.cuda.Event()
                    event.record(self._copy_stream)
            else:
                images = core.pack(stacked)
                tensors = self._small_tensors(jobs)
        out.tensors = (images, *tensors)
        out.event = event
        return out

    def _small_tensors(self, jobs):
        core = self.core
        obj_idx = torch.tensor([int(c.obj_idx) for c in jobs], dtype=torch.long).to(self.device)
        return obj_idx, core._tensor([c.box for c in jobs]), core._tensor([c.K for c in jobs])

    def run_batch(self, jobs: list[CropJob], deliver=None) -> tuple[list[CropResult], BatchTiming]:
        """Run the model on ``jobs`` (model thread only); ``jobs`` from :meth:`prepare` come assembled.
        ``deliver(i, result)``: called for job ``i`` as soon as it stops refining while the others of the
        batch go on (anytime refinement: its result need not wait for the batch); every job is in the
        returned list too."""
        start = time.monotonic()
        n = len(jobs)

        def result(o: CropOutput, job, compute_s: float) -> CropResult:
            return CropResult(R=o.R, t=o.t, kp2d=o.kp2d, queue_s=start - job.enqueued_at, compute_s=compute_s,
                              batch_size=n, confidence=o.confidence, iterations_run=o.iterations_run,
                              stop_reason=o.stop_reason)

        on_done = None
        if deliver is not None:
            def on_done(i: int, o: CropOutput) -> None:
                deliver(i, result(o, jobs[i], time.monotonic() - start))

        if isinstance(jobs, PreparedBatch) and jobs.tensors is not None:
            outs, timing = self._run_prepared(jobs, on_done)
        else:
            outs, timing = self.core.run_packed(jobs, *self._pack(jobs), on_done=on_done) if on_done else self.core.run(jobs)
        start = time.monotonic() - timing.total_s
        return [result(o, j, timing.total_s) for o, j in zip(outs, jobs)], timing

    def _pack(self, jobs):
        core = self.core
        with torch.inference_mode():
            return (core.pack([j.crop for j in jobs]), *self._small_tensors(jobs))

    def _run_prepared(self, batch: "PreparedBatch", on_done=None) -> tuple[list[CropOutput], BatchTiming]:
        """:meth:`InferenceCore.run_packed` on the tensors that :meth:`prepare` assembled."""
        dev = self.device
        with torch.inference_mode():
            if batch.event is not None:
                torch.cuda.current_stream(dev).wait_event(batch.event)
            if dev.type == "cuda":  # the tensors came from another stream: keep them alive for this one
                for t in batch.tensors:
                    t.record_stream(torch.cuda.current_stream(dev))
        return self.core.run_packed(list(batch), *batch.tensors, on_done=on_done)


class PreparedBatch(list):
    """The jobs of one batch plus their device tensors (from :meth:`Engine.prepare`)."""

    tensors: tuple | None = None
    event: object = None


# ------------------------------------------------------------------------------------------------ loading
def load_engine(
    checkpoint: Path | None,
    *,
    device: str = "auto",
    precision: str = "auto",
    channels_last: bool = True,
    compile: str = "off",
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
        compile=compile,
        preset=_preset_name(loaded.config, meta),
        checkpoint=checkpoint.name,
        checkpoint_sha256=file_sha256(checkpoint),
        random_weights=random_weights,
        verifier=loaded.verifier,
    )


def _preset_name(config, meta: dict) -> str:
    if meta.get("preset"):
        return str(meta["preset"])
    from crt6d.model.config import PRESETS

    for name, preset in PRESETS.items():
        if preset.model_copy(update={"pretrained_backbone": None}) == config:
            return name
    return "custom"
