"""Training throughput on this machine: refiner (and coarse) training samples/s, data-generation scenes/s.

A tiny procedural BOP dataset is written to a temporary folder (480 x 640 images, the generator's
default size) and the real training steps are timed (data loading, augmentation, render-and-compare
inputs, forward, backward, Adam step), after ``--warmup`` untimed steps; the best of ``--repeats``
timed windows is reported (other processes share the CPU). Data generation: the synthetic generator's
``measure_throughput`` (same renderer), or null with a note when it is unavailable.

Rates are images (samples) per second; each is the best single step (``*_median``: the median step),
since other processes may share the CPU. ``refiner_train_samples_per_s`` counts samples trained with
all ``--n-iterations`` iterations; ``refiner_train_sample_iterations_per_s`` is the 1-iteration rate.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time


def add_arguments(parser):
    parser.add_argument("--batch-size", type=int, default=8, help="refiner images per step")
    parser.add_argument("--coarse-batch-size", type=int, default=4, help="coarse images per step (x 6 hypotheses)")
    parser.add_argument("--n-iterations", type=int, default=3, help="refiner iterations per sample")
    parser.add_argument("--backbone", default="resnet18")
    parser.add_argument("--steps", type=int, default=3, help="timed steps (x --repeats); best and median reported")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--fp32", action="store_true", help="also time the refiner in float32 (no autocast)")
    parser.add_argument("--no-coarse", action="store_true")
    parser.add_argument("--no-data-generation", action="store_true")
    parser.add_argument("--data-scenes", type=int, default=1, help="scenes generated for the data-generation rate")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")


def _time_steps(model, step, data, batch_size, amp, warmup, steps, repeats):
    import numpy as np
    import torch

    from megapose_core.training.bop_samples import batch_iterator
    from megapose_core.training.distributed import Precision, StepContext

    model.train()
    model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    precision = Precision(amp, torch.device("cpu"))
    batches = batch_iterator(data, batch_size, seed=0)
    rng = np.random.default_rng(0)

    def one():
        batch = next(batches)
        opt.zero_grad(set_to_none=True)
        step(StepContext(model, precision, rng, 1.0, torch.device("cpu"), channels_last=True), batch)
        opt.step()

    for _ in range(warmup):
        one()
    times = []
    for _ in range(steps * repeats):
        t = time.perf_counter()
        one()
        times.append(time.perf_counter() - t)
    times.sort()
    # Best step (closest to an idle CPU: other processes share it) and median step.
    return batch_size / times[0], batch_size / times[len(times) // 2]


def run(args) -> dict:
    import torch

    from megapose_core.inference.stages import layout_of
    from megapose_core.meshes import MeshDatabase
    from megapose_core.models import config_from_dict, create_pose_model
    from megapose_core.training.augmentation import AugmentationConfig
    from megapose_core.training.bop_samples import BopTrainingData, procedural_meshes, write_demo_bop_dataset
    from megapose_core.training.coarse_training import CoarseRecipe, CoarseStep, coarse_config_dict
    from megapose_core.training.distributed import LoopOptions, process_renderer
    from megapose_core.training.refiner_training import (RefinerRecipe, RefinerStep, init_pose_head_identity,
                                                         refiner_config_dict)

    if args.threads:
        torch.set_num_threads(args.threads)
    tmp = tempfile.mkdtemp(prefix="megapose_train_bench_")
    out = {"benchmark": "train", "backbone": args.backbone, "refiner_batch_size": args.batch_size,
           "refiner_n_iterations": args.n_iterations, "cpu_threads": torch.get_num_threads(),
           "cpu_count": os.cpu_count(), "device": "cpu"}
    try:
        meshes = procedural_meshes(4, seed=0)
        renderer = process_renderer(MeshDatabase(meshes))
        out["gl_backend"] = renderer.backend
        write_demo_bop_dataset(tmp, renderer, meshes, n_scenes=2, images_per_scene=4, objects_per_image=3,
                               hw=(480, 640), seed=0)
        data = BopTrainingData([tmp], augmentation=AugmentationConfig())
        mesh_db = data.mesh_database()
        renderer.add_meshes(mesh_db)
        opts = LoopOptions(run_dir=tmp, batch_size=args.batch_size, max_steps=1)

        recipe = RefinerRecipe(backbone=args.backbone, n_iterations=args.n_iterations, add_iteration_fraction=0)
        model = create_pose_model(config_from_dict(refiner_config_dict(recipe, opts, [tmp])))
        init_pose_head_identity(model)
        step = RefinerStep(recipe, data, mesh_db, renderer, layout_of(model))
        def timed(key, *a):
            best, median = _time_steps(*a, args.warmup, args.steps, args.repeats)
            out[key] = round(best, 3)
            out[key + "_median"] = round(median, 3)

        timed("refiner_train_samples_per_s", model, step, data, args.batch_size, "bf16")
        out["refiner_amp"] = "bf16"
        if args.fp32:
            timed("refiner_train_samples_per_s_fp32", model, step, data, args.batch_size, "off")
        one_iter = RefinerRecipe(backbone=args.backbone, n_iterations=1, add_iteration_fraction=0)
        timed("refiner_train_sample_iterations_per_s", model,
              RefinerStep(one_iter, data, mesh_db, renderer, layout_of(model)), data, args.batch_size, "bf16")
        if not args.no_coarse:
            crecipe = CoarseRecipe(backbone=args.backbone)
            cmodel = create_pose_model(config_from_dict(coarse_config_dict(crecipe, opts, [tmp])))
            cstep = CoarseStep(crecipe, mesh_db, renderer, layout_of(cmodel))
            timed("coarse_train_samples_per_s", cmodel, cstep, data, args.coarse_batch_size, "bf16")
            out["coarse_batch_size"] = args.coarse_batch_size
            out["coarse_n_hypotheses"] = crecipe.n_hypotheses
        out["data_generation_scenes_per_s"] = None
        out["data_generation_images_per_s"] = None
        if args.no_data_generation:
            out["data_generation_note"] = "skipped (--no-data-generation)"
        else:
            try:
                from megapose_core.training.synthetic import measure_throughput
            except Exception as exc:  # the generator is optional for this benchmark
                out["data_generation_note"] = f"synthetic generator unavailable: {type(exc).__name__}: {exc}"
            else:
                stats = measure_throughput(n_scenes=args.data_scenes, renderer=renderer)
                out["data_generation_scenes_per_s"] = stats.get("scenes_per_s")
                out["data_generation_images_per_s"] = stats.get("images_per_s")
                out["data_generation_resolution"] = stats.get("resolution")
                out["data_generation_note"] = (f"megapose_core.training.synthetic.measure_throughput, "
                                               f"{args.data_scenes} scene(s), setup {stats.get('setup_seconds')} s "
                                               "not counted")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
