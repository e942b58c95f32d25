"""Where the time of one tracking step goes: the geometric model tracking one object of LM-O image 3 (the
step `megapose-bench pipeline --model geometric` times as ``track_iter_ms``), first timed plainly (median
of --steps), then under cProfile: the package's functions by time per step (cumulative, with the
profiler's own overhead, so the shares matter more than the sums).

    python scripts/profile_track.py [--data ../shared] [--threads 2] [--steps 300]
"""
from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time

from megapose_core.openmp_env import prefer_short_openmp_spin


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="a shared/ folder holding data/lmo")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rows", type=int, default=18)
    args = parser.parse_args()
    prefer_short_openmp_spin()   # as the node and megapose-bench do
    from megapose_core.benchmarks.lmo_scene import lmo_frame, lmo_image3_poses
    from megapose_core.estimators import create_estimator
    from megapose_core.runtime import configure_runtime
    threads = configure_runtime(args.threads)
    meshes_dir, rgb, depth, K, _ = lmo_frame(args.data)
    label = "obj_000005"
    start = lmo_image3_poses(meshes_dir, [label])[label]
    start[:3, 3] += [0.005, -0.004, 0.01]
    est = create_estimator(meshes_dir, model="geometric", use_depth=True, labels=[label], num_threads=threads)

    def step():
        est.track(rgb, K, [(label, start)], depth=depth, n_refiner_iterations=1)
    for _ in range(20):
        step()
    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    print(f"track step, one object, {threads} threads: median {1000 * statistics.median(times):.2f} ms")
    profile = cProfile.Profile()
    profile.enable()
    for _ in range(args.steps):
        step()
    profile.disable()
    stats = pstats.Stats(profile).stats
    rows = []
    for (path, line, name), (_, calls, _, cumulative, _) in stats.items():
        if "megapose_core" in path:
            module = path.split("megapose_core/")[-1].replace("/", ".").removesuffix(".py")
            rows.append((cumulative / args.steps * 1000, calls / args.steps, f"{module}.{name}"))
    total = max(r[0] for r in rows)
    print(f"{'ms/step':>8} {'share':>6} {'calls':>6}  function (cProfile, cumulative)")
    for ms, calls, name in sorted(rows, reverse=True)[:args.rows]:
        print(f"{ms:8.3f} {ms / total:6.0%} {calls:6.1f}  {name}")


if __name__ == "__main__":
    main()
