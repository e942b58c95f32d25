"""``megapose-train``: training tools; sub-commands ``data`` (synthetic BOP scenes), ``refiner``, ``coarse``, ``holdout``.

    megapose-train data --out DIR --n-scenes N --images-per-scene M --seed S [--split train|holdout]
                        [--resolution 480 640] [--max-objects K] ...

Each sub-command is ``add_<name>_arguments(parser)`` + ``run_<name>(args) -> int`` (or a module added to
:data:`SUBCOMMANDS`); ``data`` prints its throughput as one JSON line on stdout.
"""
from __future__ import annotations

import argparse
import json
import sys


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    from megapose_core.training.synthetic.config import SyntheticConfig
    d = SyntheticConfig()
    p.add_argument("--out", required=True, help="dataset folder (scenes in OUT/<split>_synt, meshes in OUT/models)")
    p.add_argument("--n-scenes", type=int, required=True, help="number of scenes to generate")
    p.add_argument("--images-per-scene", type=int, default=d.images_per_scene, help="camera views per scene")
    p.add_argument("--seed", type=int, default=d.seed, help="dataset seed (scene k depends on (seed, k) only)")
    p.add_argument("--first-scene", type=int, default=0, help="id of the first scene (regenerate / shard)")
    p.add_argument("--split", choices=("train", "holdout"), default=d.split,
                   help="objects: training split, or the held-out objects for evaluation")
    p.add_argument("--resolution", type=int, nargs=2, metavar=("H", "W"), default=list(d.resolution))
    p.add_argument("--min-objects", type=int, default=d.min_objects)
    p.add_argument("--max-objects", type=int, default=d.max_objects, help="GT objects per scene at most")
    p.add_argument("--min-distractors", type=int, default=d.min_distractors)
    p.add_argument("--max-distractors", type=int, default=d.max_distractors,
                   help="objects without GT per scene at most")
    p.add_argument("--rgb-format", choices=("png", "jpg"), default=d.rgb_format)
    p.add_argument("--n-procedural", type=int, default=d.n_procedural, help="procedural objects in the catalogue")
    p.add_argument("--placement", choices=("physics", "stable"), default=d.placement,
                   help="physics: pybullet drops objects into a pile; stable: no physics engine, stable poses "
                        "side by side (machines without pybullet)")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="start no new scene after M minutes (at least one scene is made; rerun to go on)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_data(args: argparse.Namespace) -> int:
    from megapose_core.training.synthetic import SyntheticConfig, generate_dataset
    try:
        config = SyntheticConfig(seed=args.seed, split=args.split, images_per_scene=args.images_per_scene,
                                 resolution=tuple(args.resolution), min_objects=args.min_objects,
                                 max_objects=args.max_objects, min_distractors=args.min_distractors,
                                 max_distractors=args.max_distractors, rgb_format=args.rgb_format,
                                 n_procedural=args.n_procedural, placement=args.placement)
        if args.n_scenes < 0 or args.first_scene < 0:
            raise ValueError("--n-scenes and --first-scene must be >= 0")
        stats = generate_dataset(args.out, args.n_scenes, config, first_scene=args.first_scene,
                                 progress=not args.no_progress,
                                 max_seconds=None if args.max_minutes is None else 60 * args.max_minutes)
    except ValueError as exc:
        print(f"megapose-train data: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(stats, sort_keys=True))
    return 0


def _lazy(module: str, attr: str):
    """A sub-command function imported only when used (torch, the renderer...)."""
    def call(*a, **k):
        import importlib
        return getattr(importlib.import_module(module), attr)(*a, **k)
    return call


SUBCOMMANDS = {
    "data": (add_data_arguments, run_data, "generate synthetic training scenes in BOP format"),
    "refiner": (_lazy("megapose_core.training.refiner_training", "add_arguments"),
                _lazy("megapose_core.training.refiner_training", "run"),
                "train a refiner (render & compare, disentangled point-matching loss; torchrun/DDP ready)"),
    "coarse": (_lazy("megapose_core.training.coarse_training", "add_arguments"),
               _lazy("megapose_core.training.coarse_training", "run"),
               "train a coarse model (1 positive vs. many negatives, binary cross-entropy; torchrun/DDP ready)"),
    "holdout": (_lazy("megapose_core.training.holdout_eval", "add_arguments"),
                _lazy("megapose_core.training.holdout_eval", "run"),
                "evaluate a run on held-out synthetic objects (refiner errors after 1 / 5 iterations, coarse "
                "top-1); appends RUN/holdout.csv, draws holdout_curves.png"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="megapose-train", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (add_arguments, _, help_text) in SUBCOMMANDS.items():
        add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    args = parser.parse_args(argv)
    return SUBCOMMANDS[args.command][1](args)


if __name__ == "__main__":
    sys.exit(main())
