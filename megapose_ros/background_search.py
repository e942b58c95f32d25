"""The object search of a node in mode track with ``detections_source: depth``: a thread of its own runs the
estimator's search on one frame at a time while the worker goes on tracking the objects already found
(pure Python, no ROS imports).

The worker offers every frame; a search starts on it when none is running and one is due: nothing
found yet, a track was lost, or ``period_s`` passed since the last search started. What a search finds
is taken by the worker on a later frame (:meth:`take`). :meth:`close` never waits for a running search
(the thread is a daemon and its result is dropped): a search does not hold up a shutdown.
"""
from __future__ import annotations

import threading
import time
from typing import Any, Callable


class BackgroundSearch:
    """One search thread (module docstring).

    Args:
        search: (rgb, K, depth, known [(label, TCO)]) -> a SearchResult; runs on the search thread.
        period_s: a new search at most this long after the previous one started (live: assign it).
        on_error: called with the exception of a search that failed (the thread goes on).
    """

    def __init__(self, search: Callable[..., Any], period_s: float, on_error: Callable[[Exception], None]):
        self.search = search
        self.period_s = float(period_s)
        self.on_error = on_error
        self.runs = 0
        self.running = False
        self.last_s = float("nan")            # wall time of the last search
        self._cond = threading.Condition()
        self._job: tuple | None = None
        self._result: tuple | None = None
        self._started_at = -float("inf")
        self._closed = False
        self._thread = threading.Thread(target=self._main, name="megapose_search", daemon=True)
        self._thread.start()

    def due(self, now: float, n_tracks: int, track_lost: bool) -> bool:
        """Whether a frame offered now would start a search."""
        if self.running or self._job is not None:
            return False
        return n_tracks == 0 or track_lost or now - self._started_at >= self.period_s

    def offer(self, header: Any, rgb, K, depth, known, n_tracks: int, track_lost: bool) -> bool:
        """Start a search on this frame (arrays the worker will not modify) if one is due; True if started."""
        with self._cond:
            now = time.monotonic()
            if self._closed or not self.due(now, n_tracks, track_lost):
                return False
            self._job = (header, rgb, K, depth, list(known))
            self._started_at = now
            self._cond.notify_all()
            return True

    def take(self) -> tuple[Any, Any] | None:
        """(header of the frame searched, SearchResult) of a finished search, once; None if there is none."""
        with self._cond:
            result, self._result = self._result, None
            return result

    def close(self) -> None:
        """Stop taking jobs; a search in progress finishes on its own and its result is dropped."""
        with self._cond:
            self._closed = True
            self._job = None
            self._cond.notify_all()

    def _main(self) -> None:
        while True:
            with self._cond:
                while self._job is None and not self._closed:
                    self._cond.wait(0.5)
                if self._closed:
                    return
                header, rgb, K, depth, known = self._job
                self._job = None
                self.running = True
            t = time.monotonic()
            try:
                result = self.search(rgb, K, depth, known)
            except Exception as e:  # reported, and the next due frame tries again
                result = None
                self.on_error(e)
            with self._cond:
                self.running = False
                self.runs += 1
                self.last_s = time.monotonic() - t
                if result is not None and not self._closed:
                    self._result = (header, result)
