"""Compiled loops of the geometric model (numba): where a batch of a few hundred points per object runs
through dozens of small steps (an ICP iteration, a verification), numpy spends its time on the cost of
each call, not on the arithmetic; one loop over the points, compiled, does the same work in microseconds.

Each kernel writes its results into arrays given by the caller and follows the rules of the function
that calls it, where those rules are documented: :func:`align_points` for
:func:`.sparse_icp.align_points_to_depth`, :func:`coarse_scores` for :func:`.sparse_scores.score_hypotheses`,
:func:`verification_terms` for :func:`.verification.verify` (whose numpy twin is kept as its reference).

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


@numba.njit(cache=True, inline="always")
def _project(K, x, y, z):
    """Pixel coordinates of a camera-frame point: K p over its depth clamped to 0.1 m
    (megapose_core.geometry.pixels.camera_to_pixels)."""
    s = max(z, 0.1)
    return (K[0, 0] * x + K[0, 2] * z) / s, (K[1, 1] * y + K[1, 2] * z) / s


@numba.njit(cache=True, inline="always")
def _nearest(u, v, H, W):
    """(column, row, inside) of the nearest pixel (megapose_core.geometry.pixels.nearest_pixels; the
    indices are only meaningful when inside)."""
    inside = u > -0.5 and u < W - 0.5 and v > -0.5 and v < H - 0.5
    if not inside:
        return 0, 0, False
    return min(max(int(math.floor(u + 0.5)), 0), W - 1), min(max(int(math.floor(v + 0.5)), 0), H - 1), True


@numba.njit(cache=True, inline="always")
def _depth_at(depth, u, v):
    """(observed depth at float pixel coordinates, 0 outside the image or unmeasured; inside)
    (megapose_core.geometry.depth.sample_depth)."""
    col, row, inside = _nearest(u, v, depth.shape[0], depth.shape[1])
    if not inside:
        return 0.0, False
    return _read_depth(depth, row, col), True


@numba.njit(cache=True, nogil=True)
def verification_terms(points, valid, colors, has_color, contour_points, contour_dirs, contour_valid, depth, rgb,
                       rgb_scale, K, depth_tau, contour_tau, jump, inside_px, outside_px, min_contour,
                       outline_prior, chroma_mismatch, min_color, dark, min_samples, out_u, out_v, out_visible,
                       out_terms):
    """The per-pose terms of :func:`.verification.verify` (its numpy twin ``_terms_numpy`` is the reference),
    one pass over each pose's samples.

    Inputs: ``points`` [B, N, 3] float64, ``valid`` [B, N] bool, ``colors`` [B, N, 3] float64 (NaN: not looked
    up), ``has_color`` [B] bool (all False: no colour term), ``contour_points`` [B, M, 3], ``contour_dirs``
    [B, M, 2], ``contour_valid`` [B, M]; the frame's ``depth`` [H, W] float32 metres, ``rgb`` [H, W, 3]
    (divided by ``rgb_scale``), ``K`` [3, 3] float64; the settings (``outside_px`` [k] float64).

    Writes: ``out_u``, ``out_v`` [B, N] the samples' pixel coordinates, ``out_visible`` [B, N] the samples
    rendered and not occluded, ``out_terms`` [B, 7]: depth agreement, measured, hidden, outline, outline
    samples counted, colour (NaN: none), colour samples.
    """
    B, N = valid.shape
    M = contour_valid.shape[1]
    H, W = depth.shape
    inv_cm2 = 1.0 / chroma_mismatch ** 2
    for b in range(B):
        # Surface samples: depth agreement, seen / occluded, colour.
        weight = 0.0
        n_agree = 0
        n_free = 0
        n_valid = 0
        n_seen = 0
        n_color = 0
        color_sum = 0.0
        x1 = y1 = np.inf
        x2 = y2 = -np.inf
        for i in range(N):
            px, py, pz = points[b, i, 0], points[b, i, 1], points[b, i, 2]
            u, v = _project(K, px, py, pz)
            out_u[b, i] = u
            out_v[b, i] = v
            col, row, inside = _nearest(u, v, H, W)
            o = _read_depth(depth, row, col) if inside else 0.0
            z = pz if valid[b, i] else 0.0
            n_valid += valid[b, i]
            # depth_agreement of the rendered depth z
            on = z > 0
            diff = o - z
            occluded_a = False
            if on and o > 0:
                if abs(diff) < depth_tau:
                    n_agree += 1
                    weight += 1 - (diff / depth_tau) ** 2
                elif diff >= depth_tau:
                    n_free += 1
                occluded_a = diff <= -depth_tau
            out_visible[b, i] = on and not occluded_a
            seen = valid[b, i] and o > 0
            if not seen:
                continue
            n_seen += 1
            if not (o <= z - depth_tau):       # seen and not occluded: the box of the hidden term
                x1, x2 = min(x1, u), max(x2, u)
                y1, y2 = min(y1, v), max(y2, v)
            if has_color[b] and abs(o - z) < depth_tau and inside:
                cr, cg, cb = colors[b, i, 0], colors[b, i, 1], colors[b, i, 2]
                if math.isfinite(cr) and math.isfinite(cg) and math.isfinite(cb):
                    ir, ig, ib = rgb[row, col, 0] / rgb_scale, rgb[row, col, 1] / rgb_scale, rgb[row, col, 2] / rgb_scale
                    if (ir + ig + ib) / 3 > dark and (cr + cg + cb) / 3 > dark:
                        si, sm = max(ir + ig + ib, 1e-6), max(cr + cg + cb, 1e-6)
                        d2 = (ir / si - cr / sm) ** 2 + (ig / si - cg / sm) ** 2
                        color_sum += max(1 - d2 * inv_cm2, 0.0)
                        n_color += 1
        denom = n_agree + n_free
        out_terms[b, 0] = weight / max(denom, 1) if denom >= min_samples else 0.0
        out_terms[b, 1] = n_seen / max(n_valid, 1)
        # hidden: occluded samples inside the box of the seen, unoccluded ones
        n_hidden = 0
        for i in range(N):
            if not valid[b, i]:
                continue
            u, v = out_u[b, i], out_v[b, i]
            if u >= x1 and u <= x2 and v >= y1 and v <= y2:
                col, row, inside = _nearest(u, v, H, W)
                o = _read_depth(depth, row, col) if inside else 0.0
                if o > 0 and o <= points[b, i, 2] - depth_tau:
                    n_hidden += 1
        out_terms[b, 2] = n_hidden / max(n_seen, 1)
        # Outline: confirmed samples across which the observed depth jumps.
        n_counted = 0
        n_support = 0
        for j in range(M):
            if not contour_valid[b, j]:
                continue
            cx, cy, cz = contour_points[b, j, 0], contour_points[b, j, 1], contour_points[b, j, 2]
            u, v = _project(K, cx, cy, cz)
            du, dv = contour_dirs[b, j, 0], contour_dirs[b, j, 1]
            o_in, in_ok = _depth_at(depth, u - inside_px * du, v - inside_px * dv)
            if not (in_ok and o_in > 0) or o_in < cz - contour_tau:
                continue                     # not measured, or occluded: says nothing
            jumps = False
            out_of_view = False
            for k in range(outside_px.shape[0]):
                o_out, out_ok = _depth_at(depth, u + outside_px[k] * du, v + outside_px[k] * dv)
                out_of_view |= not out_ok
                jumps |= out_ok and (o_out <= 0 or abs(o_out - o_in) > jump)
            if out_of_view and not jumps:
                continue                     # cut by the image border
            n_counted += 1
            n_support += jumps and abs(o_in - cz) < contour_tau
        out_terms[b, 3] = n_support / max(n_counted, 1) if n_counted >= min_contour else outline_prior
        out_terms[b, 4] = n_counted
        out_terms[b, 5] = color_sum / max(n_color, 1) if n_color >= min_color else np.nan
        out_terms[b, 6] = n_color
