"""What the pose node reports on /diagnostics: counters and timings shared by the callbacks, the worker and
the diagnostics timer (thread-safe), the problems met (counted by kind, the last one kept, warnings
throttled per kind), and the status dict built from them (pure Python, no ROS imports)."""
from __future__ import annotations

import sys
import threading
import time
from collections import Counter
from typing import Any, Callable

from megapose_ros.flow import KeyedThrottle, RateMeter

ARRIVALS_KEPT = 64   # image stamps whose arrival time is remembered (latency breakdown)


class NodeStatus:
    """Counters of one node (module docstring).

    Args:
        warn_throttle_s: at most one warning per problem kind per this many seconds.
        warn: the logger's warning function.
    """

    def __init__(self, warn_throttle_s: float, warn: Callable[[str], None]):
        self.lock = threading.Lock()
        self.image_rate, self.output_rate = RateMeter(), RateMeter()
        self.problems: Counter = Counter()
        self.last_error, self.last_error_time = "", 0.0
        self.frames_processed = 0
        self.latency_s = self.processing_s = float("nan")
        # Where latency goes: stamp -> image callback (transport), callback -> worker start (queue).
        self.image_arrival_ns: dict[int, int] = {}   # stamp -> wall time of the image callback (bounded)
        self.input_delay_s = self.queue_wait_s = float("nan")
        self.n_objects = 0
        self.waiting = 0     # new objects whose first estimate waits for a later frame
        self.stage = ""      # of the last processed frame: estimate | track | track+estimate | idle
        self.last_frame_stamp_ns = -1
        self.steps: Counter = Counter()    # estimate_steps, track_steps, frames_without_detections
        self.events: Counter = Counter()   # PoseTracker events, summed over the frames
        self.model_name = ""
        self.model_note = ""   # why the model running is not the one asked for
        self.state = "starting"   # starting | unconfigured | loading | ready | failed
        self.throttle = KeyedThrottle(warn_throttle_s)
        self._warn = warn
        self._unmatched_seen: Counter = Counter()   # sync.stats.unmatched already reported

    # -- problems ---------------------------------------------------------------------------------------
    def problem(self, kind: str, text: str, warn: bool = True) -> None:
        """Count a problem of ``kind``, keep it as the last error, warn at most once per throttle period."""
        with self.lock:
            self.problems[kind] += 1
            self.last_error, self.last_error_time = f"{kind}: {text}", time.monotonic()
        if warn and self.throttle.allow(kind):
            n = self.throttle.take_suppressed(kind)
            self._warn(f"{kind}: {text}" + (f" ({n} similar since the last warning)" if n else ""))

    def report_unmatched(self, stats, tolerance_s: float) -> None:
        """Name the stream whose stamps match no image (the sync's ``stats.unmatched`` grew):
        problems_<stream>_stamp."""
        for stream, n in list(stats.unmatched.items()):
            if n > self._unmatched_seen[stream]:
                self._unmatched_seen[stream] = n
                offset = stats.nearest_offset_s.get(stream)
                self.problem(f"{stream}_stamp", (
                    f"images dropped: no {stream} message stamped within sync_tolerance_s ({tolerance_s} s) of them ("
                    + (f"nearest {stream} stamp {offset:+.3f} s off" if offset is not None else f"no {stream} queued")
                    + f"); the {stream} stream must carry the stamp of the image it belongs to"))

    # -- frames -----------------------------------------------------------------------------------------
    def image_arrived(self, stamp_ns: int) -> None:
        self.image_rate.tick()
        with self.lock:
            self.image_arrival_ns[stamp_ns] = time.time_ns()
            while len(self.image_arrival_ns) > ARRIVALS_KEPT:
                del self.image_arrival_ns[next(iter(self.image_arrival_ns))]

    def waited_s(self, stamp_ns: int | None) -> float | None:
        """How long (s) the image of ``stamp_ns`` has waited since it arrived, None if unknown."""
        with self.lock:
            arrival = self.image_arrival_ns.get(stamp_ns)
        return None if arrival is None else (time.time_ns() - arrival) / 1e9

    def forget_arrival(self, stamp_ns: int | None) -> None:
        with self.lock:
            self.image_arrival_ns.pop(stamp_ns, None)

    def frame_started(self, stamp_ns: int | None) -> None:
        """The worker took the frame of ``stamp_ns``: the transport and queue parts of its latency."""
        start_ns = time.time_ns()
        with self.lock:
            arrival = self.image_arrival_ns.pop(stamp_ns, None)
            if arrival is not None:
                self.input_delay_s = (arrival - stamp_ns) / 1e9
                self.queue_wait_s = (start_ns - arrival) / 1e9

    def frame_done(self, out, without_detections: bool, stamp_ns: int, processing_s: float, now_ns: int) -> None:
        """Record a processed frame: ``out`` the tracker's FrameOutput, ``now_ns`` the node clock."""
        tracked, estimated = "track_s" in out.timings, "estimate_s" in out.timings
        with self.lock:
            self.frames_processed += 1
            self.n_objects = len(out.objects)
            self.waiting = out.waiting
            self.stage = "+".join(n for n, on in (("track", tracked), ("estimate", estimated)) if on) or "idle"
            self.last_frame_stamp_ns = stamp_ns
            self.steps["track_steps"] += int(tracked)
            self.steps["estimate_steps"] += int(estimated)
            self.steps["frames_without_detections"] += int(without_detections)
            self.events.update(out.events)
            self.processing_s = processing_s
            self.latency_s = (now_ns - stamp_ns) / 1e9
        self.output_rate.tick()

    # -- the status ---------------------------------------------------------------------------------------
    def status(self, name: str, cfg: dict, lifecycle_state: str, intrinsics: str, sync, slot, stale_gate,
               heap_trimmer) -> dict[str, Any]:
        """The status dict of /diagnostics (``msg_adapters.diagnostics.make_diagnostic_status``): ``name`` the
        node's, ``cfg`` its configuration, and the state of its sync, frame slot, stale-frame gate and heap
        trimmer."""
        stats = sync.stats
        with self.lock:
            recent_error = self.last_error and time.monotonic() - self.last_error_time < 2 * self.throttle.period_s
            values = {
                "state": self.state,
                "lifecycle_state": lifecycle_state,
                "mode": cfg["mode"],
                "model": self.model_name,
                "model_requested": cfg["model"],
                "model_note": self.model_note,
                "device": cfg["device"],
                "intrinsics": intrinsics or cfg["intrinsics"],
                "input_rate_hz": self.image_rate.rate(),
                "output_rate_hz": self.output_rate.rate(),
                "latency_s": self.latency_s,
                "processing_s": self.processing_s,
                "input_delay_s": self.input_delay_s,
                "queue_wait_s": self.queue_wait_s,
                "frames_processed": self.frames_processed,
                "frames_dropped_stale": slot.dropped,
                "frames_skipped_stale": stale_gate.skipped if stale_gate is not None else 0,
                "heap_trims": heap_trimmer.trims,
                # Memory that a leak would grow: C heap in use, and Python objects (pymalloc blocks).
                "heap_in_use_mb": round(heap_trimmer.heap_in_use_mb(), 2),
                "python_blocks": sys.getallocatedblocks(),
                "messages_dropped_sync": stats.total_dropped(),
                "sets_matched": stats.matched,
                "objects": self.n_objects,
                "objects_waiting_first_estimate": self.waiting,
                "last_stage": self.stage,
                "last_frame_stamp_ns": self.last_frame_stamp_ns,
                "estimate_steps": self.steps["estimate_steps"],
                "track_steps": self.steps["track_steps"],
                "frames_without_detections": self.steps["frames_without_detections"],
                "sets_without_detections": stats.partial,
                "problems": sum(self.problems.values()),
                "last_error": self.last_error,
            }
            values.update({f"messages_received_{s}": n for s, n in sorted(stats.received.items())})
            values.update({f"dropped_sync_{r}": n for r, n in sorted(stats.reasons.items())})
            values.update({f"problems_{k}": n for k, n in sorted(self.problems.items())})
            values.update({f"events_{k}": n for k, n in sorted(self.events.items())})
        if self.state == "failed":
            level, message = "error", f"estimator not available: {self.last_error}"
        elif self.state != "ready":
            level, message = "warn", f"estimator {self.state}"
        elif lifecycle_state != "active":
            level, message = "ok", f"{lifecycle_state}: inputs not subscribed, {self.n_objects} objects kept"
        elif recent_error:
            level, message = "warn", self.last_error
        elif values["input_rate_hz"] > 0 and values["output_rate_hz"] == 0:
            level, message = "warn", ("images arrive but no frame was processed lately: the stamps of "
                                      + ", ".join(sync.streams) + " must agree within sync_tolerance_s")
        else:
            level, message = "ok", f"{values['output_rate_hz']:.1f} Hz, {self.n_objects} objects"
        return {"name": f"{name}: pose estimation", "hardware_id": str(cfg["device"]), "level": level,
                "message": message, "values": values}
