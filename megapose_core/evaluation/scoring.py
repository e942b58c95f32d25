"""BOP19 scoring: estimate selection, pose errors per (estimate, GT) pair, matching, recalls and AR.

Rules (official ``eval_calc_errors.py`` / ``eval_calc_scores.py`` / ``pose_matching.py`` / ``score.py``):

* **Selection** (n_top): for every target (scene, image, object) the estimates of that object in that
  image are sorted by score, descending and stable (file order on ties); the first ``inst_count`` are
  kept (``n_top=-1``), all (``0``) or the first ``n_top`` (``> 0``). ``est_id`` = index of the estimate
  among the file's estimates of that (scene, image, object). Estimates of non-target (image, object)
  are ignored.
* **Errors**: against every GT instance of the same object in the image. MSSD / ADD / ADI / ADD(-S)
  are +inf when ||t_e - t_g|| >= diameter; VSD is 1 for every tau when the sphere projections do not
  overlap. NaN / inf poses count as misses (infinite errors, VSD 1).
* **Normalisation**: MSSD and AD* by the diameter; MSPD by 640 / image width; others raw.
* **GT validity**: ``visib_gt_min < 0``: per image, the ``inst_count`` most visible GT instances of each
  target object (stable on ties); ``>= 0``: target objects with ``visib_fract >= visib_gt_min``.
* **Matching**: per (image, object), estimates in decreasing score greedily take the valid, still
  unmatched GT with the lowest error, provided error < threshold (strictly; every element for
  multi-element errors such as (re, te), with the toolkit's sequential "all lower than the best so
  far" rule).
* **Recall** = matched valid GT / targets, targets = valid GT (``n_top <= 0``) or min(n_top, valid GT)
  per image and object. AR_MSSD / AR_MSPD = mean recall over their thresholds, AR_VSD = mean over
  taus x thresholds, AR = mean(AR_VSD, AR_MSSD, AR_MSPD).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from . import pose_errors
from .bop_io import Bop19Results, BopDataset
from .symmetries import is_symmetric, symmetry_transformations
from .vsd import DepthRenderer, vsd_errors

BOP19_THS_01 = tuple(float(v) for v in np.arange(0.05, 0.51, 0.05))  # VSD / MSSD thresholds, VSD taus
BOP19_THS_MSPD = tuple(float(v) for v in np.arange(5, 51, 5))          # px (at image width 640)

ERROR_TYPES = ("mssd", "mspd", "add", "adi", "ad", "proj", "rete", "vsd")


@dataclasses.dataclass
class EvalConfig:
    """Settings; the defaults are the BOP19 ones (``scripts/eval_bop19_pose.py``)."""

    n_top: int = -1
    visib_gt_min: float = -1.0
    max_sym_disc_step: float = 0.01
    vsd_delta: float = 15.0
    vsd_taus: Sequence[float] = BOP19_THS_01
    vsd_correct_th: Sequence[float] = BOP19_THS_01
    mssd_correct_th: Sequence[float] = BOP19_THS_01
    mspd_correct_th: Sequence[float] = BOP19_THS_MSPD
    ad_th: float = 0.1                      # x diameter, for ADD, ADD-S, ADD(-S)
    proj_th: float = 5.0                    # px (not scaled by image width, as the toolkit)
    rete_th: tuple[float, float] = (5.0, 50.0)  # degrees, mm (5 deg 5 cm)
    compute_vsd: bool = True
    workers: int = 1                        # threads for the ADD-S nearest-neighbour queries
    ad_curve_th: Sequence[float] = tuple(float(v) for v in np.arange(0.01, 0.505, 0.01))  # plots only
    proj_curve_th: Sequence[float] = tuple(float(v) for v in np.arange(1.0, 50.5, 1.0))   # plots only


@dataclasses.dataclass
class MetricResult:
    """Recalls of one error type over its thresholds.

    Attributes:
        name: e.g. "mssd"; thresholds: [n_th] (VSD: [n_tau * n_th] pairs, see ``taus``).
        tp: [n_th] matched targets; n_targets: targets counted; recall: [n_th].
        obj_ids: [n_obj] objects with targets; obj_tp: [n_obj, n_th]; obj_targets: [n_obj].
    """

    name: str
    thresholds: np.ndarray
    tp: np.ndarray
    n_targets: int
    obj_ids: list
    obj_tp: np.ndarray
    obj_targets: np.ndarray
    taus: np.ndarray | None = None
    note: str = ""

    @property
    def recall(self) -> np.ndarray:
        return self.tp / self.n_targets if self.n_targets > 0 else np.zeros(len(self.tp))

    @property
    def average_recall(self) -> float:
        return float(np.mean(self.recall)) if len(self.tp) else float("nan")

    @property
    def obj_recall(self) -> np.ndarray:
        """[n_obj, n_th]"""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.obj_targets[:, None] > 0, self.obj_tp / np.maximum(self.obj_targets[:, None], 1), 0.0)

    def as_dict(self) -> dict:
        d = {"thresholds": [float(v) for v in self.thresholds], "tp": [int(v) for v in self.tp],
             "n_targets": int(self.n_targets), "recall": [float(v) for v in self.recall],
             "average_recall": self.average_recall,
             "obj_recall": {str(o): [float(v) for v in r] for o, r in zip(self.obj_ids, self.obj_recall)},
             "obj_targets": {str(o): int(n) for o, n in zip(self.obj_ids, self.obj_targets)}}
        if self.taus is not None:
            d["taus"] = [float(v) for v in self.taus]
        if self.note:
            d["note"] = self.note
        return d


@dataclasses.dataclass
class EvalReport:
    """Everything :func:`evaluate_bop19` computed (see :meth:`summary` for the headline numbers)."""

    config: EvalConfig
    metrics: dict                      # name -> MetricResult
    counts: dict                       # bookkeeping: rows read / skipped / ignored, targets, ...
    notes: list
    selection: dict                    # arrays of the selected estimates (scene, im, obj, est_id, score, row)
    pairs: dict                        # arrays of the (estimate, GT) pairs: sel, gt_id
    errors: dict                       # error type -> [Q] (VSD: [Q, T]) raw errors per pair

    def ar(self) -> tuple[float, str]:
        """(AR, definition): the BOP19 AR when VSD covers every target, else mean(AR_MSSD, AR_MSPD)."""
        mssd, mspd = self.metrics["mssd"].average_recall, self.metrics["mspd"].average_recall
        vsd = self.metrics.get("vsd")
        total = self.counts["n_targets"]
        if vsd is not None and vsd.n_targets == total and total > 0:
            return float(np.mean([vsd.average_recall, mssd, mspd])), "mean(AR_VSD, AR_MSSD, AR_MSPD)"
        why = "no VSD" if vsd is None else f"VSD covers only {vsd.n_targets} of {total} targets"
        return float(np.mean([mssd, mspd])), f"mean(AR_MSSD, AR_MSPD) ({why})"

    def summary(self) -> dict:
        """Flat JSON-able headline numbers."""
        m = self.metrics
        ar, ar_def = self.ar()

        def first(name):
            return float(m[name].recall[0]) if name in m else None

        out = {
            "ar": ar, "ar_definition": ar_def,
            "ar_mssd": m["mssd"].average_recall, "ar_mspd": m["mspd"].average_recall,
            "ar_vsd": m["vsd"].average_recall if "vsd" in m else None,
            "n_targets_vsd": m["vsd"].n_targets if "vsd" in m else 0,
            "add_s_0.1d": first("ad"), "add_0.1d": first("add"), "adi_0.1d": first("adi"),
            "proj2d_5px": first("proj"), "rete_5deg_5cm": first("rete"),
            "n_targets": int(self.counts["n_targets"]),
        }
        if "vsd" in m and m["vsd"].n_targets == self.counts["n_targets"] and out["ar_vsd"] is not None:
            out["ar_bop19"] = float(np.mean([out["ar_vsd"], out["ar_mssd"], out["ar_mspd"]]))
        for k in ("n_rows", "n_skipped_rows", "n_unknown_obj", "n_not_target", "n_nonfinite_pose",
                  "n_selected", "n_targets_without_estimate", "time_per_image_s"):
            out[k] = self.counts.get(k)
        return out

    def per_object(self) -> dict[int, dict]:
        """obj_id -> headline numbers of that object (recalls over that object's targets)."""
        out = {}
        m = self.metrics
        for k, o in enumerate(m["mssd"].obj_ids):
            row = {"n_targets": int(m["mssd"].obj_targets[k]),
                   "ar_mssd": float(np.mean(m["mssd"].obj_recall[k])),
                   "ar_mspd": float(np.mean(m["mspd"].obj_recall[k]))}
            if "vsd" in m and o in m["vsd"].obj_ids:
                j = m["vsd"].obj_ids.index(o)
                row["ar_vsd"] = float(np.mean(m["vsd"].obj_recall[j]))
                row["n_targets_vsd"] = int(m["vsd"].obj_targets[j])
            for name, key in (("ad", "add_s_0.1d"), ("add", "add_0.1d"), ("adi", "adi_0.1d"),
                              ("proj", "proj2d_5px"), ("rete", "rete_5deg_5cm")):
                if name not in m:
                    continue
                j = m[name].obj_ids.index(o)
                row[key] = float(m[name].obj_recall[j][0])
            out[o] = row
        return out

    def to_dict(self) -> dict:
        """Everything JSON-able: summary, per-object table, every metric's recalls, counts, notes, config."""
        cfg = {k: (list(map(float, v)) if isinstance(v, (tuple, list, np.ndarray)) else v)
               for k, v in dataclasses.asdict(self.config).items()}
        return {"summary": self.summary(), "per_object": {str(k): v for k, v in self.per_object().items()},
                "metrics": {k: m.as_dict() for k, m in self.metrics.items()},
                "counts": self.counts, "notes": list(self.notes), "config": cfg}

    def estimate_errors(self, error_type: str) -> list[dict]:
        """Per selected estimate, like the toolkit's errors JSON: scene_id, im_id, obj_id, est_id, score,
        errors {gt_id: [values]} (VSD: one value per tau; estimates without VSD are left out)."""
        err = self.errors[error_type]
        sel, pairs = self.selection, self.pairs
        by_sel: dict[int, dict] = {}
        for q in range(len(pairs["sel"])):
            v = err[q]
            vals = [float(x) for x in np.atleast_1d(v)]
            if error_type == "vsd" and not np.isfinite(vals).all():
                continue
            by_sel.setdefault(int(pairs["sel"][q]), {})[int(pairs["gt_id"][q])] = vals
        out = []
        for s in range(len(sel["row"])):
            if s not in by_sel and error_type == "vsd":
                continue
            out.append({"scene_id": int(sel["scene_id"][s]), "im_id": int(sel["im_id"][s]),
                        "obj_id": int(sel["obj_id"][s]), "est_id": int(sel["est_id"][s]),
                        "score": float(sel["score"][s]), "errors": by_sel.get(s, {})})
        return out


# --------------------------------------------------------------------------------------------------
# Selection and GT validity
# --------------------------------------------------------------------------------------------------
def select_estimates(dataset: BopDataset, results: Bop19Results, n_top: int = -1):
    """Pick the estimates to evaluate per target (see module docstring).

    Returns (selection dict of [E] arrays, per-target list of selection indices, counts dict).
    """
    known = np.isin(results.obj_id, np.asarray(dataset.obj_ids, dtype=np.int64))
    unknown_ids = sorted(set(results.obj_id[~known].tolist()))
    groups: dict[tuple, list[int]] = {}
    for i in np.flatnonzero(known):
        groups.setdefault((int(results.scene_id[i]), int(results.im_id[i]), int(results.obj_id[i])), []).append(int(i))
    target_keys = set()
    sel = {"target": [], "row": [], "est_id": []}
    per_target: list[list[int]] = []
    for g, tg in enumerate(dataset.targets):
        key = (tg.scene_id, tg.im_id, tg.obj_id)
        target_keys.add(key)
        rows = groups.get(key, [])
        order = sorted(range(len(rows)), key=lambda k: results.score[rows[k]], reverse=True)
        if n_top == -1:
            order = order[:tg.inst_count]
        elif n_top > 0:
            order = order[:n_top]
        idx = []
        for k in order:
            idx.append(len(sel["row"]))
            sel["target"].append(g)
            sel["row"].append(rows[k])
            sel["est_id"].append(k)
        per_target.append(idx)
    n_not_target = sum(len(v) for k, v in groups.items() if k not in target_keys)
    rows = np.asarray(sel["row"], dtype=np.int64)
    selection = {
        "target": np.asarray(sel["target"], dtype=np.int64), "row": rows,
        "est_id": np.asarray(sel["est_id"], dtype=np.int64),
        "scene_id": results.scene_id[rows], "im_id": results.im_id[rows], "obj_id": results.obj_id[rows],
        "score": results.score[rows],
    }
    counts = {"n_unknown_obj": int((~known).sum()), "unknown_obj_ids": unknown_ids,
              "n_not_target": int(n_not_target), "n_selected": int(len(rows)),
              "n_nonfinite_pose": int((~results.finite_pose[rows]).sum()) if len(rows) else 0,
              "n_targets_without_estimate": int(sum(1 for v in per_target if not v))}
    return selection, per_target, counts


def gt_validity(gt_obj_ids: Sequence[int], visib_fract: np.ndarray, im_targets: dict[int, int],
                visib_gt_min: float) -> np.ndarray:
    """[n_gt] bool validity of the GT instances of one image; ``im_targets``: obj_id -> inst_count."""
    n = len(gt_obj_ids)
    valid = np.zeros(n, dtype=bool)
    if visib_gt_min >= 0:
        for j, o in enumerate(gt_obj_ids):
            valid[j] = o in im_targets and visib_fract[j] >= visib_gt_min
        return valid
    to_add = dict(im_targets)
    for j in sorted(range(n), key=lambda k: visib_fract[k], reverse=True):
        o = gt_obj_ids[j]
        if to_add.get(o, 0) > 0:
            valid[j] = True
            to_add[o] -= 1
    return valid


# --------------------------------------------------------------------------------------------------
# Matching
# --------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Groups:
    """Per target g: its estimates (n_est[g], in score order) x its object's GT (n_gt[g]) pair block
    starting at offset[g] (row-major est x gt), the GT validity and the target count."""

    n_est: np.ndarray
    n_gt: np.ndarray
    offset: np.ndarray
    pair_valid: np.ndarray     # [Q] validity of each pair's GT
    count: np.ndarray          # [G] targets counted for g
    obj: np.ndarray            # [G]
    scene: np.ndarray          # [G]


def _match_tp(groups: _Groups, err: np.ndarray, ths: np.ndarray) -> np.ndarray:
    """[G, n_th] number of matched valid GT per target for each threshold.

    err: [Q] (scalar errors, already normalised) or [Q, k] (multi-element); ths: [n_th] or [n_th, k].
    """
    multi = err.ndim == 2
    err = np.where(np.isnan(err), np.inf, err)
    ths = np.asarray(ths, dtype=np.float64)
    if multi and ths.ndim == 1:
        ths = ths[None, :]
    G, T = len(groups.n_est), len(ths)
    tp = np.zeros((G, T), dtype=np.int64)
    n_est, n_gt, off = groups.n_est, groups.n_gt, groups.offset
    masked = np.where(groups.pair_valid[:, None] if multi else groups.pair_valid, err, np.inf)
    # Fast path: one estimate (scalar errors: any GT count; multi-element: one GT).
    single = (n_est == 1) & (n_gt >= 1) & ((n_gt == 1) | (not multi))
    if single.any():
        gs = np.flatnonzero(single)
        if multi:
            e = masked[off[gs]]                                             # [g, k]
            tp[gs] = np.all(e[:, None, :] < ths[None, :, :], axis=2)
        else:
            starts = off[gs]
            mins = masked[starts].copy()
            for k in np.flatnonzero(n_gt[gs] > 1):
                mins[k] = masked[starts[k]:starts[k] + n_gt[gs[k]]].min()
            tp[gs] = mins[:, None] < ths[None, :]
    for g in np.flatnonzero(~single & (n_est > 0) & (n_gt > 0)):
        ne, ng, o = int(n_est[g]), int(n_gt[g]), int(off[g])
        block = masked[o:o + ne * ng].reshape((ne, ng) + err.shape[1:])
        valid = groups.pair_valid[o:o + ng]
        for ti in range(T):
            th = ths[ti]
            taken = np.zeros(ng, dtype=bool)
            for e in range(ne):
                best_gt, best = -1, th
                for j in range(ng):
                    if not valid[j] or taken[j]:
                        continue
                    v = block[e, j]
                    if (np.all(v < best) if multi else v < best):
                        best_gt, best = j, v
                if best_gt >= 0:
                    taken[best_gt] = True
                    tp[g, ti] += 1
    return tp


def _metric(name, groups: _Groups, tp: np.ndarray, thresholds, mask=None, taus=None, note="") -> MetricResult:
    """Aggregate per-target tp [G, n_th] (restricted to targets in ``mask``) into a MetricResult."""
    G = len(groups.n_est)
    mask = np.ones(G, dtype=bool) if mask is None else mask
    count = np.where(mask, groups.count, 0)
    tp = np.where(mask[:, None], tp, 0)
    obj_ids = sorted(set(groups.obj[mask & (count > 0)].tolist()))
    obj_tp = np.array([tp[groups.obj == o].sum(axis=0) for o in obj_ids]).reshape(len(obj_ids), tp.shape[1])
    obj_targets = np.array([count[groups.obj == o].sum() for o in obj_ids], dtype=np.int64)
    return MetricResult(name=name, thresholds=np.asarray(thresholds, dtype=np.float64), tp=tp.sum(axis=0),
                        n_targets=int(count.sum()), obj_ids=obj_ids, obj_tp=obj_tp, obj_targets=obj_targets,
                        taus=None if taus is None else np.asarray(taus, np.float64), note=note)


# --------------------------------------------------------------------------------------------------
# Main entry
# --------------------------------------------------------------------------------------------------
def _progress(total: int, enabled: bool, desc: str):
    from tqdm import tqdm
    import sys
    return tqdm(total=total, desc=desc, unit="pair", file=sys.stderr, disable=not enabled, leave=False)


def evaluate_bop19(dataset: BopDataset, results: Bop19Results, config: EvalConfig | None = None,
                   renderer: DepthRenderer | None | str = "auto", progress: bool = False,
                   error_types: Sequence[str] = ERROR_TYPES,
                   log: Callable[[str], None] | None = None) -> EvalReport:
    """Score ``results`` on ``dataset`` with the BOP19 protocol plus ADD(-S), ADD, ADD-S, Proj2D, 5deg5cm.

    Args:
        renderer: a :class:`~.vsd.DepthRenderer`, "auto" (the project renderer when it imports and
            some target image has depth) or None (no VSD).
        progress: show a tqdm bar on stderr.
        error_types: subset of :data:`ERROR_TYPES` to compute ("mssd" and "mspd" are always computed).

    VSD is computed only for targets whose image has a depth file; ``metrics["vsd"].n_targets`` says
    over how many targets AR_VSD is taken.
    """
    cfg = config or EvalConfig()
    types = set(error_types) | {"mssd", "mspd"}
    if "ad" in types:
        types |= {"add", "adi"}
    notes: list[str] = []
    say = log or (lambda s: None)

    selection, per_target, counts = select_estimates(dataset, results, cfg.n_top)
    counts.update({"n_rows": len(results) + len(results.skipped), "n_skipped_rows": len(results.skipped),
                   "skipped_rows": [dataclasses.asdict(s) for s in results.skipped[:20]]})
    counts["time_per_image_s"] = _time_per_image(results)
    n_bad_time = _inconsistent_time_images(results)
    if n_bad_time:
        notes.append(f"{n_bad_time} image(s) have estimates with different times; time_per_image_s uses the "
                     f"first time of each image (the official toolkit rejects such files)")
    if counts["n_skipped_rows"]:
        notes.append(f"{counts['n_skipped_rows']} malformed results row(s) skipped "
                     f"(first: line {results.skipped[0].line}: {results.skipped[0].reason})")
    if counts["n_unknown_obj"]:
        notes.append(f"{counts['n_unknown_obj']} estimate(s) of object ids {counts['unknown_obj_ids']} "
                     f"absent from models_info.json skipped")
    if len(results) and counts["n_selected"] == 0:
        notes.append("no estimate belongs to a target (scene, image, object): wrong dataset, split or ids?")
    if counts["n_nonfinite_pose"]:
        notes.append(f"{counts['n_nonfinite_pose']} selected estimate(s) with NaN/inf R or t counted as misses")

    # ---- pairs (estimate x GT of the same object) and per-target groups
    targets = dataset.targets
    im_targets: dict[tuple, dict[int, int]] = {}
    for tg in targets:
        im_targets.setdefault((tg.scene_id, tg.im_id), {})[tg.obj_id] = tg.inst_count
    validity_cache: dict[tuple, np.ndarray] = {}
    G = len(targets)
    n_est = np.zeros(G, np.int64); n_gt = np.zeros(G, np.int64); offset = np.zeros(G, np.int64)
    count = np.zeros(G, np.int64)
    p_sel, p_gt, p_valid, p_Rg, p_tg, p_K, p_width = [], [], [], [], [], [], []
    width_cache: dict[int, int] = {}
    q = 0
    for g, tg in enumerate(targets):
        gts, visib, K = dataset.image_gt(tg.scene_id, tg.im_id)
        key = (tg.scene_id, tg.im_id)
        if key not in validity_cache:
            validity_cache[key] = gt_validity([o for o, _, _ in gts], visib, im_targets[key], cfg.visib_gt_min)
        valid = validity_cache[key]
        gt_ids = [j for j, (o, _, _) in enumerate(gts) if o == tg.obj_id]
        n_valid = int(valid[gt_ids].sum()) if gt_ids else 0
        count[g] = min(cfg.n_top, n_valid) if cfg.n_top > 0 else n_valid
        if tg.scene_id not in width_cache:
            width_cache[tg.scene_id] = dataset.image_size(tg.scene_id, tg.im_id)[0]
        sels = per_target[g]
        n_est[g], n_gt[g], offset[g] = len(sels), len(gt_ids), q
        for s in sels:
            for j in gt_ids:
                p_sel.append(s); p_gt.append(j); p_valid.append(bool(valid[j]))
                p_Rg.append(gts[j][1]); p_tg.append(gts[j][2]); p_K.append(K)
                p_width.append(width_cache[tg.scene_id])
                q += 1
    Q = q
    p_sel = np.asarray(p_sel, np.int64)
    p_gt = np.asarray(p_gt, np.int64)
    p_valid = np.asarray(p_valid, bool)
    p_Rg = np.asarray(p_Rg, np.float64).reshape(Q, 3, 3)
    p_tg = np.asarray(p_tg, np.float64).reshape(Q, 3)
    p_K = np.asarray(p_K, np.float64).reshape(Q, 3, 3)
    p_width = np.asarray(p_width, np.float64)
    rows = selection["row"][p_sel] if Q else np.zeros(0, np.int64)
    p_Re, p_te = results.R[rows], results.t[rows]
    p_obj = selection["obj_id"][p_sel] if Q else np.zeros(0, np.int64)
    p_finite = np.isfinite(p_Re).all(axis=(1, 2)) & np.isfinite(p_te).all(axis=1)
    groups = _Groups(n_est=n_est, n_gt=n_gt, offset=offset, pair_valid=p_valid, count=count,
                     obj=np.array([t.obj_id for t in targets], np.int64),
                     scene=np.array([t.scene_id for t in targets], np.int64))
    counts["n_targets"] = int(count.sum())
    counts["n_pairs"] = int(Q)
    say(f"{len(results)} estimates read, {counts['n_selected']} selected for {G} targets "
        f"({counts['n_targets']} instances), {Q} estimate x GT pairs")

    # ---- errors per pair
    errors: dict[str, np.ndarray] = {}
    point_types = [t for t in ("mssd", "mspd", "add", "adi", "proj") if t in types]
    for t in point_types:
        errors[t] = np.full(Q, np.inf)
    errors["re"] = np.full(Q, np.inf)
    errors["te"] = np.full(Q, np.inf)
    obj_list = sorted(set(p_obj.tolist()))
    bar = _progress(Q * len(point_types), progress, "pose errors")
    for obj in obj_list:
        idx = np.flatnonzero((p_obj == obj) & p_finite)
        if len(idx) == 0:
            bar.update(int((p_obj == obj).sum()) * len(point_types))
            continue
        info = dataset.models_info[obj]
        diameter = dataset.diameter(obj)
        pts = dataset.model_points(obj)
        Re, te_, Rg, tg_, K = p_Re[idx], p_te[idx], p_Rg[idx], p_tg[idx], p_K[idx]
        overlap = pose_errors.spheres_overlap(te_, tg_, diameter)
        ov = idx[overlap]
        sym_R = sym_t = None
        if "mssd" in types or "mspd" in types:
            sym_R, sym_t = symmetry_transformations(info, cfg.max_sym_disc_step)
        if "mssd" in types and len(ov):
            errors["mssd"][ov] = pose_errors.mssd(Re[overlap], te_[overlap], Rg[overlap], tg_[overlap], pts, sym_R, sym_t)
        bar.update(len(idx))
        if "mspd" in types:
            errors["mspd"][idx] = pose_errors.mspd(Re, te_, Rg, tg_, K, pts, sym_R, sym_t)
        bar.update(len(idx))
        if "add" in types and len(ov):
            errors["add"][ov] = pose_errors.add(Re[overlap], te_[overlap], Rg[overlap], tg_[overlap], pts)
        bar.update(len(idx))
        if "adi" in types and len(ov):
            errors["adi"][ov] = pose_errors.adi(Re[overlap], te_[overlap], Rg[overlap], tg_[overlap], pts,
                                                tree=cKDTree(pts), workers=cfg.workers)
        bar.update(len(idx))
        if "proj" in types:
            errors["proj"][idx] = pose_errors.proj(Re, te_, Rg, tg_, K, pts)
        bar.update(len(idx))
        errors["re"][idx] = pose_errors.re(Re, Rg)
        errors["te"][idx] = pose_errors.te(te_, tg_)
        bar.update((int((p_obj == obj).sum()) - len(idx)) * len(point_types))
    bar.close()
    if "ad" in types:
        sym_pair = np.array([is_symmetric(dataset.models_info[int(o)]) for o in p_obj], bool) if Q else np.zeros(0, bool)
        errors["ad"] = np.where(sym_pair, errors["adi"], errors["add"])
    errors["rete"] = np.stack([errors["re"], errors["te"]], axis=1)

    # ---- normalised errors, matching, recalls
    diam_pair = np.array([dataset.diameter(int(o)) for o in p_obj], np.float64) if Q else np.zeros(0)
    metrics: dict[str, MetricResult] = {}
    metrics["mssd"] = _metric("mssd", groups, _match_tp(groups, errors["mssd"] / diam_pair, cfg.mssd_correct_th),
                              cfg.mssd_correct_th)
    metrics["mspd"] = _metric("mspd", groups, _match_tp(groups, errors["mspd"] * (640.0 / p_width),
                                                        cfg.mspd_correct_th), cfg.mspd_correct_th)
    for name in ("ad", "add", "adi"):
        if name in errors:
            metrics[name] = _metric(name, groups, _match_tp(groups, errors[name] / diam_pair, [cfg.ad_th]), [cfg.ad_th])
            metrics[name + "_curve"] = _metric(name + "_curve", groups,
                                               _match_tp(groups, errors[name] / diam_pair, cfg.ad_curve_th),
                                               cfg.ad_curve_th)
    if "proj" in errors:
        metrics["proj"] = _metric("proj", groups, _match_tp(groups, errors["proj"], [cfg.proj_th]), [cfg.proj_th])
        metrics["proj_curve"] = _metric("proj_curve", groups, _match_tp(groups, errors["proj"], cfg.proj_curve_th),
                                        cfg.proj_curve_th)
    if "rete" in types:
        metrics["rete"] = _metric("rete", groups, _match_tp(groups, errors["rete"], np.array([cfg.rete_th])),
                                  [cfg.rete_th[0]], note=f"re < {cfg.rete_th[0]} deg and te < {cfg.rete_th[1]} mm")

    # ---- VSD (targets whose image has depth)
    if "vsd" in types and cfg.compute_vsd:
        vsd_res = _vsd_metric(dataset, targets, groups, per_target, selection, p_sel, p_gt, p_Re, p_te, p_Rg, p_tg,
                              p_K, p_obj, p_finite, cfg, renderer, progress, notes, say)
        if vsd_res is not None:
            metrics["vsd"], errors["vsd"], counts["n_images_with_depth"] = vsd_res
    report = EvalReport(config=cfg, metrics=metrics, counts=counts, notes=notes, selection=selection,
                        pairs={"sel": p_sel, "gt_id": p_gt, "valid": p_valid}, errors=errors)
    return report


def _time_per_image(results: Bop19Results) -> float | None:
    """Mean estimation time per image (toolkit rule: -1 when any time is negative); None if no rows."""
    if len(results) == 0:
        return None
    if (results.time < 0).any():
        return -1.0
    per_im: dict[tuple, float] = {}
    for s, i, t in zip(results.scene_id.tolist(), results.im_id.tolist(), results.time.tolist()):
        per_im.setdefault((s, i), t)
    return float(np.mean(list(per_im.values())))


def _inconsistent_time_images(results: Bop19Results) -> int:
    """Images whose estimates give different times (> 1 ms apart; the toolkit refuses such files)."""
    first: dict[tuple, float] = {}
    bad = set()
    for s, i, t in zip(results.scene_id.tolist(), results.im_id.tolist(), results.time.tolist()):
        key = (s, i)
        if key in first and abs(first[key] - t) > 0.001:
            bad.add(key)
        first.setdefault(key, t)
    return len(bad)


def _vsd_metric(dataset, targets, groups, per_target, selection, p_sel, p_gt, p_Re, p_te, p_Rg, p_tg, p_K,
                p_obj, p_finite, cfg, renderer, progress, notes, say):
    """VSD errors [Q, T] (NaN where not computed) and the VSD MetricResult over targets with depth."""
    G = len(targets)
    has_depth = np.array([dataset.depth_path(t.scene_id, t.im_id) is not None for t in targets], bool)
    n_images = len({(t.scene_id, t.im_id) for t, h in zip(targets, has_depth) if h})
    if not has_depth.any():
        notes.append("VSD not computed: no depth images in the dataset")
        return None
    if isinstance(renderer, str):
        if renderer != "auto":
            raise ValueError(f"renderer must be a DepthRenderer, 'auto' or None, got {renderer!r}")
        from .vsd import ProjectDepthRenderer, renderer_available
        ok, why = renderer_available()
        if not ok:
            notes.append(f"VSD not computed: {why}")
            return None
        try:
            renderer = ProjectDepthRenderer(dataset, obj_ids=sorted({t.obj_id for t, h in zip(targets, has_depth) if h}))
        except Exception as exc:  # no GL context, broken mesh, ...: VSD is reported as not computed
            notes.append(f"VSD not computed: the project renderer failed to start ({type(exc).__name__}: {exc})")
            return None
    if renderer is None:
        notes.append("VSD not computed: no renderer")
        return None
    taus = np.asarray(cfg.vsd_taus, np.float64)
    Q = len(p_sel)
    err = np.full((Q, len(taus)), np.nan)
    # pairs of targets with depth, grouped by image
    pair_target = selection["target"][p_sel] if Q else np.zeros(0, np.int64)
    by_image: dict[tuple, list[int]] = {}
    for qi in np.flatnonzero(has_depth[pair_target]) if Q else []:
        t = targets[int(pair_target[qi])]
        by_image.setdefault((t.scene_id, t.im_id), []).append(int(qi))
    bar = _progress(sum(len(v) for v in by_image.values()), progress, "VSD")
    for (scene_id, im_id), qs in by_image.items():
        depth_test = dataset.load_depth_mm(scene_id, im_id)
        size = depth_test.shape
        qs = np.asarray(qs)
        for obj in sorted(set(p_obj[qs].tolist())):
            qo = qs[p_obj[qs] == obj]
            diameter = dataset.diameter(obj)
            overlap = p_finite[qo] & pose_errors.sphere_projections_overlap(p_te[qo], p_tg[qo], 0.5 * diameter)
            err[qo[~overlap]] = 1.0
            qr = qo[overlap]
            if len(qr):
                K = p_K[qr]
                d_est = renderer.render_depth(obj, p_Re[qr], p_te[qr], K, size)
                gt_keys = sorted(set(p_gt[qr].tolist()))
                g_first = [int(qr[p_gt[qr] == j][0]) for j in gt_keys]
                d_gt_all = renderer.render_depth(obj, p_Rg[g_first], p_tg[g_first], p_K[g_first], size)
                d_gt = {j: d_gt_all[k] for k, j in enumerate(gt_keys)}
                for k, qi in enumerate(qr):
                    err[qi] = vsd_errors(d_est[k], d_gt[int(p_gt[qi])], depth_test, p_K[qi], cfg.vsd_delta, taus,
                                         diameter)
            bar.update(len(qo))
    bar.close()
    ths = np.asarray(cfg.vsd_correct_th, np.float64)
    T, C = len(taus), len(ths)
    filled = np.where(np.isnan(err), np.inf, err)
    tp = np.zeros((G, T * C), np.int64)
    for ti in range(T):
        tp[:, ti * C:(ti + 1) * C] = _match_tp(groups, filled[:, ti], ths)
    n_vsd = int(np.where(has_depth, groups.count, 0).sum())
    note = f"VSD over the {n_vsd} of {int(groups.count.sum())} targets whose image has depth ({n_images} image(s))"
    if n_vsd < groups.count.sum():
        notes.append(note)
    say(note)
    metric = _metric("vsd", groups, tp, np.tile(ths, T), mask=has_depth, taus=np.repeat(taus, C), note=note)
    return metric, err, n_images
