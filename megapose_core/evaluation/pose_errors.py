"""Pose error functions of the BOP toolkit, batched over P (estimate, GT) pairs of one object.

Conventions: R [P, 3, 3] model -> camera, t [P, 3] in mm, model points ``pts`` [N, 3] in mm (all
vertices of ``models_eval``), K [P, 3, 3] (or [3, 3], broadcast). Every function returns [P] float64.
All arithmetic is float64 like the toolkit; all symmetries x all points are processed at once per
chunk of (pair, symmetry) combinations (``chunk_elems`` points per chunk bounds the temporaries).

Definitions (Hodan et al., BOP 2019 / ECCVW 2016; Hinterstoisser et al. ACCV 2012; Brachmann CVPR 2016):

* MSSD = min_s max_x || (R_e x + t_e) - (R_g (S_R x + S_t) + t_g) ||              (mm)
* MSPD = min_s max_x || pi(K, R_e, t_e, x) - pi(K, R_g S_R, R_g S_t + t_g, x) ||  (px)
* ADD  = mean_x || (R_e x + t_e) - (R_g x + t_g) ||                               (mm)
* ADI (ADD-S) = mean_{x in GT} min_{y in est} || (R_g x + t_g) - (R_e y + t_e) ||  (mm)
* Proj2D = mean_x || pi(K, R_e, t_e, x) - pi(K, R_g, t_g, x) ||                   (px)
* re = arccos((tr(R_e R_g^-1) - 1) / 2) in degrees; te = || t_e - t_g || (mm)

The early-outs of ``eval_calc_errors.py`` (infinite MSSD / AD* when the bounding spheres do not
overlap) are applied by :mod:`.scoring`, not here.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

DEFAULT_CHUNK_ELEMS = 2_000_000
SYM_CHUNK_ELEMS = 1 << 16          # points per chunk for MSSD / MSPD (cache-sized temporaries)


def _as_batch(R, t):
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    if len(R) != len(t):
        raise ValueError(f"R and t batch sizes differ: {len(R)} vs {len(t)}")
    return R, t


def _K_batch(K, P):
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (3, 3):
        return np.broadcast_to(K, (P, 3, 3))
    K = K.reshape(-1, 3, 3)
    if len(K) != P:
        raise ValueError(f"K batch size {len(K)} does not match {P} poses")
    return K


def _check_pts(pts):
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"model points must be [N, 3] with N > 0, got {pts.shape}")
    return pts


def _transform(R, t, pts_T):
    """[P, 3, 3], [P, 3], [3, N] -> [P, 3, N] = R @ pts + t (one BLAS matmul)."""
    P = len(R)
    out = (R.reshape(P * 3, 3) @ pts_T).reshape(P, 3, -1)
    out += t[:, :, None]
    return out


def _sym_poses(R_g, t_g, sym_R, sym_t):
    """GT poses composed with the symmetries: [P, S, 3, 3] R_g S_R and [P, S, 3] R_g S_t + t_g."""
    R_gs = np.einsum("pij,sjk->psik", R_g, sym_R)
    t_gs = np.einsum("pij,sj->psi", R_g, sym_t) + t_g[:, None, :]
    return R_gs, t_gs


def _chunks(P, per_pair, chunk_elems):
    step = max(1, int(chunk_elems // max(per_pair, 1)))
    for start in range(0, P, step):
        yield slice(start, min(P, start + step))


def _flat_sym_poses(R_g, t_g, sym_R, sym_t):
    """GT poses composed with every symmetry, flattened: [P * S, 3, 3], [P * S, 3], pair index [P * S]."""
    P, S = len(R_g), len(sym_R)
    R_gs, t_gs = _sym_poses(R_g, t_g, sym_R, sym_t)
    return R_gs.reshape(P * S, 3, 3), t_gs.reshape(P * S, 3), np.repeat(np.arange(P), S)


def mssd(R_e, t_e, R_g, t_g, pts, sym_R, sym_t, chunk_elems: int = SYM_CHUNK_ELEMS) -> np.ndarray:
    """[P] Maximum Symmetry-aware Surface Distance (mm); sym_R [S, 3, 3], sym_t [S, 3] (identity included).

    The P x S (pair, symmetry) combinations are processed in chunks of about ``chunk_elems`` points
    (small, cache-resident temporaries: the fastest on CPU for both a few and hundreds of symmetries).
    """
    R_e, t_e = _as_batch(R_e, t_e)
    R_g, t_g = _as_batch(R_g, t_g)
    pts_T = _check_pts(pts).T.copy()
    sym_R = np.asarray(sym_R, np.float64).reshape(-1, 3, 3)
    sym_t = np.asarray(sym_t, np.float64).reshape(-1, 3)
    P, S, N = len(R_e), len(sym_R), pts_T.shape[1]
    est = _transform(R_e, t_e, pts_T) if P * N <= 4 * DEFAULT_CHUNK_ELEMS else None
    R_f, t_f, pair = _flat_sym_poses(R_g, t_g, sym_R, sym_t)
    sq_max = np.empty(P * S)
    for sl in _chunks(P * S, N, chunk_elems):
        e = est[pair[sl]] if est is not None else _transform(R_e[pair[sl]], t_e[pair[sl]], pts_T)
        d = _transform(R_f[sl], t_f[sl], pts_T)
        d -= e
        sq_max[sl] = np.einsum("mdn,mdn->mn", d, d).max(axis=1)
    return np.sqrt(sq_max.reshape(P, S).min(axis=1))


def _project(M, pts_h_T):
    """[B, 3, 4] projection matrices, [4, N] homogeneous points -> [B, 2, N] pixels."""
    B = len(M)
    x = (M.reshape(B * 3, 4) @ pts_h_T).reshape(B, 3, -1)
    with np.errstate(divide="ignore", invalid="ignore"):   # points at z = 0 give inf / NaN errors (misses)
        return x[:, :2] / x[:, 2:3]


def _proj_matrix(K, R, t):
    """K [B, 3, 3] @ [R | t] -> [B, 3, 4]."""
    return K @ np.concatenate([R, t[..., None]], axis=-1)


def mspd(R_e, t_e, R_g, t_g, K, pts, sym_R, sym_t, chunk_elems: int = SYM_CHUNK_ELEMS) -> np.ndarray:
    """[P] Maximum Symmetry-aware Projection Distance (px, not yet scaled by 640 / image width)."""
    R_e, t_e = _as_batch(R_e, t_e)
    R_g, t_g = _as_batch(R_g, t_g)
    pts = _check_pts(pts)
    pts_h_T = np.concatenate([pts, np.ones((len(pts), 1))], axis=1).T.copy()
    sym_R = np.asarray(sym_R, np.float64).reshape(-1, 3, 3)
    sym_t = np.asarray(sym_t, np.float64).reshape(-1, 3)
    P, S, N = len(R_e), len(sym_R), len(pts)
    K = _K_batch(K, P)
    M_e = _proj_matrix(K, R_e, t_e)                                                  # [P, 3, 4]
    est = _project(M_e, pts_h_T) if P * N <= 4 * DEFAULT_CHUNK_ELEMS else None
    R_f, t_f, pair = _flat_sym_poses(R_g, t_g, sym_R, sym_t)
    M_g = _proj_matrix(K[pair], R_f, t_f)                                           # [P * S, 3, 4]
    sq_max = np.empty(P * S)
    for sl in _chunks(P * S, N, chunk_elems):
        e = est[pair[sl]] if est is not None else _project(M_e[pair[sl]], pts_h_T)
        d = _project(M_g[sl], pts_h_T)
        d -= e
        sq_max[sl] = np.einsum("mdn,mdn->mn", d, d).max(axis=1)
    return np.sqrt(sq_max.reshape(P, S).min(axis=1))


def add(R_e, t_e, R_g, t_g, pts, chunk_elems: int = DEFAULT_CHUNK_ELEMS) -> np.ndarray:
    """[P] ADD: mean distance of corresponding model points (mm)."""
    R_e, t_e = _as_batch(R_e, t_e)
    R_g, t_g = _as_batch(R_g, t_g)
    pts_T = _check_pts(pts).T.copy()
    P, N = len(R_e), pts_T.shape[1]
    out = np.empty(P)
    for sl in _chunks(P, N, chunk_elems):
        d = _transform(R_e[sl], t_e[sl], pts_T) - _transform(R_g[sl], t_g[sl], pts_T)
        out[sl] = np.sqrt(np.einsum("pdn,pdn->pn", d, d)).mean(axis=1)
    return out


def proj(R_e, t_e, R_g, t_g, K, pts, chunk_elems: int = DEFAULT_CHUNK_ELEMS) -> np.ndarray:
    """[P] Proj2D: mean distance of the projections of corresponding model points (px)."""
    R_e, t_e = _as_batch(R_e, t_e)
    R_g, t_g = _as_batch(R_g, t_g)
    pts = _check_pts(pts)
    pts_h_T = np.concatenate([pts, np.ones((len(pts), 1))], axis=1).T.copy()
    P, N = len(R_e), len(pts)
    K = _K_batch(K, P)
    out = np.empty(P)
    for sl in _chunks(P, N, chunk_elems):
        d = _project(_proj_matrix(K[sl], R_e[sl], t_e[sl]), pts_h_T) \
            - _project(_proj_matrix(K[sl], R_g[sl], t_g[sl]), pts_h_T)
        out[sl] = np.sqrt(np.einsum("pdn,pdn->pn", d, d)).mean(axis=1)
    return out


def adi(R_e, t_e, R_g, t_g, pts, tree: cKDTree | None = None, orthonormal_tol: float = 1e-4,
        workers: int = 1, chunk_elems: int = DEFAULT_CHUNK_ELEMS) -> np.ndarray:
    """[P] ADI / ADD-S: mean over GT-posed points of the distance to the nearest estimate-posed point (mm).

    Nearest neighbours are searched in the model frame with one KD-tree of ``pts`` (built once per
    object, or passed as ``tree``): for an orthonormal R_e, the nearest estimate-posed point of g is
    the one whose model point is nearest to R_e^T (g - t_e). The distance to that point is then
    recomputed in the camera frame, as the toolkit computes it. Estimates whose R_e is not orthonormal
    within ``orthonormal_tol`` get a camera-frame KD-tree of their own (exact, slower).
    ``workers``: threads for the KD-tree queries (scipy ``cKDTree.query``).
    """
    R_e, t_e = _as_batch(R_e, t_e)
    R_g, t_g = _as_batch(R_g, t_g)
    pts = _check_pts(pts)
    if tree is None:
        tree = cKDTree(pts)
    P, N = len(R_e), len(pts)
    pts_T = pts.T.copy()
    out = np.empty(P)
    gram_err = np.abs(np.einsum("pji,pjk->pik", R_e, R_e) - np.eye(3)).max(axis=(1, 2)) if P else np.zeros(0)
    fast = np.flatnonzero(gram_err <= orthonormal_tol)
    for sl in _chunks(len(fast), N, chunk_elems):
        ids = fast[sl]
        g = _transform(R_g[ids], t_g[ids], pts_T)                                   # [n, 3, N] GT-posed
        local = np.einsum("pji,pjn->pin", R_e[ids], g - t_e[ids][:, :, None])      # R_e^T (g - t_e)
        _, nn = tree.query(local.transpose(0, 2, 1).reshape(-1, 3), k=1, workers=workers)
        nn = nn.reshape(len(ids), N)
        e = _transform(R_e[ids], t_e[ids], pts_T)                                   # [n, 3, N] est-posed
        e_nn = np.take_along_axis(e, nn[:, None, :], axis=2)
        d = g - e_nn
        out[ids] = np.sqrt(np.einsum("pdn,pdn->pn", d, d)).mean(axis=1)
    for i in np.flatnonzero(gram_err > orthonormal_tol):
        g = pts @ R_g[i].T + t_g[i]
        d, _ = cKDTree(pts @ R_e[i].T + t_e[i]).query(g, k=1, workers=workers)
        out[i] = d.mean()
    return out


def re(R_e, R_g) -> np.ndarray:
    """[P] rotation error in degrees, arccos((tr(R_e inv(R_g)) - 1) / 2) clipped to [-1, 1] (toolkit form)."""
    R_e = np.asarray(R_e, np.float64).reshape(-1, 3, 3)
    R_g = np.asarray(R_g, np.float64).reshape(-1, 3, 3)
    cos = 0.5 * (np.trace(R_e @ np.linalg.inv(R_g), axis1=1, axis2=2) - 1.0)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def te(t_e, t_g) -> np.ndarray:
    """[P] translation error || t_e - t_g || (mm)."""
    t_e = np.asarray(t_e, np.float64).reshape(-1, 3)
    t_g = np.asarray(t_g, np.float64).reshape(-1, 3)
    return np.linalg.norm(t_e - t_g, axis=1)


def spheres_overlap(t_e, t_g, diameter: float) -> np.ndarray:
    """[P] bool: the model's bounding spheres (radius d/2) at t_e and t_g overlap, ||t_e - t_g|| < d."""
    return te(t_e, t_g) < diameter


def sphere_projections_overlap(t_e, t_g, radius: float) -> np.ndarray:
    """[P] bool: the (approximated) image projections of spheres of ``radius`` at t_e and t_g overlap.

    Toolkit rule (``misc.overlapping_sphere_projections``): False when either z is 0; otherwise the
    distance between the normalised centre projections is below radius (1 / z_e + 1 / z_g).
    """
    t_e = np.asarray(t_e, np.float64).reshape(-1, 3)
    t_g = np.asarray(t_g, np.float64).reshape(-1, 3)
    out = np.zeros(len(t_e), dtype=bool)
    ok = (t_e[:, 2] != 0) & (t_g[:, 2] != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        p1 = t_e[:, :2] / t_e[:, 2:3]
        p2 = t_g[:, :2] / t_g[:, 2:3]
        dist = np.linalg.norm(p1 - p2, axis=1)
        thresh = radius * (1.0 / t_e[:, 2] + 1.0 / t_g[:, 2])
        out[ok] = dist[ok] < thresh[ok]
    return out
