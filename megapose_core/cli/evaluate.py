"""``megapose-eval``: evaluate 6D pose estimates on a BOP dataset (BOP19 protocol, official toolkit rules).

Sub-commands:

* ``score`` — score a BOP19 results CSV: AR_VSD (where depth exists), AR_MSSD, AR_MSPD, AR, ADD(-S),
  ADD, ADD-S at 0.1 d, Proj2D at 5 px, 5 deg 5 cm; table per object + overall, optional JSON line,
  ``scores.json`` and recall-vs-threshold PNGs in ``--out``.

(``run`` — running the estimator over a dataset to produce the CSV — is a separate, later command.)

JSON keys (last stdout line with ``--json``): ``ar``, ``ar_definition``, ``ar_vsd``, ``n_targets_vsd``,
``ar_mssd``, ``ar_mspd``, ``add_s_0.1d`` (ADD(-S): ADD-S for objects with symmetries in models_info,
ADD otherwise — the toolkit's ``ad``), ``add_0.1d`` (ADD), ``adi_0.1d`` (ADD-S for every object, the
toolkit's ``adi``), ``proj2d_5px``, ``rete_5deg_5cm``, ``n_targets`` and bookkeeping counts.
Exit status: 0 on success, 2 on bad input (missing / malformed files, with ``--strict`` also malformed
rows and unknown object ids).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

PROG = "megapose-eval"


def _fmt(v, width=8, digits=4) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-".rjust(width)
    if isinstance(v, int):
        return str(v).rjust(width)
    return f"{v:.{digits}f}".rjust(width)


def format_table(report) -> str:
    """Per-object rows, the overall row and the mean over objects, then the AR line and notes."""
    per_obj = report.per_object()
    summ = report.summary()
    has_vsd = "vsd" in report.metrics
    cols = [("n_tgt", "n_targets"), ("AR_MSSD", "ar_mssd"), ("AR_MSPD", "ar_mspd")]
    if has_vsd:
        cols += [("n_vsd", "n_targets_vsd"), ("AR_VSD", "ar_vsd")]
    cols += [("ADD(-S)", "add_s_0.1d"), ("ADD", "add_0.1d"), ("ADD-S", "adi_0.1d"), ("Proj2D", "proj2d_5px"),
             ("5deg5cm", "rete_5deg_5cm")]
    lines = ["obj".ljust(8) + "".join(name.rjust(9) for name, _ in cols)]
    for o, row in per_obj.items():
        lines.append(str(o).ljust(8) + "".join(" " + _fmt(row.get(k)) for _, k in cols))
    lines.append("ALL".ljust(8) + "".join(" " + _fmt(summ.get(k)) for _, k in cols))
    if per_obj:
        mean_row = []
        for _, k in cols:
            vals = [row.get(k) for row in per_obj.values() if row.get(k) is not None]
            if k.startswith("n_"):
                mean_row.append(" " + _fmt(None))
            else:
                mean_row.append(" " + _fmt(sum(vals) / len(vals) if vals else None))
        lines.append("obj-mean" + "".join(mean_row))
    lines.append("")
    lines.append(f"AR = {summ['ar']:.4f}  [{summ['ar_definition']}]")
    if has_vsd:
        lines.append(f"AR_VSD = {summ['ar_vsd']:.4f} over {summ['n_targets_vsd']} of {summ['n_targets']} targets "
                     f"(images with depth: {report.counts.get('n_images_with_depth')})")
    c = report.counts
    lines.append(f"targets {c['n_targets']}, estimates read {c['n_rows'] - c['n_skipped_rows']}, selected "
                 f"{c['n_selected']}, targets without estimate {c['n_targets_without_estimate']}, "
                 f"ignored (not a target) {c['n_not_target']}")
    for note in report.notes:
        lines.append(f"note: {note}")
    return "\n".join(lines)


def _add_score_args(p: argparse.ArgumentParser):
    p.add_argument("--bop-dir", required=True, type=Path, help="BOP dataset folder (models_eval/, <split>/, targets)")
    p.add_argument("--results", required=True, type=Path, help="BOP19 results CSV")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on the last line")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for scores.json and the recall PNGs (default: ./megapose_eval/<results name>)")
    p.add_argument("--split", default="test", help="dataset split folder (default: test)")
    p.add_argument("--targets", default="test_targets_bop19.json", help="targets file in --bop-dir")
    p.add_argument("--n-top", type=int, default=-1, help="-1: inst_count per target (BOP19), 0: all, k: top k")
    p.add_argument("--visib-gt-min", type=float, default=-1.0,
                   help="-1: the inst_count most visible GT are valid (BOP19); >= 0: visib_fract threshold")
    p.add_argument("--max-sym-disc-step", type=float, default=0.01)
    p.add_argument("--vsd-delta", type=float, default=None, help="mm (default 15; 5 for itodd)")
    p.add_argument("--no-vsd", action="store_true", help="skip VSD even where depth exists")
    p.add_argument("--strict", action="store_true",
                   help="fail on malformed rows and unknown object ids instead of skipping and reporting them")
    p.add_argument("--no-plots", action="store_true", help="do not write PNGs")
    p.add_argument("--save-errors", action="store_true", help="also write per-estimate errors_<type>.json")
    p.add_argument("--workers", type=int, default=1, help="threads for the ADD-S nearest-neighbour search")
    prog = p.add_mutually_exclusive_group()
    prog.add_argument("--progress", dest="progress", action="store_true", default=None,
                      help="show a progress bar on stderr (default: when stderr is a terminal)")
    prog.add_argument("--no-progress", dest="progress", action="store_false")


def cmd_score(args) -> int:
    from megapose_core.evaluation import BopDataError, BopDataset, EvalConfig, evaluate_bop19, read_bop19_csv
    from megapose_core.evaluation.plots import plot_recall_curves

    t0 = time.perf_counter()
    dataset = BopDataset(args.bop_dir, split=args.split, targets_filename=args.targets)
    results = read_bop19_csv(args.results, strict=args.strict)
    if args.strict:
        unknown = sorted(set(results.obj_id.tolist()) - set(dataset.obj_ids))
        if unknown:
            raise BopDataError(f"{args.results}: object ids {unknown} are not in {dataset.models_dir}/models_info.json")
    delta = args.vsd_delta if args.vsd_delta is not None else (5.0 if dataset.root.name == "itodd" else 15.0)
    cfg = EvalConfig(n_top=args.n_top, visib_gt_min=args.visib_gt_min, max_sym_disc_step=args.max_sym_disc_step,
                     vsd_delta=delta, compute_vsd=not args.no_vsd, workers=args.workers)
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    report = evaluate_bop19(dataset, results, cfg, renderer="auto", progress=progress,
                            log=(lambda s: print(s, file=sys.stderr)) if progress else None)
    elapsed = time.perf_counter() - t0

    out = args.out if args.out is not None else Path("megapose_eval") / args.results.stem
    out.mkdir(parents=True, exist_ok=True)
    full = report.to_dict()
    full["results_file"] = str(args.results)
    full["bop_dir"] = str(args.bop_dir)
    full["elapsed_s"] = elapsed
    (out / "scores.json").write_text(json.dumps(full, indent=1, default=_json_default))
    if args.save_errors:
        for et in report.errors:
            if et in ("re", "te"):
                continue
            (out / f"errors_{et}.json").write_text(json.dumps(report.estimate_errors(et)))
    plots = [] if args.no_plots else plot_recall_curves(report, out, title=args.results.stem[:40])

    print(format_table(report))
    print(f"scores: {out / 'scores.json'}" + (f"; plots: {', '.join(p.name for p in plots)}" if plots else "")
          + f"; {elapsed:.1f} s")
    if args.json:
        summary = report.summary()
        summary["elapsed_s"] = round(elapsed, 3)
        summary["out_dir"] = str(out)
        print(json.dumps(summary, sort_keys=True, default=_json_default))
    return 0


def _json_default(o):
    import numpy as np
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


COMMANDS = {
    "score": (_add_score_args, cmd_score, "score a BOP19 results CSV (BOP19 AR + ADD(-S), Proj2D, 5deg5cm)"),
    # "run": added by the issue that runs the estimator over a BOP dataset.
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0].split(": ", 1)[-1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (add_args, _, help_text) in COMMANDS.items():
        add_args(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: list[str] | None = None) -> int:
    from megapose_core.evaluation import BopDataError
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command][1](args)
    except BopDataError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
