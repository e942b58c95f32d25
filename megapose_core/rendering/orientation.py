"""Consistent outward face orientation of closed meshes, so the renderer may cull back faces.

The official renderer is two-sided (``set_two_sided(True)``) and its images do not depend on the
winding of the faces. For a closed mesh (every edge shared by exactly two faces) whose faces are
wound consistently outward, seen from a camera outside it, the first surface hit along every ray is a
front face, so culling back faces gives the same image at about half the rasterisation cost. Scanned
meshes are often closed but not consistently wound (LM-O obj_000005 has 7 flipped faces), so we
re-orient the faces here; the renderer culls only when this succeeded and the whole mesh is in front
of the near plane (otherwise the inside may show).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components


def orient_closed_mesh(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """[F, 3] faces re-wound so that every connected part is consistent and encloses positive volume.

    Args:
        vertices: [N, 3] positions; faces: [F, 3] vertex indices.

    Returns:
        [F, 3] int64 faces (counter-clockwise seen from outside), or None when the mesh is not closed
        (an edge not shared by exactly two faces) or not orientable.
    """
    faces = np.asarray(faces, dtype=np.int64)
    n_faces = len(faces)
    if n_faces == 0:
        return None
    # Half-edges a -> b of every face, keyed by the undirected edge (min, max).
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    face_of = np.repeat(np.arange(n_faces), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    keys = lo * (int(faces.max()) + 1) + hi
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    if len(sorted_keys) % 2 or not (np.all(sorted_keys[0::2] == sorted_keys[1::2])
                                    and np.all(sorted_keys[1:-1:2] != sorted_keys[2::2])):
        return None  # some edge is not shared by exactly two faces: not closed
    first, second = order[0::2], order[1::2]
    f1, f2 = face_of[first], face_of[second]
    if np.any(f1 == f2):
        return None  # degenerate face using one edge twice
    # Two faces sharing an edge agree when they run along it in opposite directions.
    same_direction = (a[first] < b[first]) == (a[second] < b[second])

    # Face graph; edge weight 2 when the two faces must get opposite flips, 1 when equal ones. A
    # virtual node n_faces joins one face of every connected part, so one BFS visits all parts.
    n_parts, part_of = connected_components(
        coo_matrix((np.ones(len(f1)), (f1, f2)), shape=(n_faces, n_faces)), directed=False)
    part_roots = np.unique(part_of, return_index=True)[1]
    rows = np.concatenate([f1, f2, part_roots, np.full(n_parts, n_faces)])
    cols = np.concatenate([f2, f1, np.full(n_parts, n_faces), part_roots])
    weights = np.concatenate([same_direction + 1, same_direction + 1, np.ones(2 * n_parts, np.int64)])
    graph = coo_matrix((weights, (rows, cols)), shape=(n_faces + 1, n_faces + 1)).tocsr()
    graph.sum_duplicates()
    if graph.nnz != len(rows):
        return None  # two faces sharing two edges (duplicated faces): give up
    visit, parent = breadth_first_order(graph, n_faces, directed=False, return_predecessors=True)
    children = visit[1:]
    must_differ = (np.asarray(graph[parent[children], children]).reshape(-1) == 2).tolist()
    flip_list = [False] * (n_faces + 1)
    parent_list = parent.tolist()
    for child, differ in zip(children.tolist(), must_differ):  # BFS order: parents come first
        flip_list[child] = flip_list[parent_list[child]] ^ differ
    flip = np.asarray(flip_list[:n_faces])
    if np.any((same_direction ^ (flip[f1] != flip[f2]))):
        return None  # not orientable (e.g. a Moebius strip)
    oriented = np.where(flip[:, None], faces[:, [0, 2, 1]], faces)

    # Outward: each part's signed volume (sum of det(v0, v1, v2) / 6) must be positive.
    v = np.asarray(vertices, dtype=np.float64)[oriented]
    signed = np.einsum("fi,fi->f", v[:, 0], np.cross(v[:, 1], v[:, 2]))
    part_volume = np.bincount(part_of, weights=signed, minlength=n_parts)
    inward = part_volume[part_of] < 0
    return np.where(inward[:, None], oriented[:, [0, 2, 1]], oriented)
