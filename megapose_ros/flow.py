"""Small thread-safe helpers of the node (pure Python): newest-only mailbox, rate meter, keyed throttle."""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Callable, Hashable


class LatestSlot:
    """A one-item mailbox between the callbacks and the worker: a new item replaces an unread one, unless the
    unread one has a higher `priority` (then the new item is the one dropped).

    `dropped` counts the items dropped before the worker took them (stale frames), either way.
    """

    def __init__(self):
        self._cond = threading.Condition()
        self._item: Any = None
        self._priority = 0
        self._full = False
        self._closed = False
        self.dropped = 0

    def put(self, item: Any, priority: int = 0) -> bool:
        """Store `item` unless an unread item of higher `priority` waits; True when an item was dropped."""
        with self._cond:
            if self._full and priority < self._priority:
                self.dropped += 1
                return True
            replaced = self._full
            self.dropped += int(replaced)
            self._item, self._priority, self._full = item, priority, True
            self._cond.notify()
            return replaced

    def get(self, timeout: float | None = None) -> Any:
        """The newest item, waiting up to `timeout` s; None on timeout or once closed."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._full or self._closed, timeout):
                return None
            if self._closed:
                return None
            item, self._item, self._full = self._item, None, False
            return item

    def close(self) -> None:
        """Wake every waiting `get` (it returns None) and refuse to wait from now on."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class RateMeter:
    """Events per second over the last `window_s` seconds (at most `max_events` remembered)."""

    def __init__(self, window_s: float = 5.0, max_events: int = 1000, clock: Callable[[], float] = time.monotonic):
        self.window_s = window_s
        self._clock = clock
        self._times: deque[float] = deque(maxlen=max_events)
        self._lock = threading.Lock()

    def tick(self) -> None:
        with self._lock:
            self._times.append(self._clock())

    def rate(self) -> float:
        """Events per second in the window; 0.0 with fewer than two events in it."""
        now = self._clock()
        with self._lock:
            while self._times and now - self._times[0] > self.window_s:
                self._times.popleft()
            if len(self._times) < 2:
                return 0.0
            span = self._times[-1] - self._times[0]
            return (len(self._times) - 1) / span if span > 0 else 0.0


class KeyedThrottle:
    """allow(key) is True at most once per `period_s` per key (e.g. one warning per problem kind)."""

    def __init__(self, period_s: float = 5.0, clock: Callable[[], float] = time.monotonic):
        self.period_s = period_s
        self._clock = clock
        self._last: dict[Hashable, float] = {}
        self.suppressed: dict[Hashable, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: Hashable) -> bool:
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self.suppressed[key] = self.suppressed.get(key, 0) + 1
                return False
            self._last[key] = now
            return True

    def take_suppressed(self, key: Hashable) -> int:
        """How many calls for `key` were refused since the last allowed one (and reset that count)."""
        with self._lock:
            return self.suppressed.pop(key, 0)
