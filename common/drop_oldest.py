"""One bounded hand-over queue that drops its oldest item when full (latest wins).

Live media cannot wait: when a consumer is slower than its producer, the frame to show is the
newest, so a full queue makes room by dropping the oldest item and counts it. Both sides use
this one queue for such hand-overs: a capture source's reader thread to the event loop
(``capture_client.sources.base``), the ingest's frames waiting for a decoder
(``render_server.ingest``), the client's pair waiting for a worker
(``capture_client.pipeline``), and the live Foxglove view's one-set mailbox
(``render_server.foxglove_live``). Items that ``keep`` accepts (an end-of-stream marker, an
error) are never dropped and never make room, so a consumer always learns that its source
ended. ``put`` returns what it dropped, so a caller can undo its own bookkeeping for those
items. All operations hold one lock: producer and consumer may be on different threads;
``wait`` blocks a consumer thread until an item arrives or the queue is closed (event-loop
consumers wake themselves, see ``ThreadedFrameSource.recv``).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

from common.errors import ConfigError

T = TypeVar("T")


class DropOldest(Generic[T]):
    """A FIFO of at most ``maxlen`` items (None: unbounded, it never drops) that drops the
    oldest droppable item to make room. ``keep(item)`` true: the item is never dropped, and
    putting it drops nothing (so the queue may briefly hold more than ``maxlen``).
    ``dropped``: items dropped since the queue was made."""

    def __init__(self, maxlen: int | None, *, keep: Callable[[T], bool] | None = None) -> None:
        if maxlen is not None and maxlen < 1:
            raise ConfigError(f"a drop-oldest queue holds at least 1 item, got maxlen {maxlen}",
                              hint="give a queue depth of 1 or more")
        self.maxlen = maxlen
        self._keep = keep
        self._items: deque[T] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self.dropped = 0

    def put(self, item: T) -> list[T]:
        """Append ``item``; returns the items dropped to make room for it, oldest first."""
        out: list[T] = []
        with self._cond:
            kept = self._keep is not None and self._keep(item)
            if self.maxlen is not None and not kept:
                while len(self._items) >= self.maxlen:
                    old = self._pop_droppable()
                    if old is None:     # only items that must stay: they all do
                        break
                    out.append(old)
            self._items.append(item)
            self.dropped += len(out)
            self._cond.notify()
        return out

    def _pop_droppable(self) -> T | None:
        if self._keep is None:
            return self._items.popleft()
        for i, old in enumerate(self._items):
            if not self._keep(old):
                del self._items[i]
                return old
        return None

    def pop(self) -> T | None:
        """The oldest item, or None when empty (never blocks)."""
        with self._cond:
            return self._items.popleft() if self._items else None

    def wait(self, timeout_s: float | None = None) -> T | None:
        """The oldest item, waiting up to ``timeout_s`` for one; None on timeout or once
        :meth:`close` was called and the queue is empty."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait_for(lambda: bool(self._items) or self._closed, timeout_s)
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        """Wake every waiting consumer; later waits on an empty queue return None at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def __bool__(self) -> bool:
        return len(self) > 0
