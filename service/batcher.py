"""Crop-level dynamic batcher: crops of many requests -> one model call, in ONE dedicated worker thread.

The event loop calls :meth:`Batcher.submit` with a request's crops (all or none: when they do not fit in
the bounded queue it raises :class:`QueueFull` at once). The worker thread, which alone touches the model,

1. waits until ``max_batch_size`` crops are queued or the oldest queued crop has waited ``max_delay_s``
   (while the model runs, crops accumulate, so a busy server flushes full batches without waiting);
2. pops up to ``max_batch_size`` crops, dropping - before any compute - crops whose request was cancelled
   and crops past their deadline (their futures get :class:`DeadlineExceeded`);
3. runs ``run_batch(jobs)`` and resolves each crop's asyncio future back on its event loop with
   ``loop.call_soon_threadsafe`` (one callback per batch).

Crops with different iteration counts or refine-only starts share a batch: the engine runs the backbone
once over the whole batch and the refiners with the batch's largest iteration count, slicing each crop's
trajectory (see :mod:`crt6d.service.engine`).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import threading
import time
from collections.abc import Callable

from crt6d.service.errors import DeadlineExceeded, InternalError, QueueFull
from crt6d.service.metrics import ServiceMetrics
from crt6d.service.schemas import CropJob, CropResult

log = logging.getLogger(__name__)

RunBatch = Callable[[list[CropJob]], list[CropResult]]


class Batcher:
    def __init__(
        self,
        run_batch: RunBatch,
        *,
        max_batch_size: int,
        max_delay_s: float,
        max_queue: int,
        metrics: ServiceMetrics | None = None,
        thread_name: str = "crt6d-model",
    ) -> None:
        if max_batch_size < 1 or max_queue < max_batch_size or max_delay_s < 0:
            raise ValueError("need max_batch_size >= 1, max_queue >= max_batch_size, max_delay_s >= 0")
        self._run_batch = run_batch
        self.max_batch_size = max_batch_size
        self.max_delay_s = max_delay_s
        self.max_queue = max_queue
        self._metrics = metrics
        self._queue: collections.deque[CropJob] = collections.deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._crops_per_s = 0.0  # EWMA of model throughput, for Retry-After
        self._thread = threading.Thread(target=self._worker, name=thread_name, daemon=True)

    # ------------------------------------------------------------------------------------- event-loop side
    def start(self) -> None:
        self._thread.start()

    @property
    def depth(self) -> int:
        return len(self._queue)

    def retry_after_s(self) -> float:
        """Seconds until the current queue has likely drained (at least 1)."""
        rate = self._crops_per_s
        return float(min(60, max(1, math.ceil(self.depth / rate)))) if rate > 0 else 1.0

    def submit(self, jobs: list[CropJob]) -> list[asyncio.Future]:
        """Queue ``jobs`` (all or none); return one future per job, resolved to a :class:`CropResult`."""
        loop = asyncio.get_running_loop()
        now = time.monotonic()
        futures = []
        for job in jobs:
            job.loop = loop
            job.future = loop.create_future()
            job.future.add_done_callback(lambda f, j=job: setattr(j, "cancelled", f.cancelled()))
            job.enqueued_at = now
            futures.append(job.future)
        with self._cond:
            if self._stopping:
                raise InternalError("batcher stopped")
            if len(self._queue) + len(jobs) > self.max_queue:
                raise QueueFull(
                    f"queue full ({len(self._queue)} of {self.max_queue} crops queued, request has {len(jobs)})",
                    retry_after_s=self.retry_after_s(),
                )
            self._queue.extend(jobs)
            depth = len(self._queue)
            self._cond.notify()
        if self._metrics is not None:
            self._metrics.queue_depth.set(depth)
        return futures

    def stop(self, timeout: float | None = None) -> None:
        """Finish what is queued, then end the worker thread."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)

    # ----------------------------------------------------------------------------------------- worker side
    def _next_batch(self) -> tuple[list[CropJob], list[CropJob]] | None:
        """Block until a batch is due; return (live jobs, expired jobs) or None when stopping and empty."""
        with self._cond:
            while not self._queue:
                if self._stopping:
                    return None
                self._cond.wait()
            while len(self._queue) < self.max_batch_size and not self._stopping:
                wait = self._queue[0].enqueued_at + self.max_delay_s - time.monotonic()
                if wait <= 0:
                    break
                self._cond.wait(wait)
            live: list[CropJob] = []
            expired: list[CropJob] = []
            now = time.monotonic()
            while self._queue and len(live) < self.max_batch_size:
                job = self._queue.popleft()
                if job.cancelled:
                    continue
                if job.deadline is not None and now >= job.deadline:
                    expired.append(job)
                else:
                    live.append(job)
            depth = len(self._queue)
        if self._metrics is not None:
            self._metrics.queue_depth.set(depth)
        return live, expired

    def _worker(self) -> None:
        while True:
            batch = self._next_batch()
            if batch is None:
                return
            live, expired = batch
            outcomes: list[tuple[CropJob, object, BaseException | None]] = [
                (job, None, DeadlineExceeded("deadline expired while queued")) for job in expired
            ]
            if live:
                start = time.monotonic()
                try:
                    results = self._run_batch(live)
                    if len(results) != len(live):
                        raise RuntimeError(f"run_batch returned {len(results)} results for {len(live)} jobs")
                    outcomes += [(job, res, None) for job, res in zip(live, results)]
                except Exception as exc:  # a model failure fails the batch, not the server
                    log.exception("model batch of %d crops failed", len(live))
                    outcomes += [(job, None, InternalError(f"model failure: {type(exc).__name__}")) for job in live]
                elapsed = time.monotonic() - start
                rate = len(live) / max(elapsed, 1e-6)
                self._crops_per_s = rate if self._crops_per_s == 0 else 0.8 * self._crops_per_s + 0.2 * rate
            self._resolve(outcomes)

    @staticmethod
    def _resolve(outcomes: list[tuple[CropJob, object, BaseException | None]]) -> None:
        by_loop: dict[asyncio.AbstractEventLoop, list] = {}
        for job, res, exc in outcomes:
            by_loop.setdefault(job.loop, []).append((job.future, res, exc))
        for loop, items in by_loop.items():
            try:
                loop.call_soon_threadsafe(_set_all, items)
            except RuntimeError:  # loop closed: nobody is waiting any more
                pass


def _set_all(items: list[tuple[asyncio.Future, object, BaseException | None]]) -> None:
    for fut, res, exc in items:
        if fut.done():
            continue
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(res)
