"""A node a robot restarts all day: started as the launch file starts it (the command launch_ros runs for
its Node action, see launch_stand_in), stopped by SIGINT (Ctrl-C, `ros2 launch` shutting down) and by
SIGTERM (a process manager): its collision objects are removed from MoveIt's planning scene before it
exits, within 2 s and with code 0, and no Fast DDS shared-memory segment is left in /dev/shm."""
from __future__ import annotations

import os
import random
import signal
import time
from pathlib import Path

import pytest
import yaml

from launch_stand_in import NODE_EXE, LaunchFile, node_command
from megapose_core.examples import bundled_example
from megapose_ros.benchmarks.restarts import SHM, fast_dds_files
from megapose_ros.client import PoseNodeClient, PoseNodeProcess, frame_messages, ros_process_env
from megapose_ros.fastdds_profiles import profile_chosen_elsewhere


@pytest.mark.timeout(240)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_launched_node_removes_its_collision_objects_when_stopped(monkeypatch, tmp_path, sig):
    from moveit_msgs.msg import CollisionObject
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    assert NODE_EXE.is_file(), "run `bash scripts/setup.sh` (colcon build) first"
    ex = bundled_example()
    objects = ex.frames[0]["objects"]
    boxes = [(o["label"], tuple(float(v) for v in o["bbox_obj"]), 0.9) for o in objects]
    params_file = tmp_path / "params.yaml"   # a user's params file: reliable inputs for this client
    params_file.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"reliable_qos": True,
                                                                       "diagnostics_period_s": 0.2}}}))
    node = LaunchFile(monkeypatch).node(params_file=str(params_file), meshes_dir=str(ex.meshes_dir),
                                        model="geometric", use_depth="true", mode="estimate",
                                        publish_collision_objects="true")
    domain = random.randint(100, 199)
    log_path = tmp_path / "node.log"
    # SIGTERM: the node in a plain environment, with its own Fast DDS profile (megapose_ros.fastdds_profiles);
    # SIGINT: in the client's (shared-memory transport), as the other tests run it.
    env = ros_process_env(domain, local_transport=sig == signal.SIGINT)
    assert ("FASTRTPS_DEFAULT_PROFILES_FILE" in env) == (sig == signal.SIGINT) or profile_chosen_elsewhere(os.environ)
    scene = []
    with PoseNodeProcess({}, env, command=node_command(node, tmp_path), log_path=log_path) as proc, \
            PoseNodeClient(domain, reliable=True, use_depth=True) as client:
        client.node.create_subscription(CollisionObject, "/collision_object", scene.append,
                                        QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        assert client.wait_ready(90) == "ready", log_path.read_text()[-2000:]
        assert client.wait_for(lambda: client.node.count_publishers("/collision_object") == 1, 10)
        stamp = 1_700_000_000 * 1_000_000_000
        client.publish(frame_messages(stamp, ex.frame_rgb(0), ex.K, boxes, ex.frame_depth(0), "camera_optical"))
        result = client.wait_frame(stamp, 60)
        assert result is not None and len(result.objects) == len(objects), log_path.read_text()[-2000:]
        assert client.wait_for(lambda: len(scene) >= len(objects), 10), len(scene)
        added = sorted(m.id for m in scene if m.operation == CollisionObject.ADD)
        assert len(added) == len(objects) and len(scene) == len(objects)
        code, elapsed = proc.stop(sig)
        assert client.wait_for(lambda: len(scene) >= 2 * len(objects), 5), [(m.operation, m.id) for m in scene]
        removed = sorted(m.id for m in scene[len(objects):] if m.operation == CollisionObject.REMOVE)
    log = log_path.read_text()
    assert removed == added, (removed, added, log[-2000:])
    assert code == 0 and elapsed < 2.0, (code, elapsed, log[-2000:])
    assert f"{signal.Signals(sig).name}: stopping" in log and "not acknowledged" not in log, log[-2000:]
    assert "Traceback" not in log


def test_node_profile_only_where_the_user_has_none(tmp_path):
    from megapose_ros.fastdds_profiles import COLLISION_WRITER_PROFILE, use_node_profile
    env = {}
    assert use_node_profile(env) is True
    text = Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"]).read_text()
    assert text == COLLISION_WRITER_PROFILE and '<data_writer profile_name="/collision_object">' in text
    assert "is_default_profile" not in text            # nothing else of the participant changes
    for mine in ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/my.xml"}, {"FASTDDS_DEFAULT_PROFILES_FILE": "/my.xml"},
                 {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}):
        env = dict(mine)
        assert use_node_profile(env) is False and env == mine


@pytest.mark.timeout(240)
@pytest.mark.skipif(not SHM.is_dir(), reason="no /dev/shm here")
def test_ten_restarts_leave_no_shared_memory_behind(monkeypatch, tmp_path):
    """The launched node started and stopped 10 times, SIGINT and SIGTERM in turn, each time once it is up
    (its participant and its segments created): no more Fast DDS files in /dev/shm after than before
    (Fast DDS may even delete some stale ones of processes gone before)."""
    node = LaunchFile(monkeypatch).node(meshes_dir=str(tmp_path / "none"))   # up at once, then reports failed
    cmd = node_command(node, tmp_path)
    env = ros_process_env(random.randint(100, 199))
    before = set(fast_dds_files())
    during = []
    for i in range(10):
        log_path = tmp_path / f"node_{i}.log"
        with PoseNodeProcess({}, env, command=cmd, log_path=log_path) as proc:
            deadline = time.monotonic() + 60
            while "estimator setup failed" not in proc.log_text() and time.monotonic() < deadline:
                time.sleep(0.1)
            during.append(len(set(fast_dds_files()) - before))
            code, elapsed = proc.stop(signal.SIGINT if i % 2 == 0 else signal.SIGTERM)
        assert code == 0 and elapsed < 2.0, (i, code, elapsed, log_path.read_text()[-1500:])
    after = set(fast_dds_files())
    assert min(during) > 0   # each node did have segments of its own while it ran
    assert len(after) <= len(before), sorted(after - before)
