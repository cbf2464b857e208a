"""The one PLY reader and writer: points or triangle meshes with optional normals, colours and
extra per-vertex properties, binary little-endian.

Written through `plyfile` (numpy structured arrays in and out): it writes any per-vertex
property (``uchar source`` of the hybrid cloud, patch confidences) and reads back what it
wrote and what other tools write, with no C++ build.  open3d's writer knows only positions,
normals and colours; trimesh's drops unknown properties.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

DEFAULT_GREY = 128  # colour of vertices that have none (one value for every export)


def write_ply(
    path,
    vertices,
    *,
    normals=None,
    colors=None,
    faces=None,
    extra: dict | None = None,
    comments: list[str] | tuple = (),
) -> Path:
    """Write ``vertices`` (N, 3) as float x y z, ``normals`` (N, 3) float nx ny nz, ``colors``
    (N, 3) uchar red green blue (a wrong length gives :data:`DEFAULT_GREY`), ``extra``
    ``{name: (N,) array}`` as further vertex properties of their dtype, and ``faces`` (F, 3)
    int32 as ``vertex_indices``.  Creates the parent folder; returns ``path``."""
    V = np.asarray(vertices, np.float32).reshape(-1, 3)
    n = len(V)
    dt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = {"x": V[:, 0], "y": V[:, 1], "z": V[:, 2]}
    if normals is not None:
        N = np.asarray(normals, np.float32).reshape(-1, 3)
        if len(N) != n:
            N = np.zeros((n, 3), np.float32)
        for k, a in enumerate(("nx", "ny", "nz")):
            dt.append((a, "<f4"))
            cols[a] = N[:, k]
    if colors is not None:
        C = np.asarray(colors).reshape(-1, 3)
        C = C.astype(np.uint8) if len(C) == n else np.full((n, 3), DEFAULT_GREY, np.uint8)
        for k, a in enumerate(("red", "green", "blue")):
            dt.append((a, "u1"))
            cols[a] = C[:, k]
    for name, values in (extra or {}).items():
        values = np.asarray(values).reshape(-1)
        if len(values) != n:
            raise ValueError(f"{path}: property {name!r} has {len(values)} values for {n} vertices")
        dt.append((name, values.dtype.newbyteorder("<").str))
        cols[name] = values
    vert = np.empty(n, dtype=dt)
    for name, values in cols.items():
        vert[name] = values
    elements = [PlyElement.describe(vert, "vertex")]
    if faces is not None:
        F = np.asarray(faces, np.int32).reshape(-1, 3)
        face = np.empty(len(F), dtype=[("vertex_indices", "<i4", (3,))])
        face["vertex_indices"] = F
        elements.append(PlyElement.describe(face, "face", len_types={"vertex_indices": "u1"}))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    PlyData(elements, text=False, byte_order="<", comments=list(comments)).write(str(path))
    return path


def read_ply(path) -> dict:
    """``{"vertices" (N, 3) float64, "normals", "colors" (N, 3) uint8 or None, "faces" (F, 3)
    int64 or None, "extra": {name: (N,) array}}`` of a PLY file (any format plyfile reads)."""
    data = PlyData.read(str(path))
    v = data["vertex"].data
    names = v.dtype.names
    out = {
        "vertices": np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64),
        "normals": None,
        "colors": None,
        "faces": None,
        "extra": {},
    }
    if {"nx", "ny", "nz"} <= set(names):
        out["normals"] = np.stack([v["nx"], v["ny"], v["nz"]], axis=1).astype(np.float64)
    if {"red", "green", "blue"} <= set(names):
        out["colors"] = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8)
    known = {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"}
    out["extra"] = {k: np.asarray(v[k]) for k in names if k not in known}
    if "face" in data:
        f = data["face"].data
        key = "vertex_indices" if "vertex_indices" in f.dtype.names else f.dtype.names[0]
        out["faces"] = (
            np.stack([np.asarray(x, np.int64) for x in f[key]])
            if len(f)
            else (np.zeros((0, 3), np.int64))
        )
    return out
