"""``megapose-eval``: evaluate 6D pose estimates on a BOP dataset (BOP19 protocol, official toolkit rules).

Sub-commands:

* ``score`` — score a BOP19 results CSV: AR_VSD (where depth exists), AR_MSSD, AR_MSPD, AR, ADD(-S),
  ADD, ADD-S at 0.1 d, Proj2D at 5 px, 5 deg 5 cm; table per object + overall, optional JSON line,
  ``scores.json`` and recall-vs-threshold PNGs in ``--out``.

``run`` runs the estimator over images of a BOP scene, writes the CSV and overlays, and scores them.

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


def _add_run_args(p: argparse.ArgumentParser):
    p.add_argument("--bop-dir", required=True, type=Path, help="BOP dataset folder (models/, models_eval/, <split>/)")
    p.add_argument("--scene", type=int, required=True, help="scene id")
    p.add_argument("--images", default=None, help="comma-separated image ids (default: every target image with an RGB file)")
    p.add_argument("--detections", default="gt",
                   help="'gt' (boxes from scene_gt_info), a BOP/CNOS detections JSON "
                        "([{scene_id, image_id, category_id, bbox [x, y, w, h], score}]), or 'none': no detections, the "
                        "model searches each image for the objects of its targets (their instance counts, as BOP's "
                        "localisation task; needs --depth and a model that can search: geometric)")
    p.add_argument("--gt-box", default="visib", choices=["visib", "obj"],
                   help="with --detections gt: the modal (visible, what detectors give) or the amodal box")
    p.add_argument("--out", type=Path, required=True, help="folder for results.csv, overlays/ and the scores")
    p.add_argument("--model", default="default",
                   help="'default' (embedded; with --depth and none installed: 'geometric'), 'geometric' "
                        "(training-free RGB-D, needs --depth), 'random', or an official name")
    p.add_argument("--models-dir", default=None, help="folder of the official run folders")
    p.add_argument("--coarse-run-dir", default=None)
    p.add_argument("--refiner-run-dir", default=None)
    p.add_argument("--meshes", type=Path, default=None, help="mesh folder (default: <bop-dir>/models, mm)")
    p.add_argument("--depth", action="store_true", help="give depth to the estimator where the image has it")
    p.add_argument("--so3-grid-size", type=int, default=None)
    p.add_argument("--n-refiner-iterations", type=int, default=None)
    p.add_argument("--n-pose-hypotheses", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="auto", choices=["auto", "fp32", "bf16"])
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--split", default="test")
    p.add_argument("--targets", default="test_targets_bop19.json")
    p.add_argument("--no-overlays", action="store_true")
    p.add_argument("--json", action="store_true", help="print the summary (+ s_per_image) as JSON on the last line")


def _gt_boxes(scene_dir: Path) -> tuple[dict, dict]:
    """scene_gt.json and scene_gt_info.json of a scene (the boxes of GT detections)."""
    return (json.loads((scene_dir / "scene_gt.json").read_text()),
            json.loads((scene_dir / "scene_gt_info.json").read_text()))


def _image_detections(gt_files, scene_id: int, im_id: int, source, gt_box: str, target_objs: set[int]):
    """[(obj_id, (x1, y1, x2, y2), score)] for one image."""
    if source == "gt":
        gt_all, info_all = gt_files
        dets = []
        for g, i in zip(gt_all.get(str(im_id), []), info_all.get(str(im_id), [])):
            if g["obj_id"] not in target_objs:
                continue
            x, y, w, h = i["bbox_visib" if gt_box == "visib" else "bbox_obj"]
            if w <= 0 or h <= 0:
                continue   # not visible at all
            dets.append((int(g["obj_id"]), (float(x), float(y), float(x + w), float(y + h)), None))
        return dets
    return [(int(d["category_id"]), (d["bbox"][0], d["bbox"][1], d["bbox"][0] + d["bbox"][2], d["bbox"][1] + d["bbox"][3]),
             float(d.get("score", 1.0))) for d in source.get((scene_id, im_id), []) if int(d["category_id"]) in target_objs]


def cmd_run(args) -> int:
    import cv2
    import numpy as np

    from megapose_core.evaluation import BopDataError, BopDataset, EvalConfig, evaluate_bop19
    from megapose_core.evaluation.bop_io import Bop19Results, write_bop19_csv
    from megapose_core.estimation.results import Detection
    from megapose_core.estimators import create_estimator
    from megapose_core.visualization import pose_overlay_panel

    dataset = BopDataset(args.bop_dir, split=args.split, targets_filename=args.targets)
    scene_dir = dataset.scene_dir(args.scene)
    rgb_dir = scene_dir / "rgb"
    target_images = sorted({t.im_id for t in dataset.targets if t.scene_id == args.scene})
    if args.images:
        try:
            images = [int(v) for v in args.images.split(",") if v.strip()]
        except ValueError:
            raise BopDataError(f"--images must be comma-separated integers, got {args.images!r}") from None
    else:
        images = [i for i in target_images if any((rgb_dir / f"{i:06d}{e}").is_file() for e in (".png", ".jpg"))]
    missing = [i for i in images if not any((rgb_dir / f"{i:06d}{e}").is_file() for e in (".png", ".jpg"))]
    if missing:
        raise BopDataError(f"no RGB file in {rgb_dir} for image(s) {missing[:10]}")
    if not images:
        raise BopDataError(f"no image to run in {rgb_dir}")
    source = "gt"
    search = args.detections == "none"
    if search and not args.depth:
        raise BopDataError("--detections none searches the images without detections: it needs --depth")
    if args.detections not in ("gt", "none"):
        path = Path(args.detections)
        if not path.is_file():
            raise BopDataError(f"detections file not found: {path}")
        by_image: dict = {}
        for d in json.loads(path.read_text()):
            by_image.setdefault((int(d["scene_id"]), int(d["image_id"])), []).append(d)
        source = by_image

    settings = {k: v for k, v in dict(so3_grid_size=args.so3_grid_size, n_refiner_iterations=args.n_refiner_iterations,
                                      n_pose_hypotheses=args.n_pose_hypotheses).items() if v is not None}
    meshes = args.meshes or (dataset.root / "models")
    estimator = create_estimator(meshes, mesh_units="mm", model=args.model, models_dir=args.models_dir,
                                 device=args.device, use_depth=args.depth, dtype=args.dtype,
                                 num_threads=args.threads, coarse_run_dir=args.coarse_run_dir,
                                 refiner_run_dir=args.refiner_run_dir, **settings)
    out = args.out
    (out / "overlays").mkdir(parents=True, exist_ok=True)
    rows, skipped, times = [], [], []
    targets_by_image: dict = {}
    counts_by_image: dict = {}
    for t in dataset.targets:
        targets_by_image.setdefault((t.scene_id, t.im_id), set()).add(t.obj_id)
        counts_by_image.setdefault((t.scene_id, t.im_id), {})[f"obj_{t.obj_id:06d}"] = t.inst_count
    if search and not estimator.can_search:
        raise BopDataError(f"--detections none: model {estimator.model_name!r} cannot search without detections "
                           "(use --model geometric)")
    gt_files = _gt_boxes(scene_dir)
    from tqdm import tqdm
    for im_id in tqdm(images, desc="images", file=sys.stderr, disable=not sys.stderr.isatty()):
        path = next(rgb_dir / f"{im_id:06d}{e}" for e in (".png", ".jpg") if (rgb_dir / f"{im_id:06d}{e}").is_file())
        rgb = cv2.imread(str(path))[:, :, ::-1].copy()
        K = dataset.scene(args.scene).K[im_id]
        depth = None
        if args.depth and dataset.depth_path(args.scene, im_id) is not None:
            depth = dataset.load_depth_mm(args.scene, im_id).astype(np.float32) / 1000.0
        t0 = time.perf_counter()
        if search:
            if depth is None:
                skipped.append({"im_id": im_id, "obj_id": None, "reason": "no depth image: no search"})
                continue
            found = estimator.search(rgb, K, depth, counts_by_image.get((args.scene, im_id), {}))
            results = found.poses
            dets = [(int(r.label.split("_")[-1]), r.box, None) for r in results]
        else:
            dets = _image_detections(gt_files, args.scene, im_id, source, args.gt_box,
                                     targets_by_image.get((args.scene, im_id), set()))
            results = estimator.estimate(rgb, K, [Detection(f"obj_{o:06d}", box, sc) for o, box, sc in dets],
                                         depth=depth)
        elapsed = time.perf_counter() - t0
        times.append(elapsed)
        good = []
        for (obj_id, box, det_score), r in zip(dets, results):
            if not r.ok:
                skipped.append({"im_id": im_id, "obj_id": obj_id, "reason": r.error})
                continue
            score = r.score if det_score is None else r.score * det_score
            rows.append(dict(scene_id=args.scene, im_id=im_id, obj_id=obj_id, score=score, R=r.TCO[:3, :3],
                             t=r.TCO[:3, 3] * 1000.0, time=elapsed))
            good.append(r)
        if good and not args.no_overlays:
            panel = pose_overlay_panel(rgb, estimator.renderer, [r.label for r in good], np.stack([r.TCO for r in good]),
                                       K, [r.box for r in good], [f"{r.label} {r.score:.2f}" for r in good])
            cv2.imwrite(str(out / "overlays" / f"{args.scene:06d}_{im_id:06d}.png"), panel[::2, ::2, ::-1])
    results_csv = write_bop19_csv(out / "results.csv", Bop19Results.from_rows(rows))
    ran = {(args.scene, i) for i in images}
    dataset.targets = [t for t in dataset.targets if (t.scene_id, t.im_id) in ran]
    report = evaluate_bop19(dataset, Bop19Results.from_rows(rows), EvalConfig(), renderer="auto")
    full = report.to_dict()
    full.update(results_file=str(results_csv), s_per_image=float(np.mean(times)), skipped_detections=skipped,
                model=estimator.model_name, images=images)
    (out / "scores.json").write_text(json.dumps(full, indent=1, default=_json_default))
    print(format_table(report))
    print(f"{len(images)} images, {len(rows)} estimates ({len(skipped)} detections skipped), "
          f"{np.mean(times):.2f} s per image; results: {results_csv}")
    if args.json:
        summary = report.summary()
        summary.update(s_per_image=round(float(np.mean(times)), 3), n_images=len(images), model=estimator.model_name,
                       n_skipped_detections=len(skipped), out_dir=str(out))
        print(json.dumps(summary, sort_keys=True, default=_json_default))
    return 0


COMMANDS = {
    "score": (_add_score_args, cmd_score, "score a BOP19 results CSV (BOP19 AR + ADD(-S), Proj2D, 5deg5cm)"),
    "run": (_add_run_args, cmd_run, "run the pose estimator on BOP images (GT boxes or a detections file), "
                                    "write the results CSV and overlays, and score them"),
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
    from megapose_core.estimation.errors import DepthRequired
    from megapose_core.models.embedded import EmbeddedModelMissing
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command][1](args)
    except (BopDataError, DepthRequired, EmbeddedModelMissing) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
