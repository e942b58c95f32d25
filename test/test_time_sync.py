"""megapose_ros.time_sync and megapose_ros.flow: stamp matching, newest-first policy, bounded memory."""
import threading
import time
from types import SimpleNamespace

import pytest

from megapose_ros.flow import KeyedThrottle, LatestSlot, RateMeter
from megapose_ros.time_sync import ApproximateTimeSync, stamp_ns

MS = 1_000_000  # ns


def msg(t_ms: float, tag: str = ""):
    """An object with header.stamp (sec, nanosec) at t_ms milliseconds."""
    ns = int(round(t_ms * MS))
    return SimpleNamespace(tag=tag, header=SimpleNamespace(stamp=SimpleNamespace(sec=ns // 10**9, nanosec=ns % 10**9)))


def sync3(tol_s=0.005, queue_size=10):
    return ApproximateTimeSync(["image", "camera_info", "detections"], tol_s, queue_size)


def stamps(match):
    return {k: stamp_ns(v) / MS for k, v in match.items()}


def test_stamp_ns():
    assert stamp_ns(msg(1500.25)) == 1_500_250_000
    from std_msgs.msg import Header
    h = Header()
    h.stamp.sec, h.stamp.nanosec = 3, 7
    assert stamp_ns(SimpleNamespace(header=h)) == 3_000_000_007


def test_exact_match_in_any_arrival_order():
    for order in (("image", "camera_info", "detections"), ("detections", "image", "camera_info"),
                  ("camera_info", "detections", "image")):
        s = sync3()
        results = [s.push(name, msg(100, name)) for name in order]
        assert results[:2] == [None, None]
        assert {k: v.tag for k, v in results[2].items()} == {n: n for n in order}
        assert s.pending() == {"image": 0, "camera_info": 0, "detections": 0}
        assert s.stats.matched == 1 and s.stats.total_dropped() == 0


def test_tolerance_is_inclusive_and_bounded():
    s = sync3(tol_s=0.005)
    s.push("image", msg(100))
    s.push("camera_info", msg(105))          # exactly at the tolerance: ok
    assert s.push("detections", msg(105.001)) is None  # 5.001 ms away: no
    m = s.push("detections", msg(95))
    assert stamps(m) == {"image": 100, "camera_info": 105, "detections": 95}


def test_nearest_candidate_is_taken():
    s = sync3(tol_s=0.010)
    s.push("camera_info", msg(92))
    s.push("camera_info", msg(99))
    s.push("camera_info", msg(108))
    s.push("detections", msg(101))
    m = s.push("image", msg(100))
    assert stamps(m) == {"image": 100, "camera_info": 99, "detections": 101}
    # camera_info 92 was older than the one used: dropped; 108 stays for a later image.
    assert s.pending() == {"image": 0, "camera_info": 1, "detections": 0}
    assert s.stats.dropped["camera_info"] == 1 and s.stats.reasons["superseded"] == 1


def test_newest_complete_set_wins_and_older_are_dropped():
    s = sync3()
    for t in (100, 133, 166):
        s.push("image", msg(t))
        s.push("camera_info", msg(t))
    # the detector answers for the newest frame first
    m = s.push("detections", msg(166))
    assert stamps(m)["image"] == 166
    assert s.stats.dropped == {"image": 2, "camera_info": 2}
    # late detections of the older frames are dropped, never matched
    assert s.push("detections", msg(100)) is None
    assert s.push("detections", msg(133)) is None
    assert s.stats.reasons["late"] == 2 and s.pending()["detections"] == 0


def test_out_of_order_arrival_within_a_stream():
    s = sync3()
    s.push("image", msg(200))
    s.push("image", msg(100))                # older image arrives later
    s.push("camera_info", msg(100))
    m = s.push("detections", msg(100))
    assert stamps(m)["image"] == 100
    assert s.pending()["image"] == 1        # the newer image (200) still waits
    s.push("camera_info", msg(200))
    m = s.push("detections", msg(200))
    assert stamps(m)["image"] == 200 and s.stats.total_dropped() == 0


def test_incomplete_older_image_waits_then_is_superseded():
    s = sync3()
    s.push("image", msg(100))
    s.push("camera_info", msg(100))
    s.push("image", msg(133))
    s.push("camera_info", msg(133))
    s.push("detections", msg(133))
    assert s.stats.dropped == {"image": 1, "camera_info": 1}
    assert s.pending() == {"image": 0, "camera_info": 0, "detections": 0}


def test_bounded_memory_and_overflow_counts():
    s = sync3(queue_size=5)
    for t in range(1000):
        assert s.push("image", msg(t * 33)) is None
        if t % 2:
            s.push("camera_info", msg(t * 33 + 0.5))
    assert s.pending() == {"image": 5, "camera_info": 5, "detections": 0}
    assert s.stats.dropped["image"] == 995 and s.stats.dropped["camera_info"] == 495
    assert s.stats.reasons["overflow"] == 995 + 495
    assert s.stats.received == {"image": 1000, "camera_info": 500}
    # the newest queued image still matches
    m = s.push("detections", msg(999 * 33))
    assert stamps(m)["image"] == 999 * 33


def test_duplicate_stamp_replaces():
    s = sync3()
    s.push("image", msg(100, "first"))
    s.push("image", msg(100, "second"))
    s.push("camera_info", msg(100))
    m = s.push("detections", msg(100))
    assert m["image"].tag == "second" and s.stats.reasons["duplicate"] == 1


def test_four_streams_and_two_streams():
    s = ApproximateTimeSync(["image", "camera_info", "detections", "depth"], 0.002)
    for name in ("image", "camera_info", "detections"):
        assert s.push(name, msg(50)) is None
    assert set(s.push("depth", msg(51))) == {"image", "camera_info", "detections", "depth"}
    s2 = ApproximateTimeSync(["a", "b"], 0.0)
    s2.push("a", msg(10))
    assert s2.push("b", msg(10.000001)) is None
    assert s2.push("b", msg(10)) is not None


def test_clear_and_errors():
    s = sync3()
    s.push("image", msg(1))
    s.push("camera_info", msg(1))
    s.clear()
    assert s.pending() == {"image": 0, "camera_info": 0, "detections": 0}
    assert s.stats.reasons["superseded"] == 2
    with pytest.raises(KeyError, match="unknown stream"):
        s.push("depth", msg(1))
    for bad in (["a"], ["a", "b", "c", "d", "e"], ["a", "a"]):
        with pytest.raises(ValueError, match="2-4 distinct"):
            ApproximateTimeSync(bad, 0.01)
    with pytest.raises(ValueError, match="tolerance_s"):
        ApproximateTimeSync(["a", "b"], -1.0)
    with pytest.raises(ValueError, match="queue_size"):
        ApproximateTimeSync(["a", "b"], 0.01, queue_size=0)


def test_thread_safe_pushes():
    s = sync3(tol_s=0.0, queue_size=2000)
    matches = []
    def feed(name):
        for t in range(300):
            m = s.push(name, msg(t))
            if m is not None:
                matches.append(m)
    threads = [threading.Thread(target=feed, args=(n,)) for n in ("image", "camera_info", "detections")]
    [t.start() for t in threads]
    [t.join(10) for t in threads]
    assert matches, "no set matched"
    for m in matches:
        assert len(set(stamp_ns(v) for v in m.values())) == 1  # every set is consistent
    got = [stamp_ns(m["image"]) for m in matches]
    assert len(set(got)) == len(got)                           # no frame emitted twice
    # every message was either matched or dropped (or still waits)
    pending = s.pending()
    for name in ("image", "camera_info", "detections"):
        assert len(matches) + s.stats.dropped[name] + pending[name] == 300


# ---------------------------------------------------------------- the worker's mailbox and meters
def test_latest_slot_keeps_only_newest():
    slot = LatestSlot()
    assert slot.get(timeout=0.01) is None
    assert slot.put(1) is False
    assert slot.put(2) is True and slot.put(3) is True
    assert slot.get(timeout=0.01) == 3 and slot.dropped == 2
    assert slot.get(timeout=0.01) is None


def test_latest_slot_wakes_a_waiting_worker_and_closes():
    slot = LatestSlot()
    got = []
    def worker():
        while True:
            item = slot.get(timeout=5)
            if item is None:
                return
            got.append(item)
    t = threading.Thread(target=worker)
    t.start()
    slot.put("a")
    deadline = time.monotonic() + 5
    while not got and time.monotonic() < deadline:
        time.sleep(0.005)
    t0 = time.monotonic()
    slot.close()
    t.join(5)
    assert got == ["a"] and not t.is_alive() and time.monotonic() - t0 < 1.0


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_rate_meter_window():
    clock = FakeClock()
    r = RateMeter(window_s=2.0, clock=clock)
    assert r.rate() == 0.0
    for _ in range(11):
        r.tick()
        clock.t += 0.1
    assert r.rate() == pytest.approx(10.0)
    clock.t += 5
    assert r.rate() == 0.0


def test_keyed_throttle():
    clock = FakeClock()
    th = KeyedThrottle(5.0, clock=clock)
    assert th.allow("image") and not th.allow("image") and th.allow("depth")
    assert not th.allow("image")
    clock.t = 5.0
    assert th.allow("image") and th.take_suppressed("image") == 2 and th.take_suppressed("image") == 0
