"""Synthetic training data in BOP format: physically dropped, procedurally textured novel objects.

    from megapose_core.training.synthetic import SyntheticConfig, generate_dataset
    stats = generate_dataset("/data/synt", n_scenes=100, config=SyntheticConfig(seed=0, images_per_scene=8))
    # stats["images_per_s"], stats["scenes_per_s"]

CLI: ``megapose-train data --out DIR --n-scenes N --images-per-scene M --seed S``.

Modules (one concept each): ``seeding`` (random streams), ``textures`` (procedural images),
``shapes`` (procedural geometry), ``appearance`` (mesh colours / UV textures), ``catalog`` (obj_id →
mesh, held-out split), ``models_io`` (``models/`` folder), ``physics`` (pybullet drop), ``cameras``
(cameras and lights), ``floors`` (ground planes), ``layers`` (per-object crop renders),
``compositing`` (z-test, normals, shadows, shading, sensor effects), ``bop_scene`` (scene files,
atomic writes, resume), ``config`` (dataset options), ``generator`` (the pipeline and throughput).
"""
from megapose_core.training.synthetic.catalog import ObjectCatalog, SyntheticObject
from megapose_core.training.synthetic.config import SyntheticConfig
from megapose_core.training.synthetic.generator import (SyntheticGenerator, generate_dataset,
                                                        measure_throughput, split_dir)

__all__ = ["ObjectCatalog", "SyntheticObject", "SyntheticConfig", "SyntheticGenerator", "generate_dataset",
           "measure_throughput", "split_dir"]
