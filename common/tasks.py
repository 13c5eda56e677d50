"""Task lifecycle helpers for the asyncio services (ingest, trigger clock, proxies ...).

Every long-lived task has a start/stop pair; stop cancels the task and then waits for it to
finish, so sockets are never closed under a task that still uses them.
"""

from __future__ import annotations

import asyncio
import contextlib


async def cancel_and_wait(task: asyncio.Task[object] | asyncio.Task[None] | None) -> None:
    """Cancel ``task`` (if any) and wait until it has really ended; idempotent."""
    if task is None:
        return
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
