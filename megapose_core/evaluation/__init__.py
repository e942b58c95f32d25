"""BOP19 evaluation: results files, dataset reading, pose errors, matching and recalls.

Definitions follow the official bop_toolkit (``pose_error.py``, ``misc.py``, ``pose_matching.py``,
``score.py``, ``scripts/eval_calc_errors.py``, ``scripts/eval_calc_scores.py``); the code is written
from those definitions, vectorised with numpy / torch.

Modules (one concept each):

* :mod:`.bop_io` — BOP19 results CSV (read / write) and the BOP dataset folder (GT, cameras, models);
* :mod:`.symmetries` — symmetry transformations from ``models_info.json`` (discrete + discretised continuous);
* :mod:`.pose_errors` — MSSD, MSPD, ADD, ADI (ADD-S), Proj2D, rotation / translation errors;
* :mod:`.vsd` — Visible Surface Discrepancy from rendered depth (pure function) + the renderer adapter;
* :mod:`.scoring` — estimate selection (n_top), GT validity (visib_gt_min), greedy matching, recalls, AR;
* :mod:`.plots` — recall-vs-threshold PNGs.
"""
from .bop_io import (Bop19Results, BopDataError, BopDataset, SkippedRow, read_bop19_csv,
                     read_ply_vertices, write_bop19_csv)
from .scoring import EvalConfig, EvalReport, evaluate_bop19

__all__ = [
    "Bop19Results", "BopDataError", "BopDataset", "SkippedRow", "read_bop19_csv", "read_ply_vertices",
    "write_bop19_csv", "EvalConfig", "EvalReport", "evaluate_bop19",
]
