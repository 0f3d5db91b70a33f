"""Crop-level dynamic batcher: crops of many requests -> one model call.

Admission comes before work. A request first *reserves* its crops' share of the bounded queue
(:meth:`Batcher.reserve`, one slot per detection, all or none: :class:`QueueFull` at once when they do
not fit), then decodes its image, then :meth:`Batcher.submit` hands the crops over to the reserved
slots. A slot is given back the moment nobody needs it: when the reservation is released unused (the
request failed or was cancelled while decoding), when the crop's future is done before the crop reached
the model (cancelled, disconnected, or past its deadline: the core gives up on a request at its
deadline, which cancels its crops), or when the crop leaves the queue for the model. Abandoned crops therefore never
count against the bound while they wait to reach the head of the queue (their pixels are dropped at once
too; the queue compacts itself when they pile up).

Two threads do the work, so the model never waits for the host:

1. the *assembly* thread waits until ``max_batch_size`` crops are queued or the oldest queued crop has
   waited ``max_delay_s`` *and* the model is free (so a busy server still flushes full batches: crops
   accumulate while the model runs), pops up to ``max_batch_size`` crops, drops - before any compute -
   abandoned crops and crops past their deadline, and runs ``prepare(jobs)`` (stack the crops, copy them
   to the device) while the model thread computes the previous batch;
2. the *model* workers (the threads of the server's :class:`~crt6d.service.model_thread.ModelThread`
   pool, which also loaded the model; one unless ``--model-workers`` says more), which alone run the model:
   a free worker takes the prepared batch (a hand-over slot of one), runs ``compute(prepared)`` and
   resolves each crop's asyncio future back on its event loop with ``loop.call_soon_threadsafe`` (one
   callback per batch). With several workers, several batches compute at once, and a batch is due as
   soon as any worker is free.

With only ``run_batch(jobs)`` (no ``prepare``/``compute``) the assembly step just pops the jobs.

Per-step scheduling (anytime refinement, ``early_results``): ``compute(prepared, deliver)`` may call
``deliver(i, result)`` from the model thread for the batch's ``i``-th crop as soon as it stops refining
(converged, or its deadline is near) while the other crops of the batch go on; that crop's future is
resolved at once, not when the batch ends.

Crops with different iteration counts or refine-only starts share a batch: the engine runs the backbone
once over the whole batch and the refiners with the batch's largest iteration count, slicing each crop's
trajectory (see :mod:`crt6d.service.engine`).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from crt6d.service.errors import DeadlineExceeded, InternalError, QueueFull
from crt6d.service.metrics import ServiceMetrics
from crt6d.service.schemas import CropJob, CropResult

if TYPE_CHECKING:
    from crt6d.service.model_thread import ModelThread

log = logging.getLogger(__name__)

RunBatch = Callable[[list[CropJob]], list[CropResult]]
Prepare = Callable[[list[CropJob]], Any]
Compute = Callable[[Any], list[CropResult]]

_COMPACT_MIN = 32  # abandoned crops tolerated in the deque before it is rebuilt


class Reservation:
    """Queue slots held by one request between admission and :meth:`Batcher.submit`."""

    __slots__ = ("_batcher", "n")

    def __init__(self, batcher: "Batcher", n: int) -> None:
        self._batcher = batcher
        self.n = n

    def release(self) -> None:
        """Give back what was not handed to crops (idempotent)."""
        if self.n:
            n, self.n = self.n, 0
            self._batcher._release(n)

    def __enter__(self) -> "Reservation":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class Batcher:
    def __init__(
        self,
        run_batch: RunBatch | None = None,
        *,
        max_batch_size: int,
        max_delay_s: float,
        max_queue: int,
        prepare: Prepare | None = None,
        compute: Compute | None = None,
        metrics: ServiceMetrics | None = None,
        thread_name: str = "crt6d-model",
        model_thread: "ModelThread | None" = None,
        workers: int = 1,
        early_results: bool = False,
    ) -> None:
        """``model_thread``: the pool whose threads run the model loop (one loop per thread of the pool);
        without it the batcher starts ``workers`` model threads of its own."""
        if model_thread is not None:
            workers = model_thread.workers
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if max_batch_size < 1 or max_queue < max_batch_size or max_delay_s < 0:
            raise ValueError("need max_batch_size >= 1, max_queue >= max_batch_size, max_delay_s >= 0")
        if (prepare is None) != (compute is None) or (run_batch is None) == (compute is None):
            raise ValueError("give run_batch, or prepare and compute")
        if run_batch is not None:
            prepare, compute = (lambda jobs: jobs), run_batch
        self._prepare = prepare
        self._compute = compute
        self._early = bool(early_results) and run_batch is None
        self.max_batch_size = max_batch_size
        self.max_delay_s = max_delay_s
        self.max_queue = max_queue
        self._metrics = metrics
        self._queue: collections.deque[CropJob] = collections.deque()
        self._cond = threading.Condition()
        self._used = 0  # slots held: reserved (not yet submitted) + queued crops nobody gave up on
        self._live = 0  # queued crops nobody gave up on
        self._dead = 0  # abandoned crops still in the deque
        self.workers = int(workers)
        self._pending = 0  # batches popped and not yet computed (a worker is free below self.workers)
        self._handoff: Any = None  # (jobs, expired, prepared) waiting for the model thread
        self._stopping = False
        self._assembly_done = False
        self._crops_per_s = 0.0  # EWMA of one worker's throughput, for Retry-After
        # the model loops run on ``model_thread`` when given (the threads that loaded the model: see
        # crt6d.service.model_thread), else on threads of their own
        self._model_thread = model_thread
        self._model_done: list[Any] = []  # their Futures while they run on model_thread
        self._threads = [threading.Thread(target=self._assembler, name=f"{thread_name}-assembly", daemon=True)]
        if model_thread is None:
            self._threads += [threading.Thread(target=self._model_worker, name=f"{thread_name}-{i}", daemon=True)
                              for i in range(self.workers)]

    # ------------------------------------------------------------------------------------- event-loop side
    def start(self) -> None:
        for t in self._threads:
            t.start()
        if self._model_thread is not None:
            self._model_done = [self._model_thread.submit(self._model_worker) for _ in range(self.workers)]

    @property
    def depth(self) -> int:
        """Slots in use: reserved by admitted requests plus queued crops still wanted."""
        return self._used

    @property
    def queued(self) -> int:
        """Crops waiting in the queue that someone still waits for (not yet assembled into a batch)."""
        return self._live

    @property
    def free(self) -> int:
        return self.max_queue - self._used

    def retry_after_s(self) -> float:
        """Seconds until the current queue has likely drained (at least 1)."""
        rate = self._crops_per_s * self.workers
        return float(min(60, max(1, math.ceil(self.depth / rate)))) if rate > 0 else 1.0

    def queue_full(self, n: int = 1) -> QueueFull:
        return QueueFull(
            f"queue full ({self._used} of {self.max_queue} crops queued or reserved, request has {n})",
            retry_after_s=self.retry_after_s(),
        )

    def reserve(self, n: int) -> Reservation:
        """Hold ``n`` queue slots (all or none) or raise :class:`QueueFull` at once."""
        with self._cond:
            if self._stopping:
                raise InternalError("batcher stopped")
            if self._used + n > self.max_queue:
                raise self.queue_full(n)
            self._used += n
            used = self._used
        self._set_depth(used)
        return Reservation(self, n)

    def _release(self, n: int) -> None:
        with self._cond:
            self._used -= n
            used = self._used
        self._set_depth(used)

    def submit(self, jobs: list[CropJob], reservation: Reservation | None = None) -> list[asyncio.Future]:
        """Queue ``jobs`` into ``reservation``'s slots (None: reserve them now, all or none); return one
        future per job, resolved to a :class:`CropResult`."""
        if reservation is None:
            reservation = self.reserve(len(jobs))
        if reservation.n < len(jobs):
            raise ValueError(f"reservation of {reservation.n} slots for {len(jobs)} crops")
        loop = asyncio.get_running_loop()
        now = time.monotonic()
        futures = []
        for job in jobs:
            job.loop = loop
            job.future = loop.create_future()
            job.future.add_done_callback(lambda f, j=job: self._abandon(j))
            job.enqueued_at = now
            job.held = job.in_queue = True
            futures.append(job.future)
        with self._cond:
            if self._stopping:
                for job in jobs:
                    job.held = job.in_queue = False
                raise InternalError("batcher stopped")
            reservation.n -= len(jobs)  # the slots now belong to the crops
            self._queue.extend(jobs)
            self._live += len(jobs)
            self._cond.notify_all()
        return futures

    def _abandon(self, job: CropJob) -> None:
        """The crop's future is done (result, cancelled, failed): if it still holds a slot, free it."""
        with self._cond:
            job.cancelled = True
            if not job.held:
                return
            job.held = False
            self._used -= 1
            if job.in_queue:  # still in the deque: drop its pixels now, the deque later
                job.in_queue = False
                job.crop = None
                self._live -= 1
                self._dead += 1
                if self._dead > max(_COMPACT_MIN, len(self._queue) // 2):
                    self._queue = collections.deque(j for j in self._queue if j.in_queue)
                    self._dead = 0
            used = self._used
        self._set_depth(used)

    def _set_depth(self, used: int) -> None:
        if self._metrics is not None:
            self._metrics.queue_depth.set(used)

    def stop(self, timeout: float | None = None) -> None:
        """Finish what is queued, then end both threads."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        end = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            if t.is_alive():
                t.join(None if end is None else max(0.0, end - time.monotonic()))
        for done in self._model_done:
            try:
                done.result(None if end is None else max(0.0, end - time.monotonic()))
            except concurrent.futures.TimeoutError:
                log.warning("model thread still busy after stop(%s)", timeout)
                break

    # ------------------------------------------------------------------------------------ assembly thread
    def _pop_dead_head(self) -> None:
        while self._queue and not self._queue[0].in_queue:
            self._queue.popleft()
            self._dead -= 1

    def _next_batch(self) -> tuple[list[CropJob], list[CropJob]] | None:
        """Block until a batch is due; return (live jobs, expired jobs) or None when stopping and empty."""
        with self._cond:
            while True:
                self._pop_dead_head()
                if self._live == 0:
                    if self._stopping:
                        return None
                    self._cond.wait()
                    continue
                if self._live >= self.max_batch_size or self._stopping:
                    break
                wait = self._queue[0].enqueued_at + self.max_delay_s - time.monotonic()
                if wait <= 0 and self._pending < self.workers:
                    break
                self._cond.wait(wait if wait > 0 else None)  # None: until a worker is free
            live: list[CropJob] = []
            expired: list[CropJob] = []
            now = time.monotonic()
            while self._queue and len(live) < self.max_batch_size:
                job = self._queue.popleft()
                if not job.in_queue:
                    self._dead -= 1
                    continue
                job.in_queue = False  # out of the deque; its slot is held until the model takes it
                self._live -= 1
                if job.deadline is not None and now >= job.deadline:
                    expired.append(job)
                else:
                    live.append(job)
            for job in expired:
                self._free_slot(job)
            if live:
                self._pending += 1
            used = self._used
        self._set_depth(used)
        return live, expired

    def _free_slot(self, job: CropJob) -> None:
        """(under the lock) the crop leaves the queue for good"""
        if job.held:
            job.held = False
            self._used -= 1

    def _assembler(self) -> None:
        try:
            while True:
                batch = self._next_batch()
                if batch is None:
                    return
                live, expired = batch
                prepared: Any = None
                error: BaseException | None = None
                if live:
                    try:
                        prepared = self._prepare(live)
                    except Exception as exc:  # a failure fails the batch, not the server
                        log.exception("assembling a batch of %d crops failed", len(live))
                        error = exc
                with self._cond:
                    while self._handoff is not None:
                        self._cond.wait()
                    self._handoff = (live, expired, prepared, error)
                    self._cond.notify_all()
        finally:
            with self._cond:
                self._assembly_done = True
                self._cond.notify_all()

    # --------------------------------------------------------------------------------------- model thread
    def _model_worker(self) -> None:
        while True:
            with self._cond:
                while self._handoff is None:
                    if self._assembly_done:
                        return
                    self._cond.wait()
                live, expired, prepared, error = self._handoff
                self._handoff = None
                for job in live:  # taken by the model: out of the queue
                    self._free_slot(job)
                used = self._used
                self._cond.notify_all()
            self._set_depth(used)
            n_popped = len(live)
            if live and error is None:
                # assembled while the previous batch ran: check again, just before compute
                now = time.monotonic()
                keep = [j for j in live if not j.cancelled and (j.deadline is None or now < j.deadline)]
                if len(keep) < len(live):
                    expired += [j for j in live if not j.cancelled and j.deadline is not None and now >= j.deadline]
                    live = keep
                    if live:
                        try:
                            prepared = self._prepare(live)
                        except Exception as exc:
                            log.exception("assembling a batch of %d crops failed", len(live))
                            error = exc
            outcomes: list[tuple[CropJob, object, BaseException | None]] = [
                (job, None, DeadlineExceeded("deadline expired while queued")) for job in expired
            ]
            if n_popped and not live:
                with self._cond:
                    self._pending -= 1
                    self._cond.notify_all()
            if live:
                start = time.monotonic()
                try:
                    if error is not None:
                        raise error
                    if self._early:
                        def deliver(i: int, res, live=live) -> None:
                            self._resolve([(live[i], res, None)])

                        results = self._compute(prepared, deliver)
                    else:
                        results = self._compute(prepared)
                    if len(results) != len(live):
                        raise RuntimeError(f"model returned {len(results)} results for {len(live)} jobs")
                    outcomes += [(job, res, None) for job, res in zip(live, results)]
                except Exception as exc:  # a model failure fails the batch, not the server
                    if exc is not error:
                        log.exception("model batch of %d crops failed", len(live))
                    outcomes += [(job, None, InternalError(f"model failure: {type(exc).__name__}")) for job in live]
                elapsed = time.monotonic() - start
                rate = len(live) / max(elapsed, 1e-6)
                self._crops_per_s = rate if self._crops_per_s == 0 else 0.8 * self._crops_per_s + 0.2 * rate
                with self._cond:
                    self._pending -= 1
                    self._cond.notify_all()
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
