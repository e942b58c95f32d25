"""megapose-demo end to end (the node in its own process, real topics) on frames of the bundled example:
with small random ResNet-18 runs, with its default (the training-free geometric model on the example's
depth while no trained default is installed: real poses), and that fallback itself."""
import json
import random
import subprocess
import sys

import numpy as np
import pytest

import ros_helpers
from ros_helpers import REPO


@pytest.mark.timeout(240)
def test_demo_writes_poses_and_overlays(small_runs, tmp_path):
    out = tmp_path / "demo_out"
    domain = random.randint(100, 199)
    cmd = [sys.executable, "-m", "megapose_ros.demo", "--out", str(out), "--frames", "3",
           "--labels", "obj_000250", "--so3-grid-size", "72", "--n-refiner-iterations", "1",
           "--coarse-run-dir", str(small_runs[0]), "--refiner-run-dir", str(small_runs[1]),
           "--domain-id", str(domain), "--timeout-s", "150"]
    proc = subprocess.run(cmd, env=ros_helpers.ros_env(domain), cwd=REPO, capture_output=True, text=True, timeout=220)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-4000:]
    data = json.loads((out / "poses.json").read_text())
    frames = data["frames"]
    assert [f["frame"] for f in frames] == [0, 1, 2]
    stamps = [f["stamp"]["sec"] * 10**9 + f["stamp"]["nanosec"] for f in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == 3
    ids = set()
    for f in frames:
        (obj,) = f["objects"]
        assert obj["label"] == "obj_000250"
        T = np.asarray(obj["TCO"])
        assert T.shape == (4, 4) and np.isfinite(T).all() and T[2, 3] > 0
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)
        assert np.isfinite(obj["translation_error_mm"]) and 0 <= obj["rotation_error_deg"] <= 180
        ids.add(obj["id"])
    assert len(ids) == 1  # one track across the frames
    s = data["summary"]
    assert s["frames_with_poses"] == 3 and s["poses"] == 3 and s["node_exit_code"] == 0
    assert s["estimate_steps"] >= 1 and s["track_steps"] >= 1
    assert sorted(p.name for p in out.glob("overlay_*.png")) == [f"overlay_{i:06d}.png" for i in range(3)]
    import cv2
    panel = cv2.imread(str(out / "overlay_000000.png"))
    assert panel.shape == (480, 3 * 640, 3)
    assert "3/3 frames, 3 poses; median error" in proc.stdout and "Hz" in proc.stdout
    assert "Traceback" not in text and "Traceback" not in (out / "node.log").read_text()


@pytest.mark.timeout(240)
def test_demo_default_gives_real_poses(tmp_path):
    out = tmp_path / "demo_out"
    domain = random.randint(100, 199)
    cmd = [sys.executable, "-m", "megapose_ros.demo", "--out", str(out), "--frames", "4", "--no-overlays",
           "--so3-grid-size", "72", "--domain-id", str(domain), "--timeout-s", "150", "--json"]
    proc = subprocess.run(cmd, env=ros_helpers.ros_env(domain), cwd=REPO, capture_output=True, text=True, timeout=220)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-4000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    from megapose_core.models.embedded import embedded_model_installed
    if not embedded_model_installed():
        assert summary["model"] == "geometric" and "NOTICE" in proc.stdout and summary["use_depth"]
    assert summary["frames_with_poses"] == 4 and summary["poses"] == 12
    assert summary["median_err_mm"] <= 5 and summary["median_err_deg"] <= 3
    assert summary["first_frame_s"] > 0 and summary["track_hz"] > 0
    errors = [o["translation_error_mm"] for f in json.loads((out / "poses.json").read_text())["frames"]
              for o in f["objects"]]
    assert len(errors) == 12 and max(errors) < 10


def test_missing_embedded_model_falls_back_to_geometric(monkeypatch, tmp_path):
    from megapose_core.estimators import resolve_model
    from megapose_ros import demo
    from megapose_core.models import embedded
    monkeypatch.setattr(embedded, "embedded_run_dirs", lambda: (tmp_path / "c", tmp_path / "r"))
    model, notice = demo.resolve_model("default")
    assert model == "geometric" and "NOTICE" in notice and "no trained default model is installed" in notice
    assert demo.resolve_model("megapose-1.0-RGB") == ("megapose-1.0-RGB", None)
    assert resolve_model("default", use_depth=False).name == "default"
    for d in ("c", "r"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "checkpoint.pth.tar").write_bytes(b"x")
    assert demo.resolve_model("default") == ("default", None)
    assert resolve_model("default", use_depth=True).name == "default"
    assert demo.build_parser().parse_args([]).out == demo.DEFAULT_OUT
