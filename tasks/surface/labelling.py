"""Step 4 of the texture stage (:mod:`tasks.surface.texture`): each face's view by a Potts MRF
over the mesh's face adjacency, minimised by alpha-expansion (PyMaxflow min cuts)."""

from __future__ import annotations

import numpy as np

from pipeline.artifacts import Progress


def face_adjacency(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge: (E, 2) face indices and (E, 2) the edge's vertices.

    An edge shared by more than two faces (non-manifold) links consecutive ones.
    """
    F = np.asarray(F, np.int64)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    fid = np.tile(np.arange(len(F)), 3)
    e.sort(axis=1)
    nv = int(F.max()) + 1 if len(F) else 1
    key = e[:, 0] * nv + e[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    fa, fb = fid[order[same]], fid[order[same + 1]]
    keep = fa != fb
    pairs = np.stack([fa[keep], fb[keep]], 1)
    return pairs, e[order[same[keep]]]


def data_costs(quality: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """(L, F) E_data = -q / q_ref (q_ref: median best q over faces); +inf where not allowed."""
    q = np.where(allowed, quality.astype(np.float64), 0.0)
    best = q.max(axis=0)
    seen = allowed.any(axis=0)
    ref = float(np.median(best[seen])) if seen.any() else 1.0
    if not ref > 0:
        ref = float(best[seen].max()) if seen.any() and best[seen].max() > 0 else 1.0
    return np.where(allowed, -q / ref, np.inf)


def potts_energy(D: np.ndarray, labels: np.ndarray, pairs: np.ndarray, weight: float) -> float:
    """E = sum_f D[l_f, f] + weight * #{adjacent pairs with different labels} (seen faces)."""
    seen = labels >= 0
    f = np.flatnonzero(seen)
    e = pairs[seen[pairs[:, 0]] & seen[pairs[:, 1]]]
    cut = np.count_nonzero(labels[e[:, 0]] != labels[e[:, 1]])
    return float(D[labels[f], f].sum()) + float(weight) * cut


def seam_edge_count(labels: np.ndarray, pairs: np.ndarray) -> int:
    """Adjacent pairs of seen faces with different labels."""
    seen = labels >= 0
    e = pairs[seen[pairs[:, 0]] & seen[pairs[:, 1]]]
    return int(np.count_nonzero(labels[e[:, 0]] != labels[e[:, 1]]))


def alpha_expansion(
    D: np.ndarray,
    pairs: np.ndarray,
    weight: float,
    labels: np.ndarray | None = None,
    max_cycles: int = 5,
    progress: Progress = None,
) -> tuple[np.ndarray, dict]:
    """Minimise the Potts energy of :func:`potts_energy` over labels (alpha-expansion).

    ``D`` (L, F): data costs, +inf for labels a face may not take (a face with no finite cost
    gets -1).  ``pairs`` (E, 2): adjacent faces.  ``labels``: a start (default: argmin of D).
    Each expansion move is solved exactly by one min cut: with x_f = 1 meaning "switch to
    alpha", the Potts term of a pair (i, j) with both free is
    ``E(x_i, x_j) = A + (w - A) x_i - w x_j + (2w - A) (1 - x_i) x_j`` with
    ``A = w [l_i != l_j]``, i.e. unary terms plus an edge i -> j of capacity ``2w - A >= 0``;
    a pair with one face fixed (alpha not allowed, or already alpha) adds unary terms only.
    Returns ``(labels (F,), {"energy", "energy_start", "cycles", "moves"})``.
    """
    import maxflow

    L, nF = D.shape
    finite = np.isfinite(D)
    seen = finite.any(axis=0)
    if labels is None:
        lab = np.where(seen, np.argmin(np.where(finite, D, np.inf), axis=0), -1)
    else:
        lab = np.where(seen, np.asarray(labels, np.int64), -1)
    lab = lab.astype(np.int64)
    e = pairs[seen[pairs[:, 0]] & seen[pairs[:, 1]]].astype(np.int64)
    ei, ej = e[:, 0], e[:, 1]
    w = float(weight)
    energy = potts_energy(D, lab, pairs, w)
    info = {"energy_start": energy, "energy": energy, "cycles": 0, "moves": 0}
    if w <= 0 or L < 2 or len(e) == 0:
        return lab, info
    for cycle in range(int(max_cycles)):
        changed = False
        for a in range(L):
            var = finite[a] & seen & (lab != a)
            nodes = np.flatnonzero(var)
            n = len(nodes)
            if n == 0:
                continue
            nid = np.full(nF, -1, np.int64)
            nid[nodes] = np.arange(n)
            c0 = D[lab[nodes], nodes].astype(np.float64)  # keep the current label
            c1 = D[a, nodes].astype(np.float64)  # switch to alpha
            vi, vj = var[ei], var[ej]
            li, lj = lab[ei], lab[ej]
            diff = (li != lj).astype(np.float64)
            m = vi & ~vj  # j fixed at l_j
            c0 += w * np.bincount(nid[ei[m]], diff[m], n)
            c1 += w * np.bincount(nid[ei[m]], (lj[m] != a).astype(np.float64), n)
            m = vj & ~vi  # i fixed at l_i
            c0 += w * np.bincount(nid[ej[m]], diff[m], n)
            c1 += w * np.bincount(nid[ej[m]], (li[m] != a).astype(np.float64), n)
            m = vi & vj
            A = w * diff[m]
            c1 += np.bincount(nid[ei[m]], w - A, n)
            c1 -= w * np.bincount(nid[ej[m]], minlength=n)
            g = maxflow.Graph[float](n, int(m.sum()))
            g.add_nodes(n)
            if m.any():
                g.add_edges(nid[ei[m]], nid[ej[m]], 2.0 * w - A, np.zeros(int(m.sum())))
            low = np.minimum(c0, c1)
            ids = np.arange(n)
            # a node in the sink segment (x = 1) pays its source capacity
            g.add_grid_tedges(ids, c1 - low, c0 - low)
            g.maxflow()
            x = g.get_grid_segments(ids)
            if not x.any():
                continue
            new = lab.copy()
            new[nodes[x]] = a
            e_new = potts_energy(D, new, pairs, w)
            if e_new < energy - 1e-9 * max(abs(energy), 1.0):
                lab, energy, changed = new, e_new, True
                info["moves"] += 1
        info["cycles"] = cycle + 1
        if progress:
            progress(f"alpha-expansion cycle {cycle + 1}: energy {energy:.6g}")
        if not changed:
            break
    info["energy"] = energy
    return lab, info
