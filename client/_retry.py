"""The retry loop shared by every unary call of both transports (sync and asyncio twins).

``attempt(remaining)`` performs one try with ``remaining`` seconds of the call's budget (None = no
limit) and raises a :class:`~crt6d.client.CRT6DError` on failure. The loop retries what the policy
allows, sleeps the policy's back-off (at least the server's Retry-After) and never sleeps past the
call's deadline: when the next wait would overrun it, the last error is raised.
"""

from __future__ import annotations

import asyncio
import time
from typing import Awaitable, Callable, TypeVar

from ._config import RetryPolicy
from ._exceptions import CRT6DError, ReadTimeout

T = TypeVar("T")

Clock = Callable[[], float]


def _remaining(deadline: float | None, clock: Clock) -> float | None:
    if deadline is None:
        return None
    left = deadline - clock()
    if left <= 0:
        raise ReadTimeout("client deadline exceeded before the request could be sent")
    return left


def call_with_retry(
    attempt: Callable[[float | None], T],
    policy: RetryPolicy,
    budget: float | None,
    *,
    sleep: Callable[[float], None] = time.sleep,
    clock: Clock = time.monotonic,
) -> T:
    deadline = None if budget is None else clock() + budget
    n = 0
    while True:
        n += 1
        remaining = _remaining(deadline, clock)
        try:
            return attempt(remaining)
        except CRT6DError as error:
            if not policy.should_retry(error, n):
                raise
            delay = policy.backoff(n, error)
            if deadline is not None and clock() + delay >= deadline:
                raise
            sleep(delay)


async def acall_with_retry(
    attempt: Callable[[float | None], Awaitable[T]],
    policy: RetryPolicy,
    budget: float | None,
    *,
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    clock: Clock = time.monotonic,
) -> T:
    deadline = None if budget is None else clock() + budget
    n = 0
    while True:
        n += 1
        remaining = _remaining(deadline, clock)
        try:
            return await attempt(remaining)
        except CRT6DError as error:
            if not policy.should_retry(error, n):
                raise
            delay = policy.backoff(n, error)
            if deadline is not None and clock() + delay >= deadline:
                raise
            await sleep(delay)
