"""The one thread of a server process that runs torch's parallel work: loading the checkpoint, warm-up and
every model batch.

Why one thread: torch's CPU kernels use OpenMP (libgomp), which keeps a team of worker threads per
calling thread. Once two threads have started parallel regions (say the checkpoint was loaded on one
thread and batches run on another), the process holds more OpenMP threads than there are cores, and
libgomp then stops spinning between parallel regions: every one of the model's thousands of small
regions pays a sleep/wake-up instead. Measured on a 2-core machine (cpu preset, bf16, 2 torch threads):
a batch of 16 ran at 73-101 crops/s on a second thread after one tensor op on the main thread, against
142-176 crops/s with every op on one thread (docs/architecture.md#threads). So everything that starts a
parallel region goes through this thread; the batch assembly thread and the decode pool use numpy and
OpenCV only.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
from collections.abc import Callable
from typing import Any


class ModelThread:
    """A single worker thread; :meth:`submit` queues a call on it (calls run one at a time, in order)."""

    def __init__(self, name: str = "crt6d-model") -> None:
        self.name = name
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=name)

    def submit(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> concurrent.futures.Future:
        return self._executor.submit(fn, *args, **kwargs)

    async def call(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """``fn(*args, **kwargs)`` on the thread, awaited from the event loop."""
        return await asyncio.wrap_future(self.submit(fn, *args, **kwargs))

    def shutdown(self, wait: bool = True) -> None:
        self._executor.shutdown(wait=wait)


def set_torch_threads(n: int | None) -> int:
    """``torch.set_num_threads(n)`` in the calling thread (None: leave torch's default); returns the count."""
    import torch

    if n:
        torch.set_num_threads(n)
    return torch.get_num_threads()
