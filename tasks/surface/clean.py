"""Finishing a surface (every mesh option): cropping to the region of interest, pymeshlab
cleaning, coherent outward winding, vertex normals.

Cleaning runs pymeshlab filters on in-memory arrays, never files (duplicate vertices and
faces, zero-area faces, non-manifold edges and vertices, small components, small holes,
optional quadric decimation); then (numpy) faces are wound coherently per component
(:func:`orient_coherently`) and each component is turned to face its reference normals.
pymeshlab without ``libOpenGL.so.0`` silently loses nine plugins: :func:`check_pymeshlab`
fails clearly instead.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.artifacts import InputError, Progress
from tasks.core.artifacts import TriangleMesh
from tasks.core.roi import points_in_box
from tasks.surface.meshops import MESH_GREY, compact, face_normals, surface_area, vertex_normals

# The pymeshlab filters this stage applies; each must be loaded.
PYMESHLAB_FILTERS = (
    "meshing_remove_duplicate_vertices",
    "meshing_remove_duplicate_faces",
    "meshing_remove_null_faces",
    "meshing_remove_unreferenced_vertices",
    "meshing_repair_non_manifold_edges",
    "meshing_repair_non_manifold_vertices",
    "meshing_remove_connected_component_by_diameter",
    "meshing_close_holes",
    "meshing_decimation_quadric_edge_collapse",
)


def check_pymeshlab():
    """Import pymeshlab and check that it loaded its plugins; returns the module.

    Without ``libOpenGL.so.0`` (Debian ``libopengl0``) pymeshlab loads 9 of its 58 plugins
    less and only prints a warning; this raises :class:`InputError` naming the fix instead.
    """
    import ctypes

    try:
        ctypes.CDLL("libOpenGL.so.0")
    except OSError:
        gl_ok = False
    else:
        gl_ok = True
    try:
        import pymeshlab
    except ImportError as exc:  # pragma: no cover - dependency missing
        raise InputError(f"mesh: pymeshlab cannot be imported ({exc})") from exc
    missing = [f for f in PYMESHLAB_FILTERS if f not in set(pymeshlab.filter_list())]
    if missing or not gl_ok:
        why = "libOpenGL.so.0 is missing" if not gl_ok else "some plugins did not load"
        raise InputError(
            f"mesh: pymeshlab is unusable here: {why} ({pymeshlab.plugin_number()} plugins "
            f"loaded; missing filters: {missing or 'none'}). Install the system package "
            "libopengl0 (Debian/Ubuntu: apt-get install libopengl0) and run again"
        )
    return pymeshlab


def clean_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None,
    params,
    progress: Progress = None,
    auto_edge: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, list[str]]:
    """pymeshlab cleaning of an in-memory mesh (see the module docstring).

    ``vertices`` (V, 3) float64, ``faces`` (F, 3) int, ``colors`` (V, 3) uint8 or None;
    ``auto_edge``: the edge length ``target_faces: auto`` aims at (:func:`target_face_count`).
    Returns ``(vertices, faces int32, colors or None, notes)``.
    """
    ml = check_pymeshlab()
    V = np.ascontiguousarray(vertices, np.float64).reshape(-1, 3)
    F = np.ascontiguousarray(faces, np.int32).reshape(-1, 3)
    kwargs = {}
    if colors is not None and len(colors) == len(V):
        rgba = np.ones((len(V), 4))
        rgba[:, :3] = np.asarray(colors, np.float64) / 255.0
        kwargs["v_color_matrix"] = rgba
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(vertex_matrix=V, face_matrix=F, **kwargs))
    notes = []

    def step(label, filt, **kw):
        before = ms.current_mesh().face_number()
        getattr(ms, filt)(**kw)
        after = ms.current_mesh().face_number()
        if after != before:
            notes.append(f"{label}: {before} -> {after} faces")
        if progress:
            progress(f"cleaning: {label}")

    if params["remove_duplicates"]:
        step("duplicate vertices", "meshing_remove_duplicate_vertices")
        step("duplicate faces", "meshing_remove_duplicate_faces")
        step("zero-area faces", "meshing_remove_null_faces")
    if params["repair_non_manifold"]:
        step("non-manifold edges", "meshing_repair_non_manifold_edges", method="Remove Faces")
        step("non-manifold vertices", "meshing_repair_non_manifold_vertices")
    share = float(params["min_component_share"] or 0.0)
    if share > 0 and ms.current_mesh().face_number() > 0:
        step(
            f"components < {100 * share:g} % of the diagonal",
            "meshing_remove_connected_component_by_diameter",
            mincomponentdiag=ml.PercentageValue(100.0 * share),
        )
    holes = int(params["close_holes_max_edges"] or 0)
    if holes > 0 and ms.current_mesh().face_number() > 0:
        try:
            step(
                f"holes <= {holes} edges closed",
                "meshing_close_holes",
                maxholesize=holes,
                newfaceselected=False,  # a selection would stop the decimation
            )
        except ml.PyMeshLabException as exc:  # refuses non-manifold input
            notes.append(f"holes not closed: {exc}")
    m = ms.current_mesh()
    area = None
    if params["target_faces"] == "auto" and auto_edge and m.face_number():
        area = surface_area(np.asarray(m.vertex_matrix()), np.asarray(m.face_matrix()))
    target = target_face_count(params["target_faces"], m.face_number(), notes, area, auto_edge)
    if target > 0 and ms.current_mesh().face_number() > target:
        step(
            f"decimated to {target} faces",
            "meshing_decimation_quadric_edge_collapse",
            targetfacenum=target,
            preservenormal=True,
            planarquadric=True,
            autoclean=True,
        )
    if params["repair_non_manifold"] and (holes > 0 or target > 0):
        step("non-manifold edges", "meshing_repair_non_manifold_edges", method="Remove Faces")
        step("non-manifold vertices", "meshing_repair_non_manifold_vertices")
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    V2 = np.asarray(m.vertex_matrix(), np.float64)
    F2 = np.asarray(m.face_matrix(), np.int32).reshape(-1, 3)
    C2 = None
    if "v_color_matrix" in kwargs and m.has_vertex_color():
        C2 = np.clip(np.rint(np.asarray(m.vertex_color_matrix())[:, :3] * 255), 0, 255)
        C2 = C2.astype(np.uint8)
    return V2, F2, C2, notes


AUTO_FACE_SHARE = 0.25  # target_faces: auto without an edge length keeps this share
# target_faces: auto with the cloud's surface noise sigma: edges of this many sigmas.
# Measured: the hand-tuned meshes have edges of 8-10 sigmas of their clouds' noise (the
# built-in scene 150k faces, the temple 25k: 23k by this rule on its auto-roi cloud), where
# the atlas carries the detail and the texture of every view lands alike; the temple at
# 284k faces (a quarter of depth 9's) gave 17.9 dB held out against 21.6 dB at 25k.
AUTO_EDGE_NOISE = 9.0


def target_face_count(
    value, faces: int, notes: list | None = None, area: float | None = None, edge=None
) -> int:
    """``mesh.target_faces`` as a face count (0: no decimation).

    ``auto``: with the mesh's ``area`` and an ``edge`` length (Poisson:
    :data:`AUTO_EDGE_NOISE` times the cloud's surface noise), the faces of equilateral
    triangles of that edge covering the area, at most ``faces``; without them
    :data:`AUTO_FACE_SHARE` of ``faces``.
    """
    if value == "auto":
        if area and edge:
            target = min(faces, int(round(area / (0.25 * np.sqrt(3.0) * edge * edge))))
            why = f"triangles of edge {edge:.3g} over an area of {area:.4g}"
        else:
            target = int(AUTO_FACE_SHARE * faces)
            why = f"{AUTO_FACE_SHARE:g} of {faces}"
        if notes is not None:
            notes.append(f"mesh.target_faces=auto: {target} ({why})")
        return target
    try:
        return int(value or 0)
    except (TypeError, ValueError):
        raise InputError(f"mesh.target_faces={value!r}: a face count, 0 (off) or auto") from None


def orient_coherently(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Wind every face like its neighbours; returns ``(faces (F, 3) int64, component (F,))``.

    Faces are linked across manifold edges (edges of exactly two faces); two linked faces
    are consistent when they traverse their edge in opposite directions.  A breadth-first
    tree from one face per component fixes each face's flip relative to its tree parent; the
    flips to the root are accumulated by pointer jumping (numpy).  Components are those of
    this face graph (a non-manifold edge or vertex separates them).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    F = np.asarray(faces, np.int64).reshape(-1, 3).copy()
    nf = len(F)
    if nf == 0:
        return F, np.zeros(0, np.int64)
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = directed.min(1) * int(n_vertices) + directed.max(1)
    order = np.argsort(key, kind="stable")
    _, start, counts = np.unique(key[order], return_index=True, return_counts=True)
    first = start[counts == 2]
    ea, eb = order[first], order[first + 1]
    fa, fb = ea % nf, eb % nf
    rel = (directed[ea, 0] == directed[eb, 0]).astype(np.int64)  # 1: same way, inconsistent
    ok = fa != fb
    fa, fb, rel = fa[ok], fb[ok], rel[ok]
    pair = np.minimum(fa, fb) * nf + np.maximum(fa, fb)
    _, uniq = np.unique(pair, return_index=True)  # two faces sharing two edges: once
    fa, fb, rel = fa[uniq], fb[uniq], rel[uniq]
    graph = coo_matrix((np.ones(len(fa)), (fa, fb)), shape=(nf, nf))
    _, comp = connected_components(graph, directed=False)
    roots = np.unique(comp, return_index=True)[1]
    # a virtual root (index nf) joined to one face per component, so one BFS covers all
    a = np.concatenate([fa, np.full(len(roots), nf)])
    b = np.concatenate([fb, roots])
    r = np.concatenate([rel, np.zeros(len(roots), np.int64)]) + 1  # stored as 1 / 2
    G = coo_matrix((r, (a, b)), shape=(nf + 1, nf + 1)).tocsr()
    G = (G + G.T).tocsr()
    _, pred = breadth_first_order(G, nf, directed=False, return_predecessors=True)
    pred = np.where(pred < 0, np.arange(nf + 1), pred)
    pred[nf] = nf
    idx = np.arange(nf + 1)
    parity = (np.asarray(G[idx, pred]).ravel() == 2).astype(np.int8)
    parity[pred == idx] = 0
    ptr = pred.copy()
    for _ in range(64):
        if np.all(ptr[ptr] == ptr):
            parity ^= np.where(ptr == idx, 0, parity[ptr]).astype(np.int8)
            break
        parity = parity ^ parity[ptr]
        ptr = ptr[ptr]
    flip = parity[:nf].astype(bool)
    F[flip] = F[flip][:, [0, 2, 1]]
    return F, comp.astype(np.int64)


def inconsistent_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(F,) bool: faces on an edge that its two faces traverse the same way."""
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    nf = len(F)
    if nf == 0:
        return np.zeros(0, bool)
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = directed[:, 0] * int(n_vertices) + directed[:, 1]  # directed edges
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    bad = np.zeros(nf, bool)
    bad[np.flatnonzero(counts[inv.reshape(-1)] > 1) % nf] = True
    return bad


def orient_outwards(
    vertices: np.ndarray, faces: np.ndarray, reference_normals: np.ndarray | None = None
) -> tuple[np.ndarray, int]:
    """Wind faces coherently, then flip each component to face its reference normals.

    A component (:func:`orient_coherently`) whose area-weighted face normals point against
    the summed reference vertex normals of its faces (without them: that encloses negative
    volume) is flipped.  Returns ``(faces int32, flipped components)``.
    """
    F, comp = orient_coherently(faces, len(vertices))
    if len(F) == 0:
        return F.astype(np.int32), 0
    fn = face_normals(vertices, F)
    if reference_normals is not None and len(reference_normals) == len(vertices):
        R = np.asarray(reference_normals, np.float64)
        agree = np.einsum("ij,ij->i", fn, R[F].sum(1))
    else:  # signed volume contribution per face
        V = np.asarray(vertices, np.float64)
        agree = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]]))
    total = np.bincount(comp, agree, comp.max() + 1)
    bad = total < 0
    flip = bad[comp]
    F[flip] = F[flip][:, [0, 2, 1]]
    return F.astype(np.int32), int(bad.sum())


def roi_keep(V: np.ndarray, roi, params) -> np.ndarray:
    """(V,) bool: vertices inside the region of interest ``roi`` (None or ``(roi_from_model,
    lo, hi)``, :func:`tasks.core.roi.roi_of`) grown by ``roi_margin`` of its size, when
    ``crop_roi``; all True otherwise."""
    if roi is None or not params["crop_roi"]:
        return np.ones(len(V), bool)
    margin = float(params["roi_margin"])
    A, lo, hi = roi
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    pad = float(margin) * (hi - lo)
    return points_in_box(V, A, lo - pad, hi + pad)


def finish_mesh(
    V: np.ndarray,
    F: np.ndarray,
    C: np.ndarray | None,
    params,
    notes: list,
    method: str,
    units: str,
    reference_normals_fn: Callable | None,
    progress: Progress = None,
    auto_edge: float | None = None,
) -> TriangleMesh:
    """Clean, orient, compute normals; the TriangleMesh (raises InputError when empty).

    ``params``: the cleaning values (:data:`tasks.surface.mesh.CLEAN_KEYS`);
    ``reference_normals_fn(V)``: (V, 3) normals each component should face (None: outward
    by signed volume)."""
    if len(F) == 0:
        raise InputError(
            f"mesh={method}: no faces left before cleaning ({'; '.join(notes) or 'no notes'}); "
            "loosen the trimming / filter parameters or check the input"
        )
    V, F, C, clean_notes = clean_mesh(V, F, C, params, progress, auto_edge)
    notes += clean_notes
    if len(F) == 0:
        raise InputError(
            f"mesh={method}: cleaning removed every face ({'; '.join(notes)}); lower "
            "mesh.min_component_share or check the input"
        )
    ref = reference_normals_fn(V) if reference_normals_fn is not None else None
    F, flipped = orient_outwards(V, F, ref)
    if flipped:
        notes.append(f"{flipped} component(s) re-oriented outwards")
    bad = inconsistent_faces(F, len(V))
    if bad.any():  # a non-orientable fold (odd cycle of flips): cut it out
        F = F[~bad]
        V, F, C = compact(V, F, C)
        notes.append(f"{int(bad.sum())} faces of non-orientable folds removed")
    if C is None or len(C) != len(V):
        C = np.full((len(V), 3), MESH_GREY, np.uint8)
    return TriangleMesh(
        vertices=np.asarray(V, np.float64),
        faces=np.asarray(F, np.int32),
        vertex_normals=vertex_normals(V, F),
        vertex_colors=np.asarray(C, np.uint8),
        units=units,
        method=method,
        notes=notes,
    )


def reference_from_cloud(points: np.ndarray, normals: np.ndarray):
    """``ref(V)``: the normal of each vertex's nearest point (for :func:`finish_mesh`)."""

    def ref(V):
        from scipy.spatial import cKDTree

        _, idx = cKDTree(points).query(np.asarray(V, np.float64), k=1, workers=1)
        return normals[idx]

    return ref
