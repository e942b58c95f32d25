"""Held-out validation of training runs: the curves that say whether a run learns.

``megapose-train holdout --run-dir RUN --data DATASET [--n-samples 48]`` evaluates the run's current
checkpoint on a fixed set of instances of the dataset's held-out split (objects never trained on) and
appends one row to ``RUN/holdout.csv``; ``holdout_curves.png`` is redrawn from all rows.

* refiner: the GT perturbed as in training (official noise, fixed seed), then 1 and 5 render-and-compare
  iterations of the inference stage on whole images; mean rotation error (degrees) and translation
  error (mm) at the start, after 1 and after 5 iterations;
* coarse: 6 hypotheses per instance drawn as in training, the positive always among them; top-1
  accuracy (the positive scored highest; chance 1/6).

The set (instances, perturbations, hypotheses) depends on ``--seed`` only, so rows are comparable.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

CSV_NAME = "holdout.csv"
PNG_NAME = "holdout_curves.png"


def _fixed_instances(data, n: int, seed: int) -> List[tuple[int, int]]:
    """n (image index, instance) pairs of the held-out split, drawn once from ``seed``."""
    pairs = [(i, inst) for i, (_, _, _, valid, _) in enumerate(data.images) for inst in valid]
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(pairs))[:n]
    return [pairs[k] for k in sorted(order)]


def _load(data, pairs):
    from .bop_samples import collate
    rng = np.random.default_rng(0)
    return collate([data.load(i, rng, instance=inst) for i, inst in pairs])


def evaluate_refiner(model, batch, mesh_db, renderer, seed: int, chunk: int = 16) -> Dict[str, float]:
    """Mean errors of the perturbed GT (start) and after 1 and 5 iterations. batch: whole images."""
    from ..inference.stages import Observation, refine_poses
    from .losses import pose_errors
    from .perturbation import perturb_poses

    TCO_gt = batch.TCO.float()
    start = perturb_poses(TCO_gt, np.random.default_rng([seed, 1]))
    obs = Observation(batch.images[:, :3], batch.K)
    history = refine_poses(model, obs, torch.arange(len(batch)), start, batch.labels, mesh_db, renderer,
                           n_iterations=5, chunk_size=chunk)
    out = {}
    for name, TCO in (("start", start), ("it1", history[1]), ("it5", history[5])):
        e = pose_errors(TCO, TCO_gt)
        out[f"rot_deg_{name}"] = float(e["err_rot_deg"].mean())
        out[f"trans_mm_{name}"] = float(1000 * e["err_trans_m"].mean())
    out["rot_fraction_it5"] = out["rot_deg_it5"] / max(out["rot_deg_start"], 1e-9)
    return out


def evaluate_coarse(model, batch, mesh_db, renderer, seed: int) -> Dict[str, float]:
    """Top-1 accuracy of the positive among 6 hypotheses (always present). batch: whole images."""
    from ..inference.stages import Observation, score_poses
    from .perturbation import N_COARSE_HYPOTHESES, perturb_poses, sample_coarse_hypotheses

    rng = np.random.default_rng([seed, 2])
    B, n = len(batch), N_COARSE_HYPOTHESES
    noisy = perturb_poses(batch.TCO.float(), rng)
    hyps, labels, _ = sample_coarse_hypotheses(noisy, rng, n, p_force_positive=1.0)
    ids = torch.arange(B).repeat_interleave(n)
    logits = score_poses(model, Observation(batch.images[:, :3], batch.K), ids, hyps.reshape(B * n, 4, 4),
                         [batch.labels[i] for i in ids.tolist()], mesh_db, renderer).reshape(B, n)
    has = labels.sum(1) > 0
    top1 = logits[has].argmax(1) == labels[has].argmax(1)
    return {"top1": float(top1.float().mean()), "chance": 1.0 / n, "n_with_positive": int(has.sum())}


def evaluate_run(run_dir: Path, data_paths, n_samples: int = 48, seed: int = 0, renderer=None) -> Dict[str, float]:
    """Evaluate ``run_dir``'s checkpoint on the held-out set; append the row to holdout.csv; redraw the PNG."""
    from ..models import load_pose_model
    from .bop_samples import BopTrainingData
    from .distributed import process_renderer

    run_dir = Path(run_dir)
    model = load_pose_model(run_dir).eval()
    data = BopTrainingData(data_paths, augmentation=None, held_out=True)
    mesh_db = data.mesh_database()
    renderer = renderer if renderer is not None else process_renderer(mesh_db)
    renderer.add_meshes(mesh_db)
    batch = _load(data, _fixed_instances(data, n_samples, seed))
    state = torch.load(run_dir / "training_state.pth.tar", map_location="cpu", weights_only=True) \
        if (run_dir / "training_state.pth.tar").is_file() else {}
    row = {"samples": int(state.get("samples", 0)), "elapsed_s": round(float(state.get("elapsed_s", 0.0)), 1),
           "step": int(state.get("step", 0)), "n": len(batch)}
    with torch.inference_mode():
        if model.kind == "coarse":
            row.update(evaluate_coarse(model, batch, mesh_db, renderer, seed))
        else:
            row.update(evaluate_refiner(model, batch, mesh_db, renderer, seed))
    path = run_dir / CSV_NAME
    rows = read_rows(path)
    rows = [r for r in rows if int(float(r["step"])) != row["step"]] + [row]
    keys = list(row)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    plot_curves(path, run_dir / PNG_NAME, model.kind)
    return row


def read_rows(path: Path) -> List[dict]:
    if not Path(path).is_file():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def plot_curves(csv_path: Path, png_path: Path, kind: str) -> None:
    """Held-out curves against training samples: refiner errors (start, 1 and 5 iterations) or coarse top-1."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(read_rows(csv_path), key=lambda r: float(r["samples"]))
    if not rows:
        return
    x = [float(r["samples"]) / 1000 for r in rows]
    if kind == "coarse":
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.plot(x, [float(r["top1"]) for r in rows], "o-", label="top-1 of 6 (held-out objects)")
        ax.axhline(float(rows[0]["chance"]), color="grey", ls="--", label="chance")
        ax.set_ylim(0, 1)
        ax.set_ylabel("accuracy")
    else:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
        for ax, key, unit in ((axes[0], "rot_deg", "rotation error (deg)"), (axes[1], "trans_mm", "translation error (mm)")):
            ax.plot(x, [float(r[f"{key}_start"]) for r in rows], "--", color="grey", label="start (perturbed GT)")
            ax.plot(x, [float(r[f"{key}_it1"]) for r in rows], "o-", label="after 1 iteration")
            ax.plot(x, [float(r[f"{key}_it5"]) for r in rows], "s-", label="after 5 iterations")
            ax.set_ylabel(unit)
            ax.set_ylim(bottom=0)
        axes[0].axhline(0.8 * float(rows[0]["rot_deg_start"]), color="red", lw=0.8, ls=":", label="80 % of start")
        ax = axes[0]
    ax.set_xlabel("training samples (thousands)")
    ax.legend(fontsize=7)
    fig.suptitle(f"{Path(csv_path).parent.name}: held-out synthetic objects", fontsize=9)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-dir", required=True, type=Path, help="refiner or coarse run folder")
    p.add_argument("--data", nargs="+", required=True, help="dataset folder(s) with a holdout_synt split")
    p.add_argument("--n-samples", type=int, default=48, help="held-out instances (fixed by --seed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None)


def run(args: argparse.Namespace) -> int:
    from .bop_samples import BopTrainingDataError
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        row = evaluate_run(args.run_dir, args.data, args.n_samples, args.seed)
    except (BopTrainingDataError, FileNotFoundError, ValueError) as exc:
        print(f"megapose-train holdout: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(row, sort_keys=True))
    return 0
