"""Small thread-safe helpers of the node (pure Python): newest-only mailbox, rate meter, keyed throttle."""
from __future__ import annotations

import ctypes
import ctypes.util
import functools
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


class StaleFrameGate:
    """Whether the worker should skip a frame that has waited too long and take the next one instead.

    A worker that is about as fast as the camera falls behind by a little on each slow frame and then
    serves every frame late, by up to a frame period (the newest-only mailbox bounds the lag, it does not
    cut it). Skipping a frame that has waited more than `max_wait_periods` input periods resets the lag:
    the next frame arrives soon and is served fresh. A skip costs throughput, so it is allowed only while
    the recent processing time is below `max_processing_periods` input periods and the previous frame was
    not skipped (the worker then still serves at least 2 of 3 frames), and never for a frame the caller
    says must be kept (one with detections).

    Times in seconds, from the caller's clock: `arrived(t)` for every input frame (the period is the median
    of the last `window` arrival intervals), `processed(seconds)` after each frame (exponential average).
    """

    def __init__(self, max_wait_periods: float = 0.5, max_processing_periods: float = 1.2, window: int = 15,
                 smoothing: float = 0.2, min_samples: int = 5):
        self.max_wait_periods = float(max_wait_periods)
        self.max_processing_periods = float(max_processing_periods)
        self._smoothing = float(smoothing)
        self._min_samples = int(min_samples)
        self._intervals: deque[float] = deque(maxlen=int(window))
        self._last_arrival: float | None = None
        self._processing_s: float | None = None
        self._n_processed = 0
        self._skipped_last = False
        self._lock = threading.Lock()
        self.skipped = 0

    def arrived(self, t: float) -> None:
        with self._lock:
            if self._last_arrival is not None and t > self._last_arrival:
                self._intervals.append(t - self._last_arrival)
            self._last_arrival = t

    def processed(self, seconds: float) -> None:
        with self._lock:
            self._n_processed += 1
            s = float(seconds)
            self._processing_s = s if self._processing_s is None else (
                self._processing_s + self._smoothing * (s - self._processing_s))

    def period_s(self) -> float | None:
        """Median input period (s), or None before `min_samples` intervals."""
        with self._lock:
            if len(self._intervals) < self._min_samples:
                return None
            return sorted(self._intervals)[len(self._intervals) // 2]

    def should_skip(self, waited_s: float, keep: bool = False) -> bool:
        """True to skip a frame that has waited `waited_s` since it arrived (counted in `skipped`)."""
        period = self.period_s()
        with self._lock:
            skip = (not keep and not self._skipped_last and period is not None
                    and self._n_processed >= self._min_samples
                    and waited_s > self.max_wait_periods * period
                    and self._processing_s < self.max_processing_periods * period)
            self._skipped_last = skip
            self.skipped += int(skip)
            return skip


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


@functools.lru_cache(maxsize=None)
def _libc_function(name: str, restype=ctypes.c_int):
    """A function of the C library, or None (not there, e.g. not glibc); looked up once (find_library
    runs ldconfig)."""
    try:
        fn = getattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), name)
    except (OSError, AttributeError):
        return None
    fn.restype = restype
    return fn


def _mallinfo2() -> _MallInfo2 | None:
    fn = _libc_function("mallinfo2", _MallInfo2)  # glibc >= 2.33
    return fn() if fn is not None else None


class HeapTrimmer:
    """Hands the C heap's free pages back to the system at most every `period_s` (glibc ``malloc_trim``).

    The node allocates and frees megabyte buffers on several threads at camera rate (image messages on the
    executor thread, network inputs and renders on the worker); glibc keeps freed blocks in per-thread
    arenas, and a fragmented arena grows the resident size in steps of a few MB now and then over a long
    run although nothing stays allocated. ``malloc_trim(0)`` releases the free pages (well under a
    millisecond here). A no-op where the C library has no ``malloc_trim`` (not glibc).
    """

    def __init__(self, period_s: float = 5.0, clock: Callable[[], float] = time.monotonic):
        self.period_s = float(period_s)
        self._clock = clock
        self._last = clock()
        self.trims = 0
        self._trim = _libc_function("malloc_trim")

    @property
    def available(self) -> bool:
        return self._trim is not None

    @staticmethod
    def heap_in_use_mb() -> float:
        """Bytes the C heap has handed out and not got back (glibc ``mallinfo2``: arena + mmapped blocks),
        in MiB: what a leak in C/C++ code (torch, Mesa, DDS) would grow; NaN where unavailable. Resident
        size beyond it is freed memory the allocator keeps, or memory not from malloc."""
        info = _mallinfo2()
        return float("nan") if info is None else (info.uordblks + info.hblkhd) / 2 ** 20

    def maybe_trim(self) -> bool:
        """Trim if `period_s` has passed since the last trim; True when it trimmed."""
        now = self._clock()
        if self._trim is None or now - self._last < self.period_s:
            return False
        self._last = now
        self._trim(0)
        self.trims += 1
        return True
