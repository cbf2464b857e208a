"""Edge and component counts of a triangle mesh: the one ``topology()`` (mesh metrics, the
measure stage's closed-object checks).

Faces are (F, 3) vertex indices; an edge is an unordered vertex pair, a *directed* edge the
pair in the order a face traverses it (a -> b for the face's sides a b, b c, c a).
"""

from __future__ import annotations

import numpy as np


def topology(faces: np.ndarray, n_vertices: int | None = None) -> dict:
    """Edge and component counts of a triangle mesh.

    Returns
        * ``boundary_edges``: edges of one face;
        * ``non_manifold_edges``: edges of three or more faces;
        * ``inconsistent_edges``: edges of exactly two faces that traverse them the same way
          (a winding flip);
        * ``repeated_directed_edges``: directed edges used by more than one face (winding
          flips, and faces of a non-manifold edge that go the same way): zero for a closed,
          consistently oriented mesh together with the two counts above;
        * ``components``: face-connected components (faces sharing an edge);
        * ``watertight``: no boundary, no non-manifold edge, and consistently wound.

    ``n_vertices``: at least the largest index + 1 (default: exactly that).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(F) == 0:
        return {
            "boundary_edges": 0,
            "non_manifold_edges": 0,
            "inconsistent_edges": 0,
            "repeated_directed_edges": 0,
            "components": 0,
            "watertight": False,
        }
    nv = int(F.max()) + 1 if n_vertices is None else int(n_vertices)
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    lo, hi = directed.min(1), directed.max(1)
    key = lo * nv + hi
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    forward = (directed[:, 0] < directed[:, 1]).astype(np.int64)
    fwd_count = np.bincount(inv, forward, len(counts))
    two = counts == 2
    inconsistent = int(np.sum(two & (fwd_count != 1)))
    _, directed_counts = np.unique(directed[:, 0] * nv + directed[:, 1], return_counts=True)
    face_of = np.tile(np.arange(len(F)), 3)
    # faces sharing an edge are connected: link each face to the first face of its edges
    order = np.argsort(inv, kind="stable")
    first = np.zeros(len(counts), np.int64)
    first[inv[order[::-1]]] = face_of[order[::-1]]
    a = face_of
    b = first[inv]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(F), len(F)))
    n_comp, _ = connected_components(graph, directed=False)
    boundary = int(np.sum(counts == 1))
    non_manifold = int(np.sum(counts > 2))
    return {
        "boundary_edges": boundary,
        "non_manifold_edges": non_manifold,
        "inconsistent_edges": inconsistent,
        "repeated_directed_edges": int((directed_counts > 1).sum()),
        "components": int(n_comp),
        "watertight": bool(boundary == 0 and non_manifold == 0 and inconsistent == 0),
    }
