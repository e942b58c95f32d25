"""`megapose-bench node` end to end, short (the node in its own process, best-effort topics at 30 Hz, the
bundled example, small random ResNet-18 runs, a 3-second soak): the result has every field and sane values."""
import argparse
import random

import pytest


@pytest.mark.timeout(240)
def test_node_benchmark_short_run(tmp_path, monkeypatch):
    from megapose_ros.benchmarks import node as bench_node
    from megapose_core.models import random_pose_model, save_run_dir
    save_run_dir(random_pose_model("coarse", seed=1, backbone_str="vanilla_resnet18"), tmp_path / "c")
    save_run_dir(random_pose_model("refiner", seed=2, backbone_str="vanilla_resnet18"), tmp_path / "r")
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    parser = argparse.ArgumentParser()
    bench_node.add_arguments(parser)
    args = parser.parse_args(["--soak-minutes", "0.05", "--so3-grid-size", "72", "--n-refiner-iterations", "1",
                              "--coarse-run-dir", str(tmp_path / "c"), "--refiner-run-dir", str(tmp_path / "r"),
                              "--domain-id", str(random.randint(100, 199)), "--startup-timeout-s", "120",
                              "--skip-first-pose"])
    r = bench_node.run(args)
    for key in ("track_hz", "latency_ms_median", "estimate_latency_ms", "dropped_frames", "rss_mb"):
        assert key in r, r
    assert r["node_exit_code"] == 0 and r["node_stop_s"] < 2.0, r
    assert r["frames_sent"] >= 60 and r["frames_with_poses"] >= 1, r
    assert r["estimate_latency_ms"] > 0 and r["node_estimate_steps"] >= 1, r
    assert r["rss_mb"] > 100 and r["rss_mb_ready"] > 100, r
    assert 0 <= r["dropped_frames"] < r["frames_sent"]
    # soak mode (3 s here): VmRSS at start and end, and its anonymous and shared-memory parts
    assert r["soak"] and len(r["rss_samples_mb"]) >= 2, r
    for prefix in ("rss", "rss_anon", "rss_shmem", "heap_in_use"):
        start, end = r[f"{prefix}_mb_start"], r[f"{prefix}_mb_end"]
        assert start > 0 and end > 0 and r[f"{prefix}_growth_mb"] == pytest.approx(end - start, abs=0.11), r
    assert r["python_blocks_start"] > 10_000 and r["python_blocks_end"] > 10_000, r
    assert r["heap_in_use_mb_end"] < r["rss_anon_mb_end"], r
    assert r["rss_anon_mb_end"] + r["rss_shmem_mb_end"] < r["rss_mb_end"], r
    # skipped stale frames are part of the dropped ones (never more than 1 in 2 in a row: see StaleFrameGate)
    assert r["skip_stale_frames"] is True and 0 <= r["node_frames_skipped_stale"] <= r["dropped_frames"], r
    assert r["first_pose_s"] is None and r["all_objects_s"] is None and r["first_pose_skipped"] == "--skip-first-pose", r


@pytest.mark.timeout(240)
def test_first_pose_phase_on_a_multi_object_lmo_frame(monkeypatch, lmo_dir):
    """The geometric model on LM-O image 3: the first pose after one object's estimate, all objects later."""
    import json
    from megapose_ros.benchmarks import node as bench_node
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    parser = argparse.ArgumentParser()
    bench_node.add_arguments(parser)
    args = parser.parse_args(["--so3-grid-size", "72", "--n-refiner-iterations", "2", "--rate-hz", "10",
                              "--data", str(lmo_dir.parents[1]), "--domain-id", str(random.randint(100, 198)),
                              "--startup-timeout-s", "120", "--first-pose-timeout-s", "150"])
    r = bench_node.first_pose_phase(args, "geometric", use_depth=True, local=True)
    infos = json.loads((lmo_dir / "test/000002/scene_gt_info.json").read_text())["3"]
    assert r["first_pose_n_objects"] == sum(i["visib_fract"] >= 0.3 for i in infos) >= 3
    print(r)
    assert 0 < r["first_pose_s"] < r["all_objects_s"], r
