"""Measuring one closed object (``measure``): area, volume (when the mesh is a valid solid),
centroid, and robust dimensions in the object's own frame (the method:
:mod:`tasks.analysis.measure`)."""

from __future__ import annotations

import math

import numpy as np

from tasks.analysis.meshops import (
    area_volume,
    closure_topology,
    face_normals_areas,
    min_area_rect,
    plane_frame,
    volume_centroid,
)

DIMENSIONS = ("length", "width", "height")  # an object's dimensions, in this order


def surface_samples(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniformly distributed over the mesh's area (seeded)."""
    _, fa = face_normals_areas(V, F)
    rng = np.random.default_rng(seed)
    f = rng.choice(len(F), size=n, p=fa / fa.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    T = V[F[f]]
    return w0[:, None] * T[:, 0] + w1[:, None] * T[:, 1] + w2[:, None] * T[:, 2], f


def robust_extent(
    s: np.ndarray, sn: np.ndarray, trim: float, face_share: float, face_cos: float
) -> tuple[float, float]:
    """``(low, high)`` of positions ``s`` (samples, (n,)) along an axis, face-aware.

    ``sn``: the samples' normal component along the axis.  At each end, when at least
    ``face_share`` of the samples face that way within the angle of ``face_cos`` and lie within
    10 % of the extent from the end (a flat face across the axis: a box's side, a cylinder's
    top), the median position of those samples is the end; otherwise (a curved end: a sphere,
    a cylinder's side) the end is extrapolated from the positions ``x1``, ``x2`` beyond which
    ``trim`` and ``4 trim`` of the area lie:
    near a smooth convex end the area beyond a position grows linearly with the depth (a
    sphere: exactly), so ``end = x1 + (x1 - x2) / 3``, while the outermost ``trim`` of the
    area (a spike, a small bulge) does not count.
    """
    ends = []
    for sign, q in ((-1.0, trim), (1.0, 1.0 - trim)):
        face = sign * sn >= face_cos
        q2 = 4.0 * trim if sign < 0 else 1.0 - 4.0 * trim
        x1, x2 = np.quantile(s, [q, q2])
        x = float(x1 + (x1 - x2) / 3.0)
        if face.mean() >= face_share:
            # only the outermost face counts: samples of that side near the end (within 10 %
            # of the extent), not a lower step of the same orientation
            band = 0.10 * float(np.ptp(s))
            outer = face & (sign * (s - x) > -band)
            if outer.mean() >= face_share:
                x = float(np.median(s[outer]))
        ends.append(x)
    return ends[0], ends[1]


def measure_closed(
    V: np.ndarray,
    F: np.ndarray,
    n: np.ndarray | None,
    d: float,
    x_hint=None,
    trim: float = 0.005,
    face_share: float = 0.02,
    face_angle_deg: float = 10.0,
    n_samples: int = 200_000,
):
    """Area, volume (or the problem), centroid and dimensions of one closed object mesh.

    Dimensions are robust extents (:func:`robust_extent` of area-weighted surface samples):
    a flat end (a box's face) is placed at the median of the samples facing that way, a
    curved end extrapolated from its outer area, so a spike, a Poisson lip at a sharp edge or
    a small bulge of the dense cloud do not set the size.  ``max_extents`` are the plain
    extents of the closed mesh's vertices.
    """
    topo = closure_topology(F, len(V))
    area, vol = area_volume(V, F)
    problem = None
    if topo["boundary_edges"]:
        problem = f"open mesh: {topo['boundary_edges']} boundary edges left after closing"
    elif topo["nonmanifold_edges"]:
        problem = f"non-manifold mesh: {topo['nonmanifold_edges']} edges in more than 2 faces"
    elif topo["inconsistent_edges"]:
        problem = f"inconsistently oriented: {topo['inconsistent_edges']} edges used twice alike"
    elif not vol > 0:
        problem = f"non-positive enclosed volume {vol:.3g}: faces oriented inward"
    if problem is None:
        centroid = volume_centroid(V, F)
    else:
        _, fa = face_normals_areas(V, F)
        centroid = ((V[F].mean(1)) * fa[:, None]).sum(0) / max(fa.sum(), 1e-300)
    if n is None:
        frame = np.eye(3)
        h = V[:, 2]
        max_height = float(np.ptp(h))
        bottom = float(h.min())
    else:
        frame = plane_frame(n, x_hint)
        h = V @ n + d
        max_height = float(h.max())
        bottom = 0.0
    xy = V @ frame[:2].T
    _, _, ax2 = min_area_rect(xy)
    axis_long = ax2[0] * frame[0] + ax2[1] * frame[1]
    axis_short = np.cross(frame[2], axis_long)
    # robust extents: area-weighted surface samples, trim share cut at each end
    S, fi = surface_samples(V, F, n_samples)
    Ns = face_normals_areas(V, F)[0][fi]
    fs, fc = face_share, math.cos(math.radians(face_angle_deg))
    el = robust_extent(S @ axis_long, Ns @ axis_long, trim, fs, fc)
    ew = robust_extent(S @ axis_short, Ns @ axis_short, trim, fs, fc)
    length, width = float(el[1] - el[0]), float(ew[1] - ew[0])
    up = frame[2]
    hz = robust_extent(S @ up, Ns @ up, trim, fs, fc)
    height = hz[1] - (hz[0] if n is None else -d)
    if width > length:
        length, width = width, length
        axis_long, axis_short = axis_short, -axis_long
    scene = V @ frame.T
    return {
        "topology": topo,
        "area": area,
        "volume": vol if problem is None else None,
        "volume_problem": problem,
        "centroid": centroid,
        "length": length,
        "width": width,
        "height": height,
        "max_extents": [float(np.ptp(V @ axis_long)), float(np.ptp(V @ axis_short)), max_height],
        "bottom": bottom,
        "axis_long": axis_long,
        "axis_short": axis_short,
        "up": frame[2],
        "aabb_scene": np.ptp(scene, 0),
        "aabb_model": np.ptp(V, 0),
        "bbox_center_model": 0.5 * (V.min(0) + V.max(0)),
    }
