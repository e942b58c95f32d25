"""DDS smoke tests (bounded, < 30 s): the workspace vision_msgs between two fresh-shell processes, and the
pose node's start-up, diagnostics, ~/reset and signal shutdown."""
import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import ros_helpers
from ros_helpers import REPO, fresh_env, fresh_shell_command

HELPERS = str(Path(ros_helpers.__file__).resolve())


def domain() -> int:
    return random.randint(100, 199)


def last_json(text: str) -> dict:
    lines = [l for l in text.splitlines() if l.startswith("{")]
    assert lines, f"no result line in output:\n{text[-3000:]}"
    return json.loads(lines[-1])


@pytest.mark.timeout(60)
def test_vision_msgs_between_two_fresh_processes():
    env = fresh_env(domain())
    listener = subprocess.Popen(fresh_shell_command([HELPERS, "listener", "--seconds", "20"]), env=env, cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    talker = subprocess.Popen(fresh_shell_command([HELPERS, "talker", "--seconds", "20"]), env=env, cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        l_out, _ = listener.communicate(timeout=25)
        t_out, _ = talker.communicate(timeout=25)
    finally:
        for p in (listener, talker):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert listener.returncode == 0, l_out
    assert talker.returncode == 0, t_out
    got = last_json(l_out)
    assert got["received"] == ["2d", "3d"], l_out
    assert got["2d"] == ["cam", 12, 345, "track-7", 320.5, 240.25, 0.125, 40.0, 30.0, "mug", 0.875, 1.5]
    assert got["3d"] == ["3", 0.25, 1.0, "mug"]


@pytest.mark.timeout(60)
def test_pose_node_starts_reports_and_stops_on_signals(tmp_path):
    env = ros_helpers.ros_env(domain())
    for sig in (signal.SIGTERM, signal.SIGINT):
        node = subprocess.Popen(
            [sys.executable, "-m", "megapose_ros.pose_node", "--ros-args", "-p", f"meshes_dir:={tmp_path / 'none'}",
             "-p", "diagnostics_period_s:=0.2"],
            env=env, cwd=REPO,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            if sig == signal.SIGTERM:
                probe = subprocess.run([sys.executable, HELPERS, "node_probe", "--seconds", "15"],
                                       env=env, cwd=REPO,
                                       capture_output=True, text=True, timeout=20)
                assert probe.returncode == 0, probe.stdout + probe.stderr
                got = last_json(probe.stdout)
                # no estimator can be built from a missing meshes folder: the node stays up and says so
                assert got["state"] == "failed" and got["level"] == 2, got
                assert {"mode", "model", "input_rate_hz", "output_rate_hz", "latency_s", "frames_dropped_stale",
                        "last_error"} <= set(got["keys"])
                assert got["reset"] is True
            else:
                time.sleep(3.0)
                assert node.poll() is None, node.communicate()[0]
            t0 = time.monotonic()
            node.send_signal(sig)
            out, _ = node.communicate(timeout=10)
            elapsed = time.monotonic() - t0
        finally:
            if node.poll() is None:
                node.kill()
                node.wait()
        assert node.returncode == 0, out
        assert elapsed < 2.0, f"{sig!r}: exit took {elapsed:.2f} s"
        assert "Traceback" not in out, out


@pytest.mark.timeout(60)
def test_pose_node_wiring_with_a_stand_in_estimator():
    """Inputs -> sync -> worker -> publishers, with ros_helpers' stand-in estimator (no networks)."""
    env = ros_helpers.ros_env(domain())
    node = subprocess.Popen(
        [sys.executable, HELPERS, "fake_node", "--ros-args", "-p", "meshes_dir:=/nonexistent", "-p", "mode:=track",
         "-p", "publish_overlay:=true", "-p", "diagnostics_period_s:=0.5"],
        env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        driver = subprocess.run([sys.executable, HELPERS, "driver", "--seconds", "20"], env=env, cwd=REPO,
                                capture_output=True, text=True, timeout=30)
        t0 = time.monotonic()
        node.send_signal(signal.SIGINT)
        node_out, _ = node.communicate(timeout=10)
        elapsed = time.monotonic() - t0
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
    assert driver.returncode == 0, driver.stdout + driver.stderr
    got = last_json(driver.stdout)
    assert len(got["pose_stamps"]) >= 8, (got, node_out)
    for sec, nanosec, frame_id in got["pose_stamps"]:
        # header = the input image's; frames with an unsupported encoding (every 4th) are skipped
        assert nanosec == 5000 and frame_id == "cam_optical" and (sec - 100) % 4 != 0
    assert all(z == pytest.approx(1.0) for z in got["pose_z"])
    assert got["reset"] is True
    ids = [d[1] for d in got["det3d"] if d[0] == 1]
    assert {d[2] for d in got["det3d"]} == {"mug"}
    assert ids == sorted(ids, key=int) and len(set(ids)) == 2  # a new id after ~/reset
    assert got["overlay"] and got["overlay"][0][:3] == ["rgb8", 64, 48]
    assert 1 in got["marker_types"]  # CUBE
    diag = got["diag"]
    assert diag["state"] == "ready" and diag["mode"] == "track" and int(diag["problems_image"]) >= 1
    assert "unsupported image encoding 'yuv422'" in diag["last_error"]
    assert "unsupported image encoding 'yuv422'" in node_out and "Traceback" not in node_out
    assert node.returncode == 0 and elapsed < 2.0, (node.returncode, elapsed, node_out)


@pytest.mark.timeout(60)
def test_pose_node_exits_within_2s_while_the_estimator_is_busy():
    env = {**ros_helpers.ros_env(domain()), "FAKE_ESTIMATE_SLEEP_S": "30"}
    node = subprocess.Popen([sys.executable, HELPERS, "fake_node", "--ros-args", "-p", "meshes_dir:=/nonexistent"],
                            env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        driver = subprocess.run([sys.executable, HELPERS, "driver", "--seconds", "5"], env=env, cwd=REPO,
                                capture_output=True, text=True, timeout=20)
        assert driver.returncode == 0, driver.stdout + driver.stderr
        assert last_json(driver.stdout)["pose_stamps"] == []  # the estimator is still busy with its first frame
        t0 = time.monotonic()
        node.send_signal(signal.SIGINT)
        out, _ = node.communicate(timeout=10)
        elapsed = time.monotonic() - t0
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
    assert node.returncode == 0 and elapsed < 2.0, (node.returncode, elapsed, out)
    assert "still inside an estimator call" in out, out
