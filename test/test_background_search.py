"""The node's background object search (``megapose_ros/background_search.py``): when a search is due, one
at a time, results taken once, a failing search reported, and closing never waits for a search."""
import threading
import time

from megapose_ros.background_search import BackgroundSearch


def _wait(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_a_search_is_due_without_tracks_on_a_lost_track_and_after_the_period():
    calls = []
    search = BackgroundSearch(lambda rgb, K, depth, known: calls.append(known) or f"found {len(calls)}", 60.0,
                              lambda e: None)
    try:
        assert search.offer("h1", None, None, None, [], n_tracks=0, track_lost=False)      # nothing found yet
        assert _wait(lambda: search.runs == 1)
        assert search.take() == ("h1", "found 1") and search.take() is None
        assert not search.offer("h2", None, None, None, [("mug", None)], n_tracks=1, track_lost=False)  # not yet
        assert search.offer("h3", None, None, None, [("mug", None)], n_tracks=1, track_lost=True)       # lost: now
        assert _wait(lambda: search.runs == 2) and calls[-1] == [("mug", None)]
        search.period_s = 0.0
        assert search.offer("h4", None, None, None, [], n_tracks=1, track_lost=False)     # the period passed
    finally:
        search.close()


def test_one_search_at_a_time_errors_reported_and_close_does_not_wait():
    release, errors = threading.Event(), []

    def slow(rgb, K, depth, known):
        release.wait(10)
        raise RuntimeError("no depth in view")
    search = BackgroundSearch(slow, 0.0, errors.append)
    assert search.offer("h1", None, None, None, [], 0, False)
    assert _wait(lambda: search.running)
    assert not search.offer("h2", None, None, None, [], 0, True)          # busy: the frame is not queued
    t = time.monotonic()
    search.close()
    assert time.monotonic() - t < 0.1                                      # a shutdown is not held up
    release.set()
    assert _wait(lambda: search.runs == 1) and isinstance(errors[0], RuntimeError)
    assert search.take() is None and not search.offer("h3", None, None, None, [], 0, True)
