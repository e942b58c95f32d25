"""Training throughput on this machine: refiner (and coarse) training samples/s, data-generation scenes/s.

Defaults: the embedded model's recipe (``EMBEDDED_BACKBONE`` on ``EMBEDDED_RENDER_SIZE`` crops, object
regions cut once per image and cached, autocast as ``--amp auto`` picks for this CPU).
``--render-size 240 320 --no-object-region`` times the official input size on whole images.

A tiny procedural BOP dataset is written to a temporary folder (480 x 640 images, the generator's
default size) and the real training steps are timed (data loading, augmentation, render-and-compare
inputs, forward, backward, Adam step), after ``--warmup`` untimed steps; the best of ``--repeats``
timed windows is reported (other processes share the CPU). Data generation: the synthetic generator's
``measure_throughput`` (same renderer), or null with a note when it is unavailable.

Rates are images (samples) per second; each is the best single step (``*_median``: the median step),
since other processes may share the CPU. ``refiner_train_samples_per_s`` counts samples trained with
all ``--n-iterations`` iterations; ``refiner_train_sample_iterations_per_s`` is the 1-iteration rate.
``refiner_step_ms`` splits the median refiner step into data, inputs (crops + renders) and network
(forward + backward + loss + Adam).
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time


def add_arguments(parser):
    from megapose_core.models.embedded import EMBEDDED_BACKBONE, EMBEDDED_RENDER_SIZE
    parser.add_argument("--batch-size", type=int, default=16, help="refiner images per step")
    parser.add_argument("--coarse-batch-size", type=int, default=4, help="coarse images per step (x 6 hypotheses)")
    parser.add_argument("--n-iterations", type=int, default=3, help="refiner iterations per sample")
    parser.add_argument("--backbone", default=EMBEDDED_BACKBONE)
    parser.add_argument("--render-size", type=int, nargs=2, default=list(EMBEDDED_RENDER_SIZE), metavar=("H", "W"),
                        help="crop / render size (official 240 320)")
    parser.add_argument("--no-object-region", action="store_true",
                        help="samples are whole images (no object region cut once and cached)")
    parser.add_argument("--amp", choices=("auto", "bf16", "off"), default="auto",
                        help="CPU autocast (auto: bf16 where the CPU runs it natively, else float32)")
    parser.add_argument("--steps", type=int, default=3, help="timed steps (x --repeats); best and median reported")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--no-coarse", action="store_true")
    parser.add_argument("--no-data-generation", action="store_true")
    parser.add_argument("--data-scenes", type=int, default=1, help="scenes generated for the data-generation rate")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")


class _PartTimer:
    """Wall time spent in ``build_network_inputs`` while a step runs (the rest is network + loss + Adam)."""

    def __init__(self, module):
        self.module, self.seconds = module, 0.0
        self.inner = module.build_network_inputs

    def __enter__(self):
        def timed(*a, **k):
            t = time.perf_counter()
            try:
                return self.inner(*a, **k)
            finally:
                self.seconds += time.perf_counter() - t
        self.module.build_network_inputs = timed
        return self

    def __exit__(self, *exc):
        self.module.build_network_inputs = self.inner


def _time_steps(model, step, data, batch_size, amp, warmup, steps, repeats, step_module):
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
        t0 = time.perf_counter()
        batch = next(batches)
        t1 = time.perf_counter()
        with _PartTimer(step_module) as inputs:
            opt.zero_grad(set_to_none=True)
            step(StepContext(model, precision, rng, 1.0, torch.device("cpu"), channels_last=True), batch)
            opt.step()
        t2 = time.perf_counter()
        return t2 - t0, (t1 - t0, inputs.seconds, t2 - t1 - inputs.seconds)

    for _ in range(warmup):
        one()
    runs = sorted((one() for _ in range(steps * repeats)), key=lambda r: r[0])
    median = runs[len(runs) // 2]
    parts = {name: round(1e3 * v, 1) for name, v in zip(("data", "inputs", "network"), median[1])}
    # Best step (closest to an idle CPU: other processes share it) and median step.
    return batch_size / runs[0][0], batch_size / median[0], parts, precision.mode


def run(args) -> dict:
    import torch

    from megapose_core.benchmarks.pipeline import cpu_flags
    from megapose_core.inference.stages import layout_of
    from megapose_core.meshes import MeshDatabase
    from megapose_core.models import config_from_dict, create_pose_model
    from megapose_core.training import coarse_training, refiner_training
    from megapose_core.training.augmentation import AugmentationConfig
    from megapose_core.training.bop_samples import BopTrainingData, procedural_meshes, write_demo_bop_dataset
    from megapose_core.training.coarse_training import CoarseRecipe, CoarseStep, coarse_config_dict
    from megapose_core.training.distributed import LoopOptions, process_renderer
    from megapose_core.training.refiner_training import (RefinerRecipe, RefinerStep, init_pose_head_identity,
                                                         object_region_of, refiner_config_dict)

    if args.threads:
        torch.set_num_threads(args.threads)
    render_size = tuple(args.render_size)
    tmp = tempfile.mkdtemp(prefix="megapose_train_bench_")
    out = {"benchmark": "train", "backbone": args.backbone, "render_size": list(render_size),
           "object_region": None, "refiner_batch_size": args.batch_size,
           "refiner_n_iterations": args.n_iterations, "cpu_threads": torch.get_num_threads(),
           "cpu_count": os.cpu_count(), "cpu_flags": cpu_flags(), "device": "cpu"}
    try:
        meshes = procedural_meshes(4, seed=0)
        renderer = process_renderer(MeshDatabase(meshes))
        out["gl_backend"] = renderer.backend
        write_demo_bop_dataset(tmp, renderer, meshes, n_scenes=2, images_per_scene=4, objects_per_image=3,
                               hw=(480, 640), seed=0)
        region = None if args.no_object_region else object_region_of(render_size)
        out["object_region"] = list(region) if region else None
        data = BopTrainingData([tmp], augmentation=AugmentationConfig(), object_region=region,
                               cache_mb=512 if region else 0)
        mesh_db = data.mesh_database()
        renderer.add_meshes(mesh_db)
        opts = LoopOptions(run_dir=tmp, batch_size=args.batch_size, max_steps=1)

        def recipe(n_iterations):
            return RefinerRecipe(backbone=args.backbone, n_iterations=n_iterations, add_iteration_fraction=0,
                                 render_size=render_size)
        model = create_pose_model(config_from_dict(refiner_config_dict(recipe(args.n_iterations), opts, [tmp])))
        init_pose_head_identity(model)

        def timed(key, model, step, batch_size, module):
            best, median, parts, amp = _time_steps(model, step, data, batch_size, args.amp, args.warmup, args.steps,
                                                   args.repeats, module)
            out[key] = round(best, 3)
            out[key + "_median"] = round(median, 3)
            return parts, amp

        step = RefinerStep(recipe(args.n_iterations), data, mesh_db, renderer, layout_of(model))
        out["refiner_step_ms"], out["amp"] = timed("refiner_train_samples_per_s", model, step, args.batch_size,
                                                   refiner_training)
        timed("refiner_train_sample_iterations_per_s", model,
              RefinerStep(recipe(1), data, mesh_db, renderer, layout_of(model)), args.batch_size, refiner_training)
        if not args.no_coarse:
            crecipe = CoarseRecipe(backbone=args.backbone, render_size=render_size)
            cmodel = create_pose_model(config_from_dict(coarse_config_dict(crecipe, opts, [tmp])))
            cstep = CoarseStep(crecipe, mesh_db, renderer, layout_of(cmodel))
            out["coarse_step_ms"], _ = timed("coarse_train_samples_per_s", cmodel, cstep, args.coarse_batch_size,
                                             coarse_training)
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
