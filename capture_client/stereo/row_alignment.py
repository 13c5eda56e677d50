"""A stream's row offset as one shared object: which frames measure it, which offset each uses.

The matcher cancels the rig's vertical misalignment (alignment.py) with an offset the stream
learns: measured on the first frame, then every ``every`` frames, and again ``lag`` frames
after a measurement that moved it. When a client's workers each kept that state, alternate
frames were aligned differently and one worker and two workers gave different streams.
:class:`RowAlignment` is the state, held once per stream and shared by every worker's
matcher; what a frame gets depends only on its place ``n`` in the stream:

- it uses the offset as of the measurements up to frame ``n - lag`` (it waits, on its worker
  thread, for a measurement frame that is still being matched);
- it measures when ``n`` is 0, ``every`` frames after the last measurement, or ``lag`` frames
  after a measurement that moved the offset by half a row or more.

With ``lag = 1`` that is the rule of one matcher matching one frame after the other; a
pipeline shares one object with ``lag = 4``, which gives the same stream for any number of
workers; with two workers in flight the frame 4 before a frame is almost always done, so a
frame hardly ever waits. Thread-safe.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

#: frames of a stream between two measurements of its row offset
ALIGN_EVERY = 8
#: an offset that moves by this much (rows) is confirmed by another measurement
CONFIRM_ROWS = 0.5
#: measurements remembered (a frame never asks about one older than its lag)
KEEP_CHECKS = 16


@dataclass
class AlignmentStep:
    """What one frame of the stream gets: the offset to match with (rows the right image
    moves up) and whether it measures the offset again. A measuring frame reports what it
    found with :meth:`report`; :meth:`close` (always called) reports "unchanged" for one
    that failed before it could, so later frames never wait for it."""

    index: int
    shift_px: float
    measure: bool
    _owner: RowAlignment
    _done: bool = False

    def report(self, shift_px: float) -> None:
        if self.measure and not self._done:
            self._done = True
            self._owner._publish(self.index, self.shift_px, shift_px)

    def close(self) -> None:
        self.report(self.shift_px)


class RowAlignment:
    """One stream's row offset and measuring schedule (see the module docstring)."""

    def __init__(self, lag: int = 1, every: int = ALIGN_EVERY) -> None:
        if lag < 1 or every < lag:
            raise ValueError(f"RowAlignment needs 1 <= lag <= every, got lag={lag}, "
                             f"every={every}")
        self.lag, self.every = lag, every
        self._cond = threading.Condition()
        self._checks: list[int] = [0]            # measuring frames, in stream order
        self._after: dict[int, float] = {}       # measuring frame -> offset it left
        self._moved: dict[int, bool] = {}        # ... and whether it moved it
        self._next_index = 0
        self._latest = 0.0

    @property
    def shift_px(self) -> float:
        """The offset the latest measurement left (0 before the first)."""
        return self._latest

    def next_index(self) -> int:
        """The next place in the stream, for a caller that matches its frames in order."""
        with self._cond:
            n = self._next_index
            self._next_index += 1
            return n

    def begin(self, index: int) -> AlignmentStep:
        """Frame ``index``'s offset and whether it measures; waits while a measurement it
        depends on (one ``lag`` or more frames earlier) is still being made."""
        with self._cond:
            self._next_index = max(self._next_index, index + 1)
            while True:
                step = self._plan(index)
                if step is not None:
                    return step
                self._cond.wait()

    def _plan(self, n: int) -> AlignmentStep | None:
        # extend the schedule of measuring frames as far as the known results allow
        while self._checks[-1] < n and self._checks[-1] in self._after:
            last = self._checks[-1]
            self._checks.append(last + (self.lag if self._moved[last] else self.every))
        last = self._checks[-1]
        if last < n and n >= last + self.lag:
            return None           # whether n measures depends on a result still missing
        earlier = [c for c in self._checks if c <= n - self.lag]
        if earlier and earlier[-1] not in self._after:
            return None           # the offset n uses is still being measured
        shift = self._after[earlier[-1]] if earlier else 0.0
        return AlignmentStep(index=n, shift_px=shift, measure=n in self._checks, _owner=self)

    def _publish(self, index: int, before_px: float, after_px: float) -> None:
        with self._cond:
            self._after[index] = after_px
            self._moved[index] = abs(after_px - before_px) >= CONFIRM_ROWS
            if index == max(self._after):
                self._latest = after_px
            if len(self._checks) > KEEP_CHECKS:
                for c in self._checks[:-KEEP_CHECKS]:
                    self._after.pop(c, None)
                    self._moved.pop(c, None)
                del self._checks[:-KEEP_CHECKS]
            self._cond.notify_all()
