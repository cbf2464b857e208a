"""Closing one object's open surface into a solid (``measure``): small holes filled by fans,
the surface cut above its support plane and its base closed down to the plane (tapered,
vertical or flat), holes that run into the base closed by vertical curtains; a Poisson
re-mesh as the last resort for the volume (the method: :mod:`tasks.analysis.measure`).

Heights ``h`` are signed distances to the support plane ``n . x + d = 0`` (n towards the
object), model units; ``dist`` is the plane's inlier distance.
"""

from __future__ import annotations

import numpy as np

from tasks.analysis.dimensions import surface_samples
from tasks.analysis.meshops import (
    area_volume,
    boundary_loops,
    closure_topology,
    cut_above,
    face_normals_areas,
    plane_frame,
    signed_area,
)
from tasks.core.o3d import import_open3d

# The cut stays this many inlier distances below the lowest hole that does not reach the base
HOLE_CLEARANCE_DISTS = 0.01
# ... and at most at this share of the object's height
MAX_CUT_SHARE = 0.5
# base "taper": heights of the rings that continue the cut's loop down to the plane, as
# fractions of the cut height (the last ring lies on the plane) ...
TAPER_RINGS = (0.75, 0.5, 0.25, 0.0)
# ... their scale from the cross-sections at these heights (in cut heights) ...
TAPER_SLICES = (1.0, 1.5, 2.0, 2.5, 3.0)
# ... up to this share of the object's height (at least the cut itself, with a margin) ...
TAPER_MAX_HEIGHT_SHARE = 0.6
TAPER_MIN_SLICE = 1.01
# ... and a ring's area at most this times the cut's (1.5 times its width)
TAPER_MAX_AREA_RATIO = 2.25


def _cross_section_area(V, F, h, level, frame) -> float:
    """Area enclosed by the surface's cross-section at height ``level`` (0: none closed)."""
    Vc, Fc, hc = cut_above(V, F, h, level)
    if len(Fc) == 0:
        return 0.0
    total = 0.0
    for loop in boundary_loops(Fc, len(Vc)):
        if len(loop) >= 3 and np.all(np.abs(hc[loop] - level) < 1e-6 * (1 + abs(level))):
            total += signed_area(Vc[loop] @ frame[:2].T)
    return abs(total)


def _fan(loop: np.ndarray, centre_index: int) -> np.ndarray:
    """Faces closing ``loop`` (traversed a->b by the existing faces) with a centre vertex."""
    a, b = loop, np.roll(loop, -1)
    return np.stack([b, a, np.full(len(loop), centre_index)], 1)


def fill_holes(V, F, loops, max_perimeter):
    """Fan-fill ``loops`` of perimeter <= ``max_perimeter`` from their centroids."""
    extra_v, extra_f, left = [], [], []
    nxt = len(V)
    for lp in loops:
        P = V[lp]
        per = float(np.linalg.norm(P - np.roll(P, -1, 0), axis=1).sum())
        if len(lp) >= 3 and per <= max_perimeter:
            extra_v.append(P.mean(0)[None])
            extra_f.append(_fan(lp, nxt))
            nxt += 1
        else:
            left.append(per)
    if extra_v:
        V = np.concatenate([V, *extra_v])
        F = np.concatenate([F, *extra_f]).astype(np.int64)
    return V, F, len(extra_v), left


def _cut_height(h, loops, at_base, h0: float, dist: float, height: float):
    """The cut height ``h_c`` and the boundary loops that are holes (not the base).

    Above the base loops' highest vertex; at ``h0`` when that is lower, but below a hole
    that would otherwise merge with the cut, and at most ``MAX_CUT_SHARE`` of the height.
    """
    holes, h_base, h_hole = [], 0.0, np.inf
    for loop in loops:
        hl = h[loop]
        if at_base[loop].any():  # the base: where the surface was cut from the plane's band
            h_base = max(h_base, float(hl.max()))
        else:
            holes.append(loop)
            h_hole = min(h_hole, float(hl.min()))
    # above the base's highest vertex; below a hole that would otherwise merge with the cut
    h_c = max(h_base, min(h0, h_hole - HOLE_CLEARANCE_DISTS * dist))
    return min(h_c, MAX_CUT_SHARE * height), holes


def _loops_at_cut(Vc, Fc, hc, h_c: float, max_per: float):
    """Boundary loops of the cut surface: ``(base loops, curtain loops)``.

    A base loop lies on the cut; a curtain loop runs from the cut into a hole that reaches
    higher (two of its vertices on the cut, perimeter at most ``max_per``).
    """
    on_cut = np.abs(hc - h_c) < 1e-6 * (1.0 + abs(h_c))
    base_loops, curtains = [], []
    for lp in boundary_loops(Fc, len(Vc)):
        if on_cut[lp].all():
            base_loops.append(lp)
        elif on_cut[lp].sum() >= 2 and len(lp) >= 3:
            P = Vc[lp]
            if np.linalg.norm(P - np.roll(P, -1, 0), axis=1).sum() <= max_per:
                curtains.append(lp)  # the cut runs into a hole that reaches higher
    return base_loops, curtains


def _taper_scales(V, F, h, h_c: float, height: float, frame, base: str, base_loops, notes):
    """Ring heights (fractions of ``h_c``), their scales about the loop's centroid and the
    taper (the last ring's scale) of the base closure; ``notes`` gets why a taper fell back
    to vertical walls."""
    fracs = np.array([0.0]) if base != "taper" else np.array(TAPER_RINGS)
    scales = np.ones(len(fracs))
    taper = 1.0
    if base == "taper" and base_loops:
        hs = h_c * np.array(TAPER_SLICES)
        hs = hs[hs <= max(TAPER_MAX_HEIGHT_SHARE * height, TAPER_MIN_SLICE * h_c)]
        areas = np.array([_cross_section_area(V, F, h, x, frame) for x in hs])
        ok = areas > 0
        if ok[0] and ok.sum() >= 3:
            # cross-section area quadratic in height (exact for a sphere, a cone, a prism)
            coef = np.polyfit(hs[ok] / h_c, areas[ok] / areas[0], 2)
            scales = np.sqrt(np.clip(np.polyval(coef, fracs), 0.0, TAPER_MAX_AREA_RATIO))
        else:
            notes.append("taper: no clean cross-sections above the cut; closed vertically")
        taper = float(scales[-1])
    return fracs, scales, taper


def _close_down(Vc, lp, n, d: float, h_c: float, fracs, scales, nxt: int):
    """Rings from a base loop down to the plane, then a fan on the plane: ``(new vertex
    arrays, new face arrays, next vertex index)``."""
    P = Vc[lp]
    c = P.mean(0)
    c0 = c - (c @ n + d) * n  # centroid on the plane
    Pb = P - (P @ n + d)[:, None] * n  # straight down
    new_v, new_f = [], []
    upper = lp
    for frac, k in zip(fracs, scales):
        ring = c0 + k * (Pb - c0) + (frac * h_c) * n
        bi = nxt + np.arange(len(lp))
        a, b = upper, np.roll(upper, -1)
        ab, bb = bi, np.roll(bi, -1)
        new_v.append(ring)
        new_f.append(np.stack([b, a, ab], 1))
        new_f.append(np.stack([b, ab, bb], 1))
        nxt += len(lp)
        upper = bi
    new_v.append(c0[None])
    new_f.append(_fan(upper, nxt))
    return new_v, new_f, nxt + 1


def _curtain(Vc, lp, n, d: float, nxt: int):
    """A vertical curtain from every vertex of the loop down to the plane, then a cap:
    exact where the walls around the hole are vertical (a box's side).  As
    :func:`_close_down`."""
    P = Vc[lp]
    c0 = P.mean(0)
    c0 = c0 - (c0 @ n + d) * n
    bi = nxt + np.arange(len(lp))
    a, b = lp, np.roll(lp, -1)
    ab, bb = bi, np.roll(bi, -1)
    new_v = [P - (P @ n + d)[:, None] * n, c0[None]]
    new_f = [np.stack([b, a, ab], 1), np.stack([b, ab, bb], 1)]
    nxt += len(lp)
    new_f.append(_fan(bi, nxt))
    return new_v, new_f, nxt + 1


def close_object(
    V: np.ndarray,
    F: np.ndarray,
    n: np.ndarray | None,
    d: float,
    dist: float,
    p,
    base: str | None = None,
    at_base: np.ndarray | None = None,
) -> dict:
    """Close the small holes, cut the surface above its support plane, close the base.

    ``V`` (V, 3), ``F`` (F, 3): the object's open surface; ``n``, ``d``: its support plane
    (``n . x + d = 0``, n towards the object), or ``n`` None for a free-standing object (then
    only holes are closed); ``at_base`` (V,) bool: vertices that met the plane (edges to its
    inliers, or within 1.5 inlier distances), default: below ``base_cut`` inlier distances;
    ``p``: the measure values ``base``, ``base_cut``, ``max_hole_rel``.
    Returns ``{"vertices", "faces", "cut_height", "taper",
    "holes_filled", "holes_left", "notes"}``.
    """
    base = base or p["base"]
    notes: list[str] = []
    diag = float(np.linalg.norm(V.max(0) - V.min(0))) if len(V) else 0.0
    max_per = float(p["max_hole_rel"]) * diag
    loops = boundary_loops(F, len(V))
    if n is None:
        V, F, filled, left = fill_holes(V, F, loops, max_per)
        return {
            "vertices": V,
            "faces": F,
            "cut_height": 0.0,
            "taper": 1.0,
            "holes_filled": filled,
            "holes_left": left,
            "notes": notes,
        }
    frame = plane_frame(n)
    h = V @ n + d
    height = float(h.max())
    h0 = float(p["base_cut"]) * dist
    if at_base is None:
        at_base = h < h0
    h_c, holes = _cut_height(h, loops, at_base, h0, dist, height)
    # holes above the base first, so that the slices below cross a closed surface
    V, F, filled, left = fill_holes(V, F, holes, max_per)
    h = V @ n + d
    Vc, Fc, hc = cut_above(V, F, h, h_c)
    base_loops, curtains = _loops_at_cut(Vc, Fc, hc, h_c, max_per)
    fracs, scales, taper = _taper_scales(V, F, h, h_c, height, frame, base, base_loops, notes)
    newV, newF = [Vc], [Fc]
    nxt = len(Vc)
    for lp in base_loops:
        if base == "flat":
            newV.append(Vc[lp].mean(0)[None])
            newF.append(_fan(lp, nxt))
            nxt += 1
            continue
        vs, fs, nxt = _close_down(Vc, lp, n, d, h_c, fracs, scales, nxt)
        newV += vs
        newF += fs
    for lp in curtains:
        vs, fs, nxt = _curtain(Vc, lp, n, d, nxt)
        newV += vs
        newF += fs
    if curtains:
        notes.append(f"{len(curtains)} hole(s) running into the base closed by vertical curtains")
    V, F = np.concatenate(newV), np.concatenate(newF).astype(np.int64)
    if not base_loops and not curtains:
        notes.append("no base loop at the cut: the surface does not reach the plane")
    # what is left open (holes crossing the cut, large holes): small ones by a fan again
    V, F, more, left = fill_holes(V, F, boundary_loops(F, len(V)), max_per)
    return {
        "vertices": V,
        "faces": F,
        "cut_height": h_c,
        "taper": taper,
        "holes_filled": filled + more,
        "holes_left": left,
        "notes": notes,
    }


def poisson_fallback(closed: dict, meas: dict, depth: int) -> dict:
    """Volume of a watertight Poisson re-mesh (open3d) of an object whose closure stayed open.

    Points and normals are area-weighted samples of the partly closed mesh; the re-mesh is
    used only when it is closed and consistently oriented.  Sets ``meas["volume"]`` and
    ``meas["volume_method"]`` and returns ``{"area", "volume"}`` of the open mesh (its signed
    divergence volume) for the spread between the two.
    """
    o3d = import_open3d()
    V, F = closed["vertices"], closed["faces"]
    area, vol_open = area_volume(V, F)
    S, fi = surface_samples(V, F, 100_000, seed=1)
    N = face_normals_areas(V, F)[0][fi]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(S))
    pc.normals = o3d.utility.Vector3dVector(N)
    # scale 2: room around the samples, so that the surface over a hole closes inside the grid
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, scale=2.0)
    Vp = np.asarray(mesh.vertices, np.float64)
    Fp = np.asarray(mesh.triangles, np.int64)
    topo = closure_topology(Fp, len(Vp))
    _, vol = area_volume(Vp, Fp)
    if topo["boundary_edges"] or topo["nonmanifold_edges"] or topo["inconsistent_edges"]:
        meas["volume_problem"] += "; the Poisson re-mesh is not closed either"
        return {}
    if not vol > 0:
        return {}
    meas["volume"] = vol
    meas["volume_method"] = f"Poisson re-mesh (depth {depth}): {meas['volume_problem']}"
    meas["volume_problem"] = None
    return {"area": area, "volume": vol_open}
