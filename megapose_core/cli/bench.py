"""``megapose-bench``: speed and memory benchmarks that print one JSON line (never timed tests).

Each sub-command lives in a module (``megapose_core/benchmarks/<name>.py``) as ``add_arguments(parser)``
and ``run(args) -> dict``; this module only dispatches and prints. The installed ``megapose-bench`` is
``megapose_ros.bench``, which adds the benchmark of the running node (``node``) to these.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

from megapose_core.openmp_env import prefer_short_openmp_spin

BENCHMARKS = {
    "render": "megapose_core.benchmarks.render",
    "eval_score": "megapose_core.benchmarks.eval_score",
    "pipeline": "megapose_core.benchmarks.pipeline",
    "train": "megapose_core.benchmarks.train",
}


def main(argv: list[str] | None = None, benchmarks: dict[str, str] = BENCHMARKS) -> int:
    """Parse ``argv``, run the benchmark it names (a key of ``benchmarks``: name -> module), print its JSON."""
    prefer_short_openmp_spin()  # before torch loads (see megapose_core.openmp_env); the node sets its own
    parser = argparse.ArgumentParser(prog="megapose-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="benchmark", required=True)
    modules = {}
    for name, module_name in benchmarks.items():
        module = importlib.import_module(module_name)
        modules[name] = module
        p = sub.add_parser(name, help=(module.__doc__ or name).strip().splitlines()[0])
        p.add_argument("--json", action="store_true", help="print only the JSON result line")
        module.add_arguments(p)
    args = parser.parse_args(argv)
    result = modules[args.benchmark].run(args)
    line = json.dumps(result, sort_keys=True)
    if not args.json:
        for key, value in sorted(result.items()):
            print(f"{key:>24}: {value}", file=sys.stderr)
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
