"""What one pair's stream learns, held once and shared by every worker of the client chain.

A stream learns its blue-screen key (fitted on its first frame when the scene says 'auto')
and the rig's row offset (``capture_client.stereo.row_alignment``). When each worker kept its
own, alternate frames were matted and aligned differently and one worker and two gave
different streams; :class:`StreamState` is the one copy, keyed by each frame's place in
the stream.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from capture_client.stereo.row_alignment import RowAlignment
from common.scene import MatteConfig


class StreamState:
    """What one pair's stream learns, held once and shared by every worker's
    :class:`PairProcessor`: the matte's key and the rig's row offset.

    Each is a function of the frames' places in the stream (0, 1, 2 ... as submitted), not of
    which worker took which frame, so one worker and two give the same stream. The 'auto' key
    is fitted on frame 0 (the other frames wait for it); an explicit key is used as it is.
    """

    def __init__(self, matte: MatteConfig, align_lag_frames: int = 4) -> None:
        self.alignment = RowAlignment(lag=align_lag_frames)
        self._key: tuple[int, int, int] | None = (
            None if matte.key == "auto" else (int(matte.key[0]), int(matte.key[1]),
                                              int(matte.key[2])))
        self._fit_failed = False
        self._cond = threading.Condition()

    def next_index(self) -> int:
        """The next place in the stream, for a caller that processes frames in order (the
        row alignment keeps the count: every frame it is asked about counts)."""
        return self.alignment.next_index()

    def matte_key(self, index: int, fit: Callable[[], tuple[int, int, int]]
                  ) -> tuple[int, int, int]:
        """The stream's key; frame 0 fits it with ``fit()`` ('auto'), later frames wait for
        that (or fit their own if frame 0 could not)."""
        with self._cond:
            while self._key is None and index != 0 and not self._fit_failed:
                self._cond.wait()
            if self._key is not None:
                return self._key
        try:
            key = fit()
        except BaseException:
            with self._cond:
                self._fit_failed = True
                self._cond.notify_all()
            raise
        with self._cond:
            if self._key is None and index == 0:
                self._key = key
                self._cond.notify_all()
            return key if self._key is None else self._key
