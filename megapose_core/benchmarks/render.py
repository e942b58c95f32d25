"""Renderer throughput: RGB + normals + depth views per second for one process (``megapose-bench render``).

Default workload: batches of 32 views at 240x320 (the refiner's crop size) of one LM-O mesh
(obj_000005, 45666 faces) when the shared data is there, else a procedural icosphere; random
rotations, the object framed like a MegaPose crop (its diameter spans 1/1.4 of the crop).
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

DEFAULT_MESH = Path("data/lmo/models/obj_000005.ply")  # inside the shared/ folder


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mesh", type=Path, default=None,
                        help="mesh file (default: LM-O obj_000005 from shared/ if present, else an icosphere)")
    parser.add_argument("--units", default="mm", help="units of --mesh: mm, cm or m (default mm)")
    parser.add_argument("--batch", type=int, default=32, help="views per render call (default 32)")
    parser.add_argument("--resolution", type=int, nargs=2, default=(240, 320), metavar=("H", "W"))
    parser.add_argument("--iterations", type=int, default=10, help="timed render calls (default 10)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed render calls first (default 2)")
    parser.add_argument("--torch-threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument("--lp-threads", type=int, default=None,
                        help="llvmpipe rasteriser threads (LP_NUM_THREADS; default: the driver's, = cores)")
    parser.add_argument("--no-depth-only", action="store_true", help="skip the depth-only measurement")


def _shared_dir() -> Path:
    repo = Path(__file__).resolve().parents[2]
    return Path(os.environ.get("MEGAPOSE_SHARED_DIR", repo.parent / "shared"))


def _load_mesh(args):
    """(Mesh, description) of the benchmark mesh: --mesh, else LM-O obj_000005, else an icosphere."""
    from megapose_core.meshes import Mesh, load_mesh
    if args.mesh is not None:
        return load_mesh(args.mesh, label="bench", units=args.units), str(args.mesh)
    lmo = _shared_dir() / DEFAULT_MESH
    if lmo.is_file():
        return load_mesh(lmo, label="bench", units="mm"), f"LM-O {lmo.stem} (shared/{DEFAULT_MESH})"
    import trimesh
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.05)  # 20480 faces, 10 cm
    n = len(sphere.vertices)
    mesh = Mesh(label="bench", path=None, vertices=np.asarray(sphere.vertices, np.float64),
                faces=np.asarray(sphere.faces, np.int64), vertex_colors=np.full((n, 4), 128, np.uint8),
                uv=None, texture=None, vertex_normals=np.asarray(sphere.vertex_normals, np.float64))
    return mesh, "procedural icosphere (subdivisions 5, radius 5 cm)"


def _crop_views(mesh, batch: int, height: int, width: int, seed: int = 0):
    """TCO [B, 4, 4] (random rotations, centred) and K [B, 3, 3] framing the mesh like a MegaPose crop."""
    import torch
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(batch, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                  np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                  np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)
    focal = 1.5 * width
    diameter = float(np.linalg.norm(mesh.extents))
    center = mesh.vertices.mean(axis=0)
    TCO = np.tile(np.eye(4), (batch, 1, 1))
    TCO[:, :3, :3] = R
    TCO[:, :3, 3] = np.array([0.0, 0.0, 1.4 * focal * diameter / min(height, width)]) - R @ center
    K = np.tile(np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]]), (batch, 1, 1))
    return torch.from_numpy(TCO), torch.from_numpy(K)


def _time_calls(fn, warmup: int, iterations: int) -> tuple[float, float, float]:
    """(median wall, best wall, median process CPU) seconds of one call."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(iterations):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(min(wall)), float(np.median(cpu))


def run(args) -> dict:
    if args.lp_threads is not None:
        os.environ["LP_NUM_THREADS"] = str(args.lp_threads)  # read when the GL context is created
    import torch
    torch.set_num_threads(args.torch_threads)
    from megapose_core.rendering import Renderer

    height, width = args.resolution
    mesh, mesh_name = _load_mesh(args)
    start = time.perf_counter()
    renderer = Renderer([mesh])
    setup_s = time.perf_counter() - start
    TCO, K = _crop_views(mesh, args.batch, height, width)
    labels = ["bench"] * args.batch
    load_before = os.getloadavg()[0]

    wall, best, cpu = _time_calls(lambda: renderer.render(labels, TCO, K, (height, width)), args.warmup, args.iterations)
    result = {
        "benchmark": "render",
        "views_per_s": round(args.batch / wall, 1),
        "ms_per_batch": round(wall * 1e3, 1),      # median
        "best_ms_per_batch": round(best * 1e3, 1),
        "cpu_ms_per_batch": round(cpu * 1e3, 1),  # all threads: the work, whatever the machine's load
        "outputs": "rgb+normals+depth",
        "backend": renderer.backend,
        "resolution": [height, width],
        "batch": args.batch,
        "mesh": mesh_name,
        "mesh_faces": int(len(mesh.faces)),
        "iterations": args.iterations,
        "torch_threads": args.torch_threads,
        "lp_num_threads": os.environ.get("LP_NUM_THREADS", "driver default"),
        "cpu_count": os.cpu_count(),
        "load_average_1min_before": round(load_before, 2),  # other processes share these cores
        "setup_s": round(setup_s, 2),
    }
    if not args.no_depth_only:
        wall_d, _, cpu_d = _time_calls(lambda: renderer.render_depth(labels, TCO, K, (height, width)),
                                       args.warmup, args.iterations)
        result["depth_only_views_per_s"] = round(args.batch / wall_d, 1)
        result["depth_only_cpu_ms_per_batch"] = round(cpu_d * 1e3, 1)
    renderer.close()
    return result
