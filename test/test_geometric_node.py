"""The installed node with the training-free geometric model on the bundled example (colour + depth over
real DDS, its own process): real poses from the first frame, tracking, recovery after ~/reset; and the
node refusing to start it without depth."""
import random
import subprocess

import numpy as np
import pytest

from megapose_core.examples import bundled_example
from megapose_core.models.embedded import embedded_model_installed
from megapose_ros.client import PoseNodeClient, PoseNodeProcess, frame_messages, ros_process_env
from msg_adapters.image import numpy_to_image
from ros_helpers import REPO

NODE_EXE = REPO / "install" / "megapose_ros" / "lib" / "megapose_ros" / "pose_node"
WAIT_S = 90.0


def _errors(result, frame):
    """{label: (translation error mm, rotation error deg)} of a node output against the example's GT."""
    gt = {o["label"]: np.asarray(o["TCO"]) for o in frame["objects"]}
    out = {}
    for o in result.objects:
        T = np.asarray(o["TCO"])
        cos = (np.trace(T[:3, :3].T @ gt[o["label"]][:3, :3]) - 1) / 2
        out[o["label"]] = (1000 * np.linalg.norm(T[:3, 3] - gt[o["label"]][:3, 3]),
                           float(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
    return out


@pytest.mark.timeout(240)
def test_node_geometric_estimates_tracks_and_recovers_after_reset(tmp_path):
    assert NODE_EXE.is_file(), "run `bash scripts/setup.sh` (colcon build) first"
    ex = bundled_example()
    labels = [o["label"] for o in ex.frames[0]["objects"]]
    domain = random.randint(100, 199)
    # model:=default: while no trained default is installed, the node runs 'geometric' and says so.
    params = {"meshes_dir": str(ex.meshes_dir), "model": "default", "use_depth": True, "mode": "track",
              "so3_grid_size": 72, "reliable_qos": True, "diagnostics_period_s": 0.2,
              "detections_wall_timeout_s": 0.3}   # a frame sent without boxes goes on without them
    node = PoseNodeProcess(params, ros_process_env(domain), executable=NODE_EXE, log_path=tmp_path / "node.log")
    try:
        with PoseNodeClient(domain, reliable=True, use_depth=True) as client:
            assert client.wait_ready(WAIT_S) == "ready", (client.diagnostics, node.log_text()[-2000:])
            if not embedded_model_installed():
                assert client.diagnostics["model"] == "geometric"
                assert "geometric" in client.diagnostics["model_note"]
                assert "runs the training-free RGB-D model 'geometric'" in node.log_text()
            stamp = 1_700_000_000 * 1_000_000_000

            def send(i, with_boxes=True, depth_mm=False, expect=None):
                nonlocal stamp
                stamp += 100_000_000
                boxes = [(o["label"], tuple(float(v) for v in o["bbox_obj"]), 1.0)
                         for o in ex.frames[i]["objects"]] if with_boxes else None
                msgs = frame_messages(stamp, ex.frame_rgb(i), ex.K, boxes, ex.frame_depth(i), "camera_optical")
                if depth_mm:   # a 16UC1 camera (millimetres) instead of 32FC1 metres
                    mm = np.round(ex.frame_depth(i) * 1000).astype(np.uint16)
                    msgs["depth"] = numpy_to_image(mm, "16UC1", msgs["image"].header)
                client.publish(msgs)
                result = client.wait_frame(stamp, WAIT_S)
                assert result is not None, (i, client.diagnostics, node.log_text()[-2000:])
                assert len(result.objects) == (len(labels) if expect is None else expect), result.objects
                for label, (e_t, e_r) in _errors(result, ex.frames[i]).items():
                    assert e_t < 5 and e_r < 3, (i, label, e_t, e_r)
                for o in result.objects:
                    assert 0.3 < o["score"] <= 1.0
                return {o["label"]: o["id"] for o in result.objects}

            def steps():
                v = client.wait_diagnostics(lambda v: v.get("last_frame_stamp_ns") == str(stamp), 10.0)
                assert v is not None, client.diagnostics
                return int(v["estimate_steps"]), int(v["track_steps"])

            # One new object's full estimate per frame (max_new_objects_per_frame = 1): the first pose
            # after one estimate; the others follow while the ones found are tracked.
            first = send(0, expect=1)
            assert steps() == (1, 0)
            assert int(client.diagnostics["objects_waiting_first_estimate"]) == 2
            second = send(1, expect=2)
            assert second.items() >= first.items()
            ids = send(2)
            assert ids.items() >= second.items() and steps() == (3, 2)
            assert int(client.diagnostics["objects_waiting_first_estimate"]) == 0
            assert send(3) == ids and send(4, with_boxes=False) == ids     # tracked, with and without boxes
            assert steps() == (3, 4)
            assert client.reset()
            new_ids = send(5, expect=1)                                   # estimated again from the boxes
            assert steps() == (4, 4) and set(new_ids.values()).isdisjoint(ids.values())
            new_ids = send(6, depth_mm=True, expect=2)
            assert steps() == (5, 5)
    finally:
        code, _ = node.stop()
    assert code == 0, node.log_text()[-3000:]
    assert "Traceback" not in node.log_text()


@pytest.mark.timeout(60)
def test_node_refuses_geometric_without_depth(tmp_path):
    ex = bundled_example()
    domain = random.randint(100, 199)
    proc = subprocess.run([str(NODE_EXE), "--ros-args", "-p", f"meshes_dir:={ex.meshes_dir}", "-p",
                           "model:=geometric", "-p", "use_depth:=false"], env=ros_process_env(domain),
                          capture_output=True, text=True, timeout=50)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "use_depth:=true" in proc.stdout + proc.stderr
