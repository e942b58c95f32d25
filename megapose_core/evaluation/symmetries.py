"""Symmetry transformations of an object model from its ``models_info.json`` entry (BOP definition).

``symmetries_discrete``: a list of 4x4 row-major matrices (mm). ``symmetries_continuous``: a list of
``{"axis": [3], "offset": [3] mm}``; each is discretised into ``ceil(pi / max_sym_disc_step)`` rotations
by ``2 pi / count`` about the axis through ``offset`` (so the vertex farthest from the axis moves at most
``max_sym_disc_step`` x diameter between neighbours). The set returned is every discrete symmetry (the
identity first) composed with every discretised continuous one (``R_c R_d``, ``R_c t_d + t_c``), in the
toolkit's order (discrete outer, continuous inner).
"""
from __future__ import annotations

import math

import numpy as np


def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """[3, 3] rotation by ``angle`` (rad) about ``axis`` (normalised here), right-handed (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(a)
    if not norm > 0:
        raise ValueError(f"symmetry axis must be non-zero, got {axis}")
    a = a / norm
    c, s = math.cos(angle), math.sin(angle)
    skew = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return c * np.eye(3) + s * skew + (1.0 - c) * np.outer(a, a)


def symmetry_transformations(model_info: dict, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """All symmetry transformations of one object.

    Returns:
        R: [S, 3, 3] float64 and t: [S, 3] float64 (mm); ``S >= 1`` (index 0 = identity when the object
        has no continuous symmetry, as in the toolkit).
    """
    disc_R, disc_t = [np.eye(3)], [np.zeros(3)]
    for sym in model_info.get("symmetries_discrete", []) or []:
        m = np.asarray(sym, dtype=np.float64).reshape(4, 4)
        disc_R.append(m[:3, :3])
        disc_t.append(m[:3, 3])
    cont_R, cont_t = [], []
    for sym in model_info.get("symmetries_continuous", []) or []:
        offset = np.asarray(sym["offset"], dtype=np.float64).reshape(3)
        count = int(math.ceil(math.pi / max_sym_disc_step))
        step = 2.0 * math.pi / count
        for i in range(count):
            Rc = axis_angle_matrix(sym["axis"], i * step)
            cont_R.append(Rc)
            cont_t.append(offset - Rc @ offset)
    if not cont_R:
        return np.stack(disc_R), np.stack(disc_t)
    out_R, out_t = [], []
    for Rd, td in zip(disc_R, disc_t):
        for Rc, tc in zip(cont_R, cont_t):
            out_R.append(Rc @ Rd)
            out_t.append(Rc @ td + tc)
    return np.stack(out_R), np.stack(out_t)


def is_symmetric(model_info: dict) -> bool:
    """True when the object has any discrete or continuous symmetry in ``models_info.json``.

    Used for ADD(-S): ADD-S for symmetric objects, ADD otherwise (the toolkit's ``symmetric_obj_ids``
    lists are the objects with annotated symmetries).
    """
    return bool(model_info.get("symmetries_discrete")) or bool(model_info.get("symmetries_continuous"))
