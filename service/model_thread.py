"""The threads of a server process that run torch's work: loading the checkpoint, warm-up and every model
batch, and how many of them there are.

Two ways to use the cores of a CPU, chosen by ``model_workers`` x ``torch_threads``:

* **one batch at a time, on an OpenMP team** (1 worker x N torch threads, the default): every operator
  is split over the cores. A batch finishes soonest this way (lowest latency at light load), but the
  model's operators are small (128 px crops), so the team spends part of each batch at its barriers, and
  any other busy thread (decoding, HTTP) that takes a core from one team member stalls the whole team;
* **several batches at once** (N workers x cores/N torch threads, ``model_workers``): each worker runs
  whole batches on its own thread, with no OpenMP team at all at one torch thread each; a busy decode
  thread slows one worker by its share and nothing more. Throughput under load can be higher, latency
  at light load is higher (a batch runs on fewer cores). Measured on a 2-core machine: docs/architecture.md#threads.

Why one pool: libgomp keeps a team of worker threads per thread that starts a parallel region. Once two
threads have started regions with more than one torch thread (say the checkpoint was loaded on one thread
and batches run on another), the process holds more OpenMP threads than there are cores and libgomp stops
spinning between regions: every one of the model's thousands of small regions pays a sleep and wake-up
(73-101 against 142-176 crops/s, docs/architecture.md#threads). So everything torch does goes through this
pool; the batch assembly thread and the decode pool use numpy and OpenCV only. With more than one worker
and more than one torch thread each, this cost comes back: keep ``model_workers x torch_threads`` at or
below the cores.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import os
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


class ModelThread:
    """A pool of ``workers`` threads (default 1); :meth:`submit` queues a call on it. With one worker
    calls run one at a time, in order."""

    def __init__(self, name: str = "crt6d-model", workers: int = 1) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.name = name
        self.workers = int(workers)
        self._executor = concurrent.futures.ThreadPoolExecutor(self.workers, thread_name_prefix=name)

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> concurrent.futures.Future:
        return self._executor.submit(fn, *args, **kwargs)

    async def call(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """``fn(*args, **kwargs)`` on a thread of the pool, awaited from the event loop."""
        return await asyncio.wrap_future(self.submit(fn, *args, **kwargs))

    def shutdown(self, wait: bool = True) -> None:
        self._executor.shutdown(wait=wait)


def set_torch_threads(n: int | None) -> int:
    """``torch.set_num_threads(n)`` (None: leave torch's default); returns the count. torch keeps the
    count process-wide: every thread that runs an operator later starts with it."""
    import torch

    if n:
        torch.set_num_threads(n)
    return torch.get_num_threads()


def cpu_cores() -> int:
    """Cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def resolve_workers(device_type: str, workers: int | None, torch_threads: int | None,
                    compile: str = "off", cores: int | None = None) -> tuple[int, int | None]:
    """``(model workers, torch threads)`` from the settings (None = choose).

    Unset workers: one (on CUDA the GPU runs one batch at a time). Unset torch threads: torch's default
    (every core) for one worker, ``cores // workers`` for several on a CPU. ``compile`` other than "off"
    needs a single worker (compiled graphs are not shared between threads here)."""
    if compile != "off":
        if workers not in (None, 1):
            raise ValueError(f"model_workers={workers} with compile={compile!r}: a compiled model runs on one worker")
        return 1, torch_threads
    workers = workers or 1
    if device_type != "cpu" or workers == 1:
        return workers, torch_threads
    cores = cpu_cores() if cores is None else cores
    if torch_threads is None:
        torch_threads = max(1, cores // workers)
    if torch_threads > 1 and workers * torch_threads > cores:
        log.warning("model_workers=%d x torch_threads=%d is more than the %d cores: OpenMP teams will oversubscribe "
                    "them and run slowly", workers, torch_threads, cores)
    return workers, torch_threads
