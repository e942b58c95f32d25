"""The installed node with no detector (detections_source depth) on the bundled example over real DDS: no
detections publisher, the node finds the objects in the depth image itself, publishes their poses on
~/poses and what it tried on ~/proposals; in mode track it tracks what it found and searches again in the
background. Started without use_depth it refuses with the reason."""
import random
import subprocess
import time

import numpy as np
import pytest

from megapose_core.examples import bundled_example
from megapose_ros.client import PoseNodeClient, PoseNodeProcess, ros_process_env
from ros_helpers import REPO

NODE_EXE = REPO / "install" / "megapose_ros" / "lib" / "megapose_ros" / "pose_node"
WAIT_S = 120.0


def _errors_mm(result, frame) -> dict:
    gt = {o["label"]: np.asarray(o["TCO"]) for o in frame["objects"]}
    return {o["label"]: 1000 * float(np.linalg.norm(np.asarray(o["TCO"])[:3, 3] - gt[o["label"]][:3, 3]))
            for o in result.objects}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("mode", ["estimate", "track"])
def test_node_finds_the_objects_without_a_detector(tmp_path, mode):
    assert NODE_EXE.is_file(), "run `bash scripts/setup.sh` (colcon build) first"
    ex = bundled_example()
    domain = random.randint(100, 199)
    params = {"meshes_dir": str(ex.meshes_dir), "model": "geometric", "use_depth": True, "mode": mode,
              "detections_source": "depth", "search_period_s": 0.5, "reliable_qos": True,
              "diagnostics_period_s": 0.2}
    node = PoseNodeProcess(params, ros_process_env(domain), executable=NODE_EXE, log_path=tmp_path / "node.log")
    try:
        with PoseNodeClient(domain, reliable=True, use_depth=True, detections=False) as client:
            assert client.wait_ready(WAIT_S) == "ready", (client.diagnostics, node.log_text()[-2000:])
            assert "detections" not in client.publishers
            stamp = 1_700_000_000 * 1_000_000_000
            found = {}
            for i in range(8):
                stamp += 100_000_000
                client.publish_frame(stamp, ex.frame_rgb(i), ex.K, None, ex.frame_depth(i), "camera_optical")
                result = client.wait_frame(stamp, WAIT_S)
                assert result is not None, (i, client.diagnostics, node.log_text()[-2000:])
                for label, err in _errors_mm(result, ex.frames[i]).items():
                    assert err < 5, (i, label, err)
                found.update({o["label"]: o["score"] for o in result.objects})
                if mode == "track" and len(found) >= 2 and i >= 3:
                    break
                time.sleep(0.3)   # the background search gets time on the CPU
            # Two of the three objects: the third is cut by the image border (not searched).
            assert len(found) >= 2 and all(s >= 0.3 for s in found.values()), found
            with_proposals = [f for f in client.frames.values() if f.proposals is not None]
            assert with_proposals, "nothing on ~/proposals"
            proposals = with_proposals[0].proposals.detections
            assert proposals and all(d.results[0].hypothesis.class_id in found or d.results[0].hypothesis.score < 1
                                     for d in proposals)
            last = str(stamp)
            values = client.wait_diagnostics(lambda v: v.get("last_frame_stamp_ns") == last, 10.0)
            assert values is not None and values["detections_source"] == "depth", client.diagnostics
            if mode == "track":
                assert int(values["search_runs"]) >= 1 and int(values["track_steps"]) >= 1, values
            # A frame without usable depth: no search, no output for it, the problem named.
            stamp += 100_000_000
            client.publish_frame(stamp, ex.frame_rgb(0), ex.K, None, np.zeros_like(ex.frame_depth(0)), "camera_optical")
            assert client.wait_frame(stamp, 3.0) is None
            named = client.wait_diagnostics(lambda v: int(v.get("problems_depth", 0)) >= 1, 10.0)
            assert named is not None and "depth" in named["last_error"], client.diagnostics
            # A search is running (a frame every 0.1 s, one due every 0.5 s) when the node is stopped.
            for _ in range(6):
                stamp += 100_000_000
                client.publish_frame(stamp, ex.frame_rgb(1), ex.K, None, ex.frame_depth(1), "camera_optical")
                time.sleep(0.1)
    finally:
        code, stop_s = node.stop()
    assert code == 0, node.log_text()[-3000:]
    assert stop_s < 2.0                 # a search never holds up the shutdown


@pytest.mark.timeout(60)
def test_search_without_depth_is_refused_at_start():
    ex = bundled_example()
    proc = subprocess.run([str(NODE_EXE), "--ros-args", "-p", f"meshes_dir:={ex.meshes_dir}", "-p", "model:=geometric",
                           "-p", "detections_source:=depth"], env=ros_process_env(random.randint(100, 199)),
                          capture_output=True, text=True, timeout=50)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "detections_source depth finds the objects in the depth image: set use_depth:=true" in proc.stdout + proc.stderr
