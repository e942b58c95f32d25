"""Time to score a BOP19 results CSV (MSSD + MSPD, and optionally the full report) on this CPU.

Default input: the real MegaPose LM-O CSV on the shared LM-O folder (1445 targets); goal <= 30 s
for MSSD + MSPD.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

_SHARED = Path(os.environ.get("MEGAPOSE_SHARED_DIR", Path(__file__).resolve().parents[3] / "shared"))
_LMO = _SHARED / "data" / "lmo"
_CSV = next(iter(sorted((_SHARED / "data" / "megapose_reference_results").glob("cnos-fastsammegapose_lmo-test_*.csv"))),
            None) if (_SHARED / "data" / "megapose_reference_results").is_dir() else None


def add_arguments(parser):
    parser.add_argument("--bop-dir", type=Path, default=_LMO)
    parser.add_argument("--results", type=Path, default=_CSV)
    parser.add_argument("--repeats", type=int, default=3, help="MSSD + MSPD timings (best is reported)")
    parser.add_argument("--full", action="store_true", help="also time the full report (ADD family, Proj2D, VSD)")


def run(args) -> dict:
    import torch
    from megapose_core.evaluation import BopDataset, evaluate_bop19, read_bop19_csv

    if args.results is None:
        raise SystemExit("eval_score: no --results CSV given and none found in the shared folder")
    t0 = time.perf_counter()
    dataset = BopDataset(args.bop_dir)
    results = read_bop19_csv(args.results)
    t_read = time.perf_counter() - t0
    times = []
    report = None
    for _ in range(max(1, args.repeats)):
        dataset = BopDataset(args.bop_dir)  # cold caches: model PLYs and GT are re-read every repeat
        t = time.perf_counter()
        report = evaluate_bop19(dataset, results, renderer=None, error_types=("mssd", "mspd"))
        times.append(time.perf_counter() - t)
    out = {
        "benchmark": "eval_score", "results": str(args.results), "n_estimates": len(results),
        "n_targets": report.counts["n_targets"], "read_s": round(t_read, 4),
        "mssd_mspd_s_best": round(min(times), 4), "mssd_mspd_s_all": [round(v, 4) for v in times],
        "ar_mssd": report.metrics["mssd"].average_recall, "ar_mspd": report.metrics["mspd"].average_recall,
        "cpu_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
    }
    if args.full:
        dataset = BopDataset(args.bop_dir)
        t = time.perf_counter()
        full = evaluate_bop19(dataset, results, renderer="auto")
        out["full_s"] = round(time.perf_counter() - t, 4)
        out["full_summary"] = full.summary()
    return out
