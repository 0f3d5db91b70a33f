"""Unit tests of the service pieces that need no model: error table, config, batcher, validation."""

from __future__ import annotations

import asyncio
import threading
import time

import grpc
import numpy as np
import pytest
from pydantic import ValidationError

from crt6d.service import errors as E
from crt6d.service.batcher import Batcher
from crt6d.service.config import ServiceConfig
from crt6d.service.core import validate_camera, validate_pose
from crt6d.service.schemas import CameraInput, CropJob, CropResult, PoseInput


def _all_subclasses(cls):
    for sub in cls.__subclasses__():
        yield sub
        yield from _all_subclasses(sub)


def test_every_error_class_is_mapped():
    classes = [E.ServiceError, *_all_subclasses(E.ServiceError)]
    missing = [c.__name__ for c in classes if c not in E.ERROR_TABLE]
    assert not missing, f"add these to ERROR_TABLE: {missing}"
    for c in classes:
        m = E.ERROR_TABLE[c]
        assert 400 <= m.http_status < 600 and isinstance(m.grpc_code, grpc.StatusCode) and m.reason


@pytest.mark.parametrize(
    "cls,http,code",
    [
        (E.InvalidBBox, 400, "INVALID_ARGUMENT"),
        (E.ObjectNotFound, 404, "NOT_FOUND"),
        (E.ImageTooLarge, 413, "RESOURCE_EXHAUSTED"),
        (E.QueueFull, 429, "RESOURCE_EXHAUSTED"),
        (E.DeadlineExceeded, 504, "DEADLINE_EXCEEDED"),
        (E.Draining, 503, "UNAVAILABLE"),
        (E.NotReady, 503, "UNAVAILABLE"),
    ],
)
def test_design_table(cls, http, code):  # docs/architecture.md#errors
    m = E.mapping_for(cls("x"))
    assert (m.http_status, m.code_name) == (http, code)


def test_unknown_exception_is_internal_and_field_is_in_message():
    assert E.mapping_for(ValueError()).http_status == 500
    err = E.InvalidPose("not a rotation", field="detections[1].initial_pose.R")
    assert err.message.startswith("detections[1].initial_pose.R")
    assert E.error_body(err)["error"]["field"] == "detections[1].initial_pose.R"


def test_config_is_validated_and_frozen():
    cfg = ServiceConfig()
    with pytest.raises(ValidationError):
        cfg.max_batch_size = 3
    with pytest.raises(ValidationError):
        ServiceConfig(max_batch_size=0)
    with pytest.raises(ValidationError):
        ServiceConfig(max_batch_size=32, max_queue=8)
    with pytest.raises(ValidationError):
        ServiceConfig(unknown_option=1)


def test_validation_helpers():
    K = validate_camera(CameraInput(K=[500, 0, 320, 0, 500, 240, 0, 0, 1]))
    assert K[0, 0] == 500 and K[2, 2] == 1
    with pytest.raises(E.InvalidCamera, match="camera.fy"):
        validate_camera(CameraInput(fx=1, fy=0, cx=1, cy=1))
    c, s = np.cos(0.3), np.sin(0.3)
    R, t, warning = validate_pose(PoseInput(R=[c, -s, 0, s, c, 0, 0, 0, 1], t=[0, 0, 500]), "p", 1e-3)
    assert np.allclose(R @ R.T, np.eye(3)) and warning is None
    with pytest.raises(E.InvalidPose, match=r"p\.R"):  # a reflection is not a rotation
        validate_pose(PoseInput(R=[1, 0, 0, 0, 1, 0, 0, 0, -1], t=[0, 0, 500]), "p", 1e-3)


# ------------------------------------------------------------------------------------------------ batcher
def _job(deadline=None):
    return CropJob(crop=np.zeros((4, 4, 3), np.uint8), obj_idx=0, box=np.zeros(3), K=np.eye(3), n_iter=1,
                   deadline=deadline)


class _Recorder:
    def __init__(self, gate: threading.Event | None = None):
        self.batches: list[int] = []
        self.gate = gate
        self.entered = threading.Event()

    def __call__(self, jobs):
        self.entered.set()
        if self.gate is not None:
            self.gate.wait(5)
        self.batches.append(len(jobs))
        return [CropResult(R=np.eye(3)[None], t=np.zeros((1, 3)), kp2d=None, queue_s=0, compute_s=0, batch_size=len(jobs))
                for _ in jobs]


def test_batcher_flushes_at_max_batch_size_and_after_delay():
    async def run():
        rec = _Recorder()
        b = Batcher(rec, max_batch_size=4, max_delay_s=0.5, max_queue=16)
        b.start()
        t0 = time.monotonic()
        await asyncio.gather(*b.submit([_job() for _ in range(4)]))  # full batch: no waiting
        full = time.monotonic() - t0
        t0 = time.monotonic()
        await asyncio.gather(*b.submit([_job()]))  # lone crop: waits max_delay
        lone = time.monotonic() - t0
        b.stop(2)
        return rec.batches, full, lone

    batches, full, lone = asyncio.run(run())
    assert batches == [4, 1]
    assert full < 0.4 and 0.45 < lone < 2.0


def test_batcher_queue_full_and_expired_dropped_before_compute():
    async def run():
        gate = threading.Event()
        rec = _Recorder(gate)
        b = Batcher(rec, max_batch_size=1, max_delay_s=0.0, max_queue=2)
        b.start()
        first = b.submit([_job()])
        await asyncio.to_thread(rec.entered.wait, 5)  # the worker is busy with `first`
        expired = b.submit([_job(deadline=time.monotonic() + 0.05)])
        live = b.submit([_job()])
        with pytest.raises(E.QueueFull) as info:
            b.submit([_job()])
        assert info.value.retry_after_s >= 1
        await asyncio.sleep(0.1)
        gate.set()
        await asyncio.gather(*first, *live)
        with pytest.raises(E.DeadlineExceeded):
            await expired[0]
        b.stop(2)
        return rec.batches

    assert asyncio.run(run()) == [1, 1]  # the expired crop never reached the model


def test_batches_run_on_the_model_thread_that_loaded_the_model():
    """With a ModelThread the batcher's model loop runs on that one thread (the thread the server loads the
    checkpoint on), and the thread is free again once the batcher stops."""
    from crt6d.service.model_thread import ModelThread

    mt = ModelThread()
    loader = mt.submit(threading.get_ident).result(5)
    seen: list[int] = []

    def compute(jobs):
        seen.append(threading.get_ident())
        return _Recorder()(jobs)

    async def run():
        b = Batcher(compute, max_batch_size=2, max_delay_s=0.0, max_queue=8, model_thread=mt)
        b.start()
        for _ in range(3):
            await asyncio.gather(*b.submit([_job(), _job()]))
        b.stop(5)

    asyncio.run(run())
    assert seen and set(seen) == {loader}
    assert mt.submit(threading.get_ident).result(5) == loader  # the loop ended: the thread takes calls again
    mt.shutdown()


def test_cpu_packing_is_numpy_and_equals_the_torch_conversion():
    """The CPU packing (numpy, so the batch assembly thread starts no OpenMP team) gives bit-identical
    tensors to torch's uint8 -> float / 255 conversion, in both memory formats."""
    import torch

    from crt6d.model.inference import pack_images

    crops = np.random.default_rng(3).integers(0, 256, (3, 20, 20, 3), dtype=np.uint8)
    ref = torch.from_numpy(crops).permute(0, 3, 1, 2).float().div_(255.0)
    cl = pack_images(list(crops), "cpu", channels_last=True)
    plain = pack_images(crops, "cpu", channels_last=False)
    assert torch.equal(cl, ref) and torch.equal(plain, ref)
    assert cl.is_contiguous(memory_format=torch.channels_last) and plain.is_contiguous()


def test_several_model_workers_compute_batches_at_once():
    """With a pool of two model workers, two batches are computed at the same time on two different threads
    of the pool (each compute waits at a two-party barrier: with one worker it would time out)."""
    from crt6d.service.model_thread import ModelThread

    mt = ModelThread(workers=2)
    barrier = threading.Barrier(2, timeout=5)
    seen: list[int] = []

    def compute(jobs):
        seen.append(threading.get_ident())
        barrier.wait()
        return _Recorder()(jobs)

    async def run():
        b = Batcher(compute, max_batch_size=2, max_delay_s=0.0, max_queue=8, model_thread=mt)
        assert b.workers == 2
        b.start()
        results = await asyncio.wait_for(asyncio.gather(*b.submit([_job() for _ in range(4)])), 10)
        b.stop(5)
        return results

    assert len(asyncio.run(run())) == 4
    assert len(set(seen)) == 2
    mt.shutdown()


def test_model_workers_and_torch_threads_fill_the_cores():
    from crt6d.service.model_thread import resolve_workers

    assert resolve_workers("cpu", None, None, cores=4) == (1, None)   # default: one worker, torch's threads
    assert resolve_workers("cpu", None, 2, cores=4) == (1, 2)
    assert resolve_workers("cpu", 2, None, cores=4) == (2, 2)         # several workers share the cores
    assert resolve_workers("cpu", 4, None, cores=4) == (4, 1)
    assert resolve_workers("cpu", 3, 1, cores=4) == (3, 1)
    assert resolve_workers("cuda", None, None, cores=16) == (1, None)  # a GPU runs one batch at a time
    assert resolve_workers("cpu", None, None, compile="default", cores=4) == (1, None)
    with pytest.raises(ValueError, match="one worker"):
        resolve_workers("cpu", 2, None, compile="default", cores=4)


def test_compile_with_several_workers_is_refused_by_the_settings():
    from crt6d.service.config import ServiceConfig

    with pytest.raises(ValueError, match="model_workers"):
        ServiceConfig(compile="default", model_workers=2)
    assert ServiceConfig(compile="default", model_workers=1).model_workers == 1
