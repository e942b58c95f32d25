"""Approximate-time synchronisation of 2-4 message streams by header stamp (pure Python, thread safe).

The first stream is the pivot (the image): a set is complete when every other stream has a message whose
stamp is within `tolerance_s` of a pivot message; the nearest one is taken. After each push the newest
complete set, if any, is returned, and everything it supersedes is dropped and counted: older pivot
messages, and the messages of each stream up to the one used. Messages that arrive after a newer set was
emitted are dropped as late. Queues hold at most `queue_size` messages per stream (the oldest go first).

Optional streams (e.g. the detections of a detector slower than the camera): a pivot message that has a
match in every required stream but not in some optional one is emitted without it once "stream time" has
moved on, i.e. once any stream has a message stamped more than max(optional_timeout_s, tolerance_s) after
it. Time is that of the stamps, never the wall clock, so a replayed bag behaves like the live stream. The
optional messages up to its stamp are then dropped, and one arriving later for it is dropped as late.
With a live camera the next message may be a frame period away; `optional_wall_timeout_s` (off by default)
also gives up on the optional streams of the newest pivot message once it has waited that long on the
wall clock (checked on each push and on `poll()`); only the newest pivot message is then emitted (older
ones would only add latency), so a frame waits for its own required messages. It applies only while `optional_wall_enabled` is set (a caller clears it when it
cannot use a set without the optional streams, e.g. a tracker with nothing to track).

For unambiguous matching keep `tolerance_s` below half the period of the fastest stream.
"""
from __future__ import annotations

import bisect
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

NS_PER_S = 1_000_000_000


def stamp_ns(msg: Any) -> int:
    """msg.header.stamp (builtin_interfaces/Time: sec, nanosec) -> integer nanoseconds."""
    s = msg.header.stamp
    return int(s.sec) * NS_PER_S + int(s.nanosec)


@dataclass
class SyncStats:
    """Counters since creation. matched: sets emitted, partial: those emitted without an optional stream;
    dropped: stream -> messages dropped; reasons: reason -> messages dropped ("superseded", "late",
    "overflow", "duplicate"); unmatched: stream -> pivot messages dropped by overflow that had no message of
    that stream within the tolerance, nor had any queued one (the stream at fault when no set completes); nearest_offset_s: stream ->
    for the last of those, the smallest stamp offset (s) between that stream's queued messages and the queued
    pivot messages, None if none is queued."""
    received: Counter = field(default_factory=Counter)
    matched: int = 0
    partial: int = 0
    dropped: Counter = field(default_factory=Counter)
    reasons: Counter = field(default_factory=Counter)
    unmatched: Counter = field(default_factory=Counter)
    nearest_offset_s: dict = field(default_factory=dict)

    def total_dropped(self) -> int:
        return sum(self.dropped.values())


class ApproximateTimeSync:
    """Matches messages of `streams` (names; the first is the pivot) by stamp; `optional` names streams a set
    may lack after `optional_timeout_s` (of stamp time). See the module docstring."""

    def __init__(self, streams: Sequence[str], tolerance_s: float, queue_size: int = 10,
                 stamp_of: Callable[[Any], int] = stamp_ns, optional: Sequence[str] = (),
                 optional_timeout_s: float = 0.0, optional_wall_timeout_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic):
        streams = list(streams)
        if not 2 <= len(streams) <= 4 or len(set(streams)) != len(streams):
            raise ValueError(f"need 2-4 distinct stream names, got {streams}")
        if not tolerance_s >= 0:
            raise ValueError(f"tolerance_s must be >= 0, got {tolerance_s}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        optional = list(optional)
        if any(o not in streams[1:] for o in optional):
            raise ValueError(f"optional streams {optional} must be among the non-pivot streams {streams[1:]}")
        if not optional_timeout_s >= 0:
            raise ValueError(f"optional_timeout_s must be >= 0, got {optional_timeout_s}")
        self.streams = streams
        self.optional = frozenset(optional)
        self.tolerance_ns = int(round(tolerance_s * NS_PER_S))
        self.queue_size = int(queue_size)
        self.optional_wait_ns = max(int(round(optional_timeout_s * NS_PER_S)), self.tolerance_ns)
        if optional_wall_timeout_s is not None and not optional_wall_timeout_s >= 0:
            raise ValueError(f"optional_wall_timeout_s must be >= 0 or None, got {optional_wall_timeout_s}")
        self.optional_wall_timeout_s = optional_wall_timeout_s
        self.optional_wall_enabled = True
        self._clock = clock
        self._newest = -1  # newest stamp accepted on any stream: the "stream time" of the optional timeout
        self._stamp_of = stamp_of
        # Sorted by stamp: (stamp, message, clock time of its arrival).
        self._queues: dict[str, list[tuple[int, Any, float]]] = {s: [] for s in streams}
        self._consumed: dict[str, int] = {}  # stream -> stamp of the newest message used or superseded
        self._lock = threading.Lock()
        self.stats = SyncStats()

    def _drop(self, stream: str, n: int, reason: str) -> None:
        if n:
            self.stats.dropped[stream] += n
            self.stats.reasons[reason] += n

    def pending(self) -> dict[str, int]:
        """stream -> number of queued messages."""
        with self._lock:
            return {s: len(q) for s, q in self._queues.items()}

    def clear(self) -> None:
        """Forget every queued message (counted as superseded) and the late-message horizon."""
        with self._lock:
            for s, q in self._queues.items():
                self._drop(s, len(q), "superseded")
                q.clear()
            self._consumed.clear()
            self._newest = -1

    def push(self, stream: str, msg: Any) -> dict[str, Any] | None:
        """Add one message; returns the newest complete set {stream: msg} it makes possible (without the
        optional streams given up on), else None."""
        if stream not in self._queues:
            raise KeyError(f"unknown stream {stream!r} (streams: {self.streams})")
        t = self._stamp_of(msg)
        with self._lock:
            self.stats.received[stream] += 1
            if t <= self._consumed.get(stream, -1):
                self._drop(stream, 1, "late")
                return None
            self._newest = max(self._newest, t)
            q = self._queues[stream]
            i = bisect.bisect_left(q, t, key=lambda e: e[0])
            if i < len(q) and q[i][0] == t:
                q[i] = (t, msg, q[i][2])   # a duplicate keeps the first arrival time
                self._drop(stream, 1, "duplicate")
            else:
                q.insert(i, (t, msg, self._clock()))
            if len(q) > self.queue_size:
                if stream == self.streams[0]:
                    self._count_unmatched(q[0][0])
                del q[0]
                self._drop(stream, 1, "overflow")
            return self._match()

    def _count_unmatched(self, t: int) -> None:
        """A pivot message stamped t leaves by overflow: count the required streams that have no message for
        it nor for any queued pivot message (a stream that matches a later one only lost its old messages
        to overflow too)."""
        pivots = [t] + [e[0] for e in self._queues[self.streams[0]]]
        for s in self.streams[1:]:
            if s in self.optional or any(self._nearest(s, p) is not None for p in pivots):
                continue
            self.stats.unmatched[s] += 1
            q = self._queues[s]
            self.stats.nearest_offset_s[s] = (min((e[0] - p for e in q for p in pivots), key=abs) / NS_PER_S
                                              if q else None)

    def poll(self) -> dict[str, Any] | None:
        """The newest complete set that the wall-clock timeout now allows (None when off or none)."""
        if self.optional_wall_timeout_s is None:
            return None
        with self._lock:
            return self._match()

    def _wall_rule_on(self) -> bool:
        return self.optional_wall_timeout_s is not None and self.optional_wall_enabled

    def _waited_long_enough(self, arrived: float) -> bool:
        return self._clock() - arrived >= self.optional_wall_timeout_s

    def _nearest(self, stream: str, t: int) -> int | None:
        """Index of the message of `stream` nearest to stamp t if within tolerance, else None."""
        q = self._queues[stream]
        i = bisect.bisect_left(q, t, key=lambda e: e[0])
        best = min((j for j in (i - 1, i) if 0 <= j < len(q)), key=lambda j: abs(q[j][0] - t), default=None)
        if best is None or abs(q[best][0] - t) > self.tolerance_ns:
            return None
        return best

    def _match(self) -> dict[str, Any] | None:
        pivot, others = self.streams[0], self.streams[1:]
        pq = self._queues[pivot]
        for k in range(len(pq) - 1, -1, -1):
            t = pq[k][0]
            found = {s: self._nearest(s, t) for s in others}
            missing = {s for s, j in found.items() if j is None}
            if self._wall_rule_on():
                # Only the newest frame: its missing messages are on their way (or it waits out the wall
                # timeout for the optional ones); an older frame would only add latency.
                if missing and not (missing <= self.optional and self._waited_long_enough(pq[k][2])):
                    return None
            elif missing and not (missing <= self.optional and self._newest - t > self.optional_wait_ns):
                continue
            found[pivot] = k
            out = {}
            for s, j in found.items():
                q = self._queues[s]
                if j is None:  # an optional stream given up on: its messages up to t can no longer be used
                    n = bisect.bisect_right(q, t, key=lambda e: e[0])
                    self._consumed[s] = max(self._consumed.get(s, -1), t)
                    self._drop(s, n, "superseded")
                    del q[:n]
                    continue
                out[s] = q[j][1]
                self._consumed[s] = q[j][0]
                self._drop(s, j, "superseded")
                del q[: j + 1]
            self.stats.matched += 1
            self.stats.partial += int(bool(missing))
            return out
        return None
