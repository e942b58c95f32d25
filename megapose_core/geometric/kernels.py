"""Compiled loops of the geometric model (numba): where a batch of a few hundred points per object runs
through dozens of small steps (an ICP iteration, a verification), numpy spends its time on the cost of
each call, not on the arithmetic; one loop over the points, compiled, does the same work in microseconds.

Each kernel writes its results into arrays given by the caller and follows the rules of the function
that calls it, where those rules are documented: :func:`align_points` for
:func:`.sparse_icp.align_points_to_depth`, :func:`coarse_scores` for :func:`.sparse_scores.score_hypotheses`.

Compiled on first use and cached on disk (``cache=True``: numba's cache beside this file, or
``$NUMBA_CACHE_DIR`` where the package folder is read-only). One thread each, without the GIL
(``nogil``): a node's tracking step and its background object search run side by side on two cores.
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _read_depth(depth, v, u):
    """Depth at an integer pixel, 0 where it is not a measurement (NaN, inf, ≤ 0)."""
    o = depth[v, u]
    if not (o > 0.0) or not math.isfinite(o):
        return 0.0
    return float(o)


@numba.njit(cache=True)
def _solve6(A, b, x):
    """x = A⁻¹ b for a symmetric positive definite 6 × 6 system (Cholesky; A and b are overwritten).
    Returns False when A is not positive definite."""
    for j in range(6):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if s <= 0.0:
            return False
        A[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            t = A[i, j]
            for k in range(j):
                t -= A[i, k] * A[j, k]
            A[i, j] = t / A[j, j]
    for i in range(6):
        t = b[i]
        for k in range(i):
            t -= A[i, k] * b[k]
        b[i] = t / A[i, i]
    for i in range(5, -1, -1):
        t = b[i]
        for k in range(i + 1, 6):
            t -= A[k, i] * x[k]
        x[i] = t / A[i, i]
    return True


@numba.njit(cache=True)
def _twist_step(x, c, step):
    """[4, 4] rigid motion of the twist x [6] (rotation vector, translation) rotating about the point c [3]
    (Rodrigues; the twist_to_T of megapose_core.geometry.transforms, then moved to rotate about c)."""
    wx, wy, wz = x[0], x[1], x[2]
    theta = math.sqrt(wx * wx + wy * wy + wz * wz)
    if theta > 1e-12:
        kx, ky, kz = wx / theta, wy / theta, wz / theta
    else:
        kx = ky = kz = 0.0
    s, v = math.sin(theta), 1.0 - math.cos(theta)
    # R = I + s [k]x + v [k]x²
    step[0, 0] = 1.0 + v * (-(ky * ky + kz * kz))
    step[0, 1] = -s * kz + v * kx * ky
    step[0, 2] = s * ky + v * kx * kz
    step[1, 0] = s * kz + v * kx * ky
    step[1, 1] = 1.0 + v * (-(kx * kx + kz * kz))
    step[1, 2] = -s * kx + v * ky * kz
    step[2, 0] = -s * ky + v * kx * kz
    step[2, 1] = s * kx + v * ky * kz
    step[2, 2] = 1.0 + v * (-(kx * kx + ky * ky))
    for i in range(3):
        step[i, 3] = x[3 + i] + c[i] - (step[i, 0] * c[0] + step[i, 1] * c[1] + step[i, 2] * c[2])
        step[3, i] = 0.0
    step[3, 3] = 1.0


@numba.njit(cache=True, nogil=True)
def align_points(p0, n0, use, depth, K, gates, huber, min_matches, min_iterations, converged_rad, converged_m,
                 max_step_rad, normal_step, normal_min_cos, damping_rel, T, n_matches, last_iteration):
    """Point-to-plane ICP of each object b of p0 [B, P, 3] (normals n0, ``use`` [B, P] bool) onto ``depth``
    [H, W] (float32 metres) seen with K [3, 3], the gate of iteration i for object b ``gates[i, b]``; writes
    the motion T [B, 4, 4], the matches of the last iteration ``n_matches`` [B] and the iteration at which
    each object stopped ``last_iteration`` [B]. ``huber`` < 0: gate / 3. The rules are those of
    :func:`megapose_core.geometric.sparse_icp.align_points_to_depth`."""
    B, P = p0.shape[0], p0.shape[1]
    H, W = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    steps = gates.shape[0]
    cos2 = normal_min_cos * normal_min_cos
    for b in range(B):
        p = np.empty((P, 3))
        nn = np.empty((P, 3))
        r = np.empty(P)
        wgt = np.empty(P)
        AtA = np.empty((6, 6))
        Atb = np.empty(6)
        x = np.empty(6)
        c = np.empty(3)
        step = np.empty((4, 4))
        Tn = np.empty((4, 4))
        a = np.empty(6)
        for i in range(4):
            for j in range(4):
                T[b, i, j] = 1.0 if i == j else 0.0
        last_iteration[b] = steps
        for it in range(1, steps + 1):
            gate = gates[it - 1, b]
            delta = gate / 3.0 if huber < 0 else huber
            count = 0
            c[0] = c[1] = c[2] = 0.0
            for k in range(P):
                wgt[k] = 0.0
                if not use[b, k]:
                    continue
                for i in range(3):
                    p[k, i] = (T[b, i, 0] * p0[b, k, 0] + T[b, i, 1] * p0[b, k, 1] + T[b, i, 2] * p0[b, k, 2]
                               + T[b, i, 3])
                    nn[k, i] = T[b, i, 0] * n0[b, k, 0] + T[b, i, 1] * n0[b, k, 1] + T[b, i, 2] * n0[b, k, 2]
                z = p[k, 2]
                if not z > 1e-6:
                    continue
                fu = fx * p[k, 0] / z + cx
                fv = fy * p[k, 1] / z + cy
                if not (fu > -0.5 and fu < W - 0.5 and fv > -0.5 and fv < H - 0.5):
                    continue
                u = int(math.floor(fu + 0.5))
                v = int(math.floor(fv + 0.5))
                o = _read_depth(depth, v, u)
                if o == 0.0 or abs(o - z) >= gate:
                    continue
                # The observed surface's normal (depth normal_step to the right and below) must face like the
                # model's; no evidence against where a neighbour has no depth.
                ur, vd = min(u + normal_step, W - 1), min(v + normal_step, H - 1)
                o_r, o_d = depth[v, ur], depth[vd, u]
                if o_r > 0.0 and o_d > 0.0:
                    ax, ay, az = (u - cx) / fx * (o_d - o), ((vd - cy) * o_d - (v - cy) * o) / fy, o_d - o
                    bx, by, bz = ((ur - cx) * o_r - (u - cx) * o) / fx, (v - cy) / fy * (o_r - o), o_r - o
                    mx, my, mz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
                    dot = mx * nn[k, 0] + my * nn[k, 1] + mz * nn[k, 2]
                    norm2 = mx * mx + my * my + mz * mz
                    if norm2 > 0.0 and math.isfinite(norm2) and not (dot > 0.0 and dot * dot >= cos2 * norm2):
                        continue
                qx, qy = (u - cx) * o / fx, (v - cy) * o / fy
                r[k] = (qx - p[k, 0]) * nn[k, 0] + (qy - p[k, 1]) * nn[k, 1] + (o - z) * nn[k, 2]
                wgt[k] = 1.0 if abs(r[k]) <= delta else delta / max(abs(r[k]), 1e-12)
                count += 1
                c[0] += p[k, 0]
                c[1] += p[k, 1]
                c[2] += p[k, 2]
            n_matches[b] = count
            if count < min_matches:
                last_iteration[b] = it
                break
            c[0] /= count
            c[1] /= count
            c[2] /= count
            for i in range(6):
                Atb[i] = 0.0
                for j in range(6):
                    AtA[i, j] = 0.0
            for k in range(P):
                if wgt[k] == 0.0:
                    continue
                dx, dy, dz = p[k, 0] - c[0], p[k, 1] - c[1], p[k, 2] - c[2]
                a[0] = dy * nn[k, 2] - dz * nn[k, 1]
                a[1] = dz * nn[k, 0] - dx * nn[k, 2]
                a[2] = dx * nn[k, 1] - dy * nn[k, 0]
                a[3], a[4], a[5] = nn[k, 0], nn[k, 1], nn[k, 2]
                w = wgt[k]
                for i in range(6):
                    wa = w * a[i]
                    Atb[i] += wa * r[k]
                    for j in range(i + 1):
                        AtA[i, j] += wa * a[j]
            trace = 0.0
            for i in range(6):
                trace += AtA[i, i]
                for j in range(i):
                    AtA[j, i] = AtA[i, j]
            damping = damping_rel * trace / 6.0 + 1e-12
            for i in range(6):
                AtA[i, i] += damping
            if not _solve6(AtA, Atb, x):
                last_iteration[b] = it
                break
            rot = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
            move = math.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
            scale = min(1.0, gate / max(move, 1e-12), max_step_rad / max(rot, 1e-12))
            for i in range(6):
                x[i] *= scale
            rot *= scale
            move *= scale
            _twist_step(x, c, step)
            for i in range(4):
                for j in range(4):
                    Tn[i, j] = (step[i, 0] * T[b, 0, j] + step[i, 1] * T[b, 1, j] + step[i, 2] * T[b, 2, j]
                                + step[i, 3] * T[b, 3, j])
            T[b] = Tn
            if it >= min_iterations and rot < converged_rad and move < converged_m:
                last_iteration[b] = it
                break


@numba.njit(cache=True)
def _lower_median(values, n):
    """The lower middle of values[:n] (the rule of torch.median), by quickselect (reorders values[:n])."""
    k = (n - 1) // 2
    lo, hi = 0, n - 1
    while lo < hi:
        pivot = values[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while values[i] < pivot:
                i += 1
            while values[j] > pivot:
                j -= 1
            if i <= j:
                values[i], values[j] = values[j], values[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return values[k]


@numba.njit(cache=True, nogil=True)
def coarse_scores(view_directions, view_points, view_valid, view_contour, contour_valid, label_idx, TCO, boxes, tau,
                  depth, K, with_shift, min_samples, scores, shifts):
    """Score of each hypothesis n: pose TCO [N, 4, 4] of mesh ``label_idx[n]``, whose nearest viewpoint's
    surface points (``view_points`` [L, V, P, 3] float32, ``view_valid`` [L, V, P]) and contour points
    (``view_contour`` [L, V, C, 3], ``contour_valid``) are moved into the camera frame and read in ``depth``
    [H, W] (float32 metres) with K. With ``with_shift`` the points are first moved along the depth axis by the
    robust depth offset (written to ``shifts`` [N]: :func:`.depth_agreement.depth_shift`, window max(2τ, 2 cm));
    ``scores`` [N] = depth agreement within ``tau[n]`` (:func:`.depth_agreement.depth_agreement`) × IoU of the
    visible points' box with ``boxes[n]`` (:func:`.sparse_scores.coarse_scores`)."""
    N = TCO.shape[0]
    V, P, C = view_points.shape[1], view_points.shape[2], view_contour.shape[2]
    H, W = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for n in range(N):
        z = np.empty(P + C)
        o = np.empty(P + C)
        u = np.empty(P + C, np.int64)
        v = np.empty(P + C, np.int64)
        buf = np.empty(P)
        li = label_idx[n]
        # Nearest viewpoint: the camera's direction in the object frame, -R^T t.
        camx = -(TCO[n, 0, 0] * TCO[n, 0, 3] + TCO[n, 1, 0] * TCO[n, 1, 3] + TCO[n, 2, 0] * TCO[n, 2, 3])
        camy = -(TCO[n, 0, 1] * TCO[n, 0, 3] + TCO[n, 1, 1] * TCO[n, 1, 3] + TCO[n, 2, 1] * TCO[n, 2, 3])
        camz = -(TCO[n, 0, 2] * TCO[n, 0, 3] + TCO[n, 1, 2] * TCO[n, 1, 3] + TCO[n, 2, 2] * TCO[n, 2, 3])
        best, view = -1e300, 0
        for k in range(V):
            d = (view_directions[li, k, 0] * camx + view_directions[li, k, 1] * camy
                 + view_directions[li, k, 2] * camz)
            if d > best:
                best, view = d, k
        for k in range(P + C):
            if k < P:
                px, py, pz = view_points[li, view, k, 0], view_points[li, view, k, 1], view_points[li, view, k, 2]
                ok = view_valid[li, view, k]
            else:
                j = k - P
                px, py, pz = view_contour[li, view, j, 0], view_contour[li, view, j, 1], view_contour[li, view, j, 2]
                ok = contour_valid[li, view, j]
            # float32 points and pose, as the torch path moves them
            qx = np.float32(TCO[n, 0, 0]) * px + np.float32(TCO[n, 0, 1]) * py + np.float32(TCO[n, 0, 2]) * pz + np.float32(TCO[n, 0, 3])
            qy = np.float32(TCO[n, 1, 0]) * px + np.float32(TCO[n, 1, 1]) * py + np.float32(TCO[n, 1, 2]) * pz + np.float32(TCO[n, 1, 3])
            qz = np.float32(TCO[n, 2, 0]) * px + np.float32(TCO[n, 2, 1]) * py + np.float32(TCO[n, 2, 2]) * pz + np.float32(TCO[n, 2, 3])
            z[k] = max(float(qz), 0.0) if ok else 0.0
            o[k] = 0.0
            u[k] = 0
            v[k] = 0
            if qz > 1e-6:
                fu = fx * qx / qz + cx
                fv = fy * qy / qz + cy
                inside = fu > -0.5 and fu < W - 0.5 and fv > -0.5 and fv < H - 0.5
                ui = int(math.floor(fu + 0.5)) if fu > -1e9 else 0
                vi = int(math.floor(fv + 0.5)) if fv > -1e9 else 0
                u[k] = min(max(ui, 0), W - 1)
                v[k] = min(max(vi, 0), H - 1)
                if inside:
                    o[k] = _read_depth(depth, v[k], u[k])
        shift = 0.0
        if with_shift:
            window = max(2.0 * tau[n], 0.02)
            m = 0
            for k in range(P):
                if z[k] > 0.0 and o[k] > 0.0:
                    buf[m] = o[k] - z[k]
                    m += 1
            if m > 0:
                first = _lower_median(buf, m)
                q = 0
                for k in range(P):
                    if z[k] > 0.0 and o[k] > 0.0 and abs(o[k] - z[k] - first) < window:
                        buf[q] = o[k] - z[k]
                        q += 1
                if q >= min_samples:
                    shift = _lower_median(buf, q)
                elif m >= min_samples:
                    shift = first
            shifts[n] = shift
        t = tau[n]
        weight, n_agree, n_free = 0.0, 0, 0
        x1, y1, x2, y2 = 1e300, 1e300, -1e300, -1e300
        for k in range(P + C):
            if z[k] <= 0.0:
                continue
            zk = z[k] + shift
            if k < P and o[k] > 0.0:
                d = o[k] - zk
                if abs(d) < t:
                    n_agree += 1
                    weight += 1.0 - (d / t) * (d / t)
                elif d >= t:
                    n_free += 1
            if o[k] == 0.0 or o[k] > zk - t:
                x1, y1 = min(x1, float(u[k])), min(y1, float(v[k]))
                x2, y2 = max(x2, float(u[k])), max(y2, float(v[k]))
        denom = n_agree + n_free
        agreement = weight / max(denom, 1) if denom >= min_samples else 0.0
        iou = 0.0
        if x2 >= x1:
            x2 += 1.0
            y2 += 1.0
            iw = max(0.0, min(x2, boxes[n, 2]) - max(x1, boxes[n, 0]))
            ih = max(0.0, min(y2, boxes[n, 3]) - max(y1, boxes[n, 1]))
            inter = iw * ih
            union = (x2 - x1) * (y2 - y1) + max(boxes[n, 2] - boxes[n, 0], 0.0) * max(boxes[n, 3] - boxes[n, 1], 0.0) - inter
            iou = inter / union if union > 0 else 0.0
        scores[n] = agreement * iou
