"""``megapose-bench``: the benchmarks of ``megapose_core`` (render, eval_score, pipeline, train) and the one
of the running node over real topics (``node``, :mod:`megapose_ros.benchmarks.node`) and of a node restarted
again and again (``restarts``, :mod:`megapose_ros.benchmarks.restarts`)."""
from __future__ import annotations

import sys

from megapose_core.cli.bench import BENCHMARKS, main as core_main

NODE_BENCHMARKS = {"node": "megapose_ros.benchmarks.node", "restarts": "megapose_ros.benchmarks.restarts"}


def main(argv: list[str] | None = None) -> int:
    return core_main(argv, {**BENCHMARKS, **NODE_BENCHMARKS})


if __name__ == "__main__":
    sys.exit(main())
