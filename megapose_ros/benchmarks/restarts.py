"""A node restarted all day: the installed pose node started and stopped ``--restarts`` times (SIGINT and
SIGTERM in turn, as ``ros2 launch`` and a process manager stop it), each time with the geometric model on
the bundled RGB-D frame, its three objects put in MoveIt's planning scene (``publish_collision_objects``)
before the stop. Reports how long each stop took (signal -> process gone) and its exit codes, whether every
ADDed collision object got its REMOVE before the process ended, and the Fast DDS files in /dev/shm before
the first start and after the last stop: the names of those that are new (``shm_files_new``, their MiB in
``shm_mb_left``), how many went (stale ones Fast DDS deletes) and, for scale, how many files a running
node has of its own (``shm_files_during``). Before and after are counted without the client (this
process) running: it holds the segments of the ports it writes to."""
from __future__ import annotations

import random
import signal
import statistics
import time
from pathlib import Path

SHM = Path("/dev/shm")


def add_arguments(parser) -> None:
    parser.add_argument("--restarts", type=int, default=10, help="start/stop cycles")
    parser.add_argument("--builtin-transport", action="store_true",
                        help="the node and the client without megapose_ros.client's shared-memory profile "
                             "(the node then uses its own, megapose_ros.fastdds_profiles)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS domain (default: random in 100-199)")
    parser.add_argument("--startup-timeout-s", type=float, default=120.0)


def fast_dds_files() -> dict[str, int]:
    """Fast DDS's files in /dev/shm: name -> size (bytes); empty without /dev/shm."""
    if not SHM.is_dir():
        return {}
    out = {}
    for p in SHM.iterdir():
        if "fastrtps" in p.name or "fastdds" in p.name:
            try:
                out[p.name] = p.stat().st_size
            except OSError:   # deleted meanwhile
                pass
    return out


def run(args) -> dict:
    from moveit_msgs.msg import CollisionObject
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from megapose_core.examples import bundled_example
    from megapose_ros.client import PoseNodeClient, PoseNodeProcess, frame_messages, ros_process_env

    ex = bundled_example()
    objects = ex.frames[0]["objects"]
    boxes = [(o["label"], tuple(float(v) for v in o["bbox_obj"]), 0.9) for o in objects]
    domain = args.domain_id if args.domain_id is not None else random.randint(100, 199)
    local = not args.builtin_transport
    env = ros_process_env(domain, local_transport=local)
    params = {"meshes_dir": str(ex.meshes_dir), "model": "geometric", "use_depth": True, "mode": "estimate",
              "publish_collision_objects": True, "reliable_qos": True, "diagnostics_period_s": 0.2}
    stop_s, codes, complete, node_files = [], [], 0, []
    scene = []
    before = fast_dds_files()
    with PoseNodeClient(domain, reliable=True, use_depth=True, local_transport=local) as client:
        client.node.create_subscription(CollisionObject, "/collision_object", scene.append,
                                        QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        for i in range(args.restarts):
            with client._cond:
                client.diagnostics = {}   # the previous node's report is not this one's
            scene.clear()
            node = PoseNodeProcess(params, env)
            try:
                if client.wait_ready(args.startup_timeout_s) != "ready":
                    raise RuntimeError(f"restart {i}: the node did not get ready:\n{node.log_text()[-2000:]}")
                stamp = (1_700_000_000 + i) * 1_000_000_000
                client.publish(frame_messages(stamp, ex.frame_rgb(0), ex.K, boxes, ex.frame_depth(0),
                                              "camera_optical"))
                if client.wait_frame(stamp, 60) is None:
                    raise RuntimeError(f"restart {i}: no poses:\n{node.log_text()[-2000:]}")
                client.wait_for(lambda: len(scene) >= len(objects), 10)
                node_files.append(len(set(fast_dds_files()) - set(before)))
                added = sorted(m.id for m in scene if m.operation == CollisionObject.ADD)
                code, seconds = node.stop(signal.SIGINT if i % 2 == 0 else signal.SIGTERM)
                stop_s.append(seconds)
                codes.append(code)
                client.wait_for(lambda: len(scene) >= len(added) * 2, 3)
                removed = sorted(m.id for m in scene if m.operation == CollisionObject.REMOVE)
                complete += int(bool(added) and removed == added)
            finally:
                if node.alive():
                    node.stop(signal.SIGKILL)
    time.sleep(0.5)
    after = fast_dds_files()
    left = sorted(set(after) - set(before))
    return {"benchmark": "restarts", "restarts": args.restarts, "transport": "shm_profile" if local else "builtin",
            "exit_codes": sorted(set(codes)), "stop_s_median": round(statistics.median(stop_s), 3),
            "stop_s_max": round(max(stop_s), 3), "removes_complete": complete,
            "shm_files_before": len(before), "shm_files_after": len(after), "shm_files_new": left,
            "shm_files_gone": len(set(before) - set(after)),
            "shm_mb_left": round(sum(after[n] for n in left) / 2 ** 20, 2), "shm_files_during": max(node_files)}
