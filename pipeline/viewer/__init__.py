"""The report's 3D viewer: what it shows of a run folder, and the files it needs beside the page.

:func:`find_model` picks the model among a run's exports (it knows no stage, only file kinds):
a textured mesh (``.glb``, then ``.obj`` with its ``.mtl`` and image), else a mesh ``.ply``
with vertex colours, else a plain mesh, else the point cloud ``.ply`` with the most points;
between two of a kind, the later export (a later stage).  Ground truth (an export whose
name, or first folder, says ``ground_truth``) is what a run is compared with, never shown.
:func:`write_viewer` writes ``report_files/viewer.js`` (this package's hand-written WebGL
viewer, ``viewer.js``) and ``report_files/model.js`` (the model as data,
``window.RECON_MODEL = {...}``): a page opened from ``file://`` may load a ``<script src>``
beside it, but a browser refuses ``fetch()`` there, and an image file would taint a WebGL
canvas, so the texture travels as a ``data:`` URL.

What the viewer carries is capped, and the page says so: at most :data:`MAX_FACES` faces
(pymeshlab's quadric edge collapse, with texture coordinates where there is a texture; for the
viewer only, the exported files keep every face), :data:`MAX_POINTS` points (a seeded random
subset), a texture of at most :data:`MAX_TEXTURE_PX` pixels a side (JPEG); positions are
quantised to 16 bits over the model's bounding box, texture coordinates to 16 bits.

The first view: where the run's COLMAP text model (an exported folder with ``images.txt``)
has cameras, from the first registered camera's centre towards the point nearest to every
camera's optical axis (what the cameras look at), with the cameras' mean "up"; else from above
one corner of the bounding box, its thinnest axis up.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import os
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MAX_FACES = 100_000
MAX_POINTS = 300_000
MAX_TEXTURE_PX = 4096
VIEWER_JS = "viewer.js"
MODEL_JS = "model.js"


@dataclass
class ModelSource:
    """An exported file the viewer can show."""

    name: str  # export name
    rel: str  # path relative to the run folder
    path: Path
    kind: str  # "textured" (.glb / .obj) | "mesh" (.ply with faces) | "points" (.ply)
    vertices: int = 0  # from a PLY header (0: not read)
    colours: bool = False  # a PLY with red / green / blue


@dataclass
class ViewerModel:
    """The data of ``model.js`` and what the page says about it."""

    data: dict
    source: ModelSource
    mode: str  # "texture" | "colour" | "plain" | "points"
    faces_total: int = 0
    faces_shown: int = 0
    points_total: int = 0
    points_shown: int = 0
    texture_px: tuple[int, int] | None = None  # shown (width, height)
    texture_total_px: tuple[int, int] | None = None
    seconds: float = 0.0
    notes: list = field(default_factory=list)

    def describe(self) -> str:
        """One sentence for the page: what the viewer shows and what was capped."""
        what = {
            "texture": "textured mesh",
            "colour": "mesh with vertex colours",
            "plain": "mesh (no colours: shaded)",
            "points": "point cloud",
        }[self.mode]
        parts = [f"{what}, {self.source.rel}"]
        if self.mode == "points":
            n = f"{self.points_shown:,} points"
            if self.points_shown < self.points_total:
                n = f"{self.points_shown:,} of {self.points_total:,} points (a random subset)"
            parts.append(n)
        else:
            n = f"{self.faces_shown:,} faces"
            if self.faces_shown < self.faces_total:
                n = (
                    f"{self.faces_shown:,} of {self.faces_total:,} faces (decimated for the "
                    "viewer only; the file has them all)"
                )
            parts.append(n)
        if self.texture_px and self.texture_total_px and self.texture_px != self.texture_total_px:
            w, h = self.texture_px
            tw, th = self.texture_total_px
            parts.append(f"texture {w}x{h} of {tw}x{th} px")
        return "; ".join(parts) + "."


# ------------------------------------------------------------------------------------------
# Choosing the model
# ------------------------------------------------------------------------------------------


def _ply_header(path: Path) -> tuple[int, int, bool] | None:
    """(vertices, faces, has red/green/blue) from a PLY header; None if not a PLY."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return None
    if not head.startswith(b"ply"):
        return None
    end = head.find(b"end_header")
    lines = head[: end if end >= 0 else len(head)].decode("ascii", "replace").splitlines()
    counts, element, props = {}, None, {}
    for line in lines:
        p = line.split()
        if len(p) >= 3 and p[0] == "element":
            element = p[1]
            counts[element] = int(p[2]) if p[2].isdigit() else 0
        elif len(p) >= 3 and p[0] == "property" and element:
            props.setdefault(element, set()).add(p[-1])
    colours = {"red", "green", "blue"} <= props.get("vertex", set())
    return counts.get("vertex", 0), counts.get("face", 0), colours


def find_model(run_dir: Path, exports: dict) -> ModelSource | None:
    """The export the viewer shows (see the module docstring for the order), or None."""
    run_dir = Path(run_dir).resolve()
    best, best_rank = None, None
    for order, (name, rel) in enumerate(exports.items()):
        if "ground_truth" in name or "ground_truth" in Path(str(rel)).parts[:1]:
            continue  # what the run is compared with, not what it made
        try:
            path = (run_dir / str(rel)).resolve()
            path.relative_to(run_dir)
        except (ValueError, OSError):
            continue
        if not path.is_file():
            continue
        suffix = path.suffix.lower()
        if suffix in (".glb", ".obj"):
            src = ModelSource(name, str(rel), path, "textured")
            rank = (4 if suffix == ".glb" else 3, 0, order)
        elif suffix == ".ply":
            head = _ply_header(path)
            if head is None or head[0] == 0:
                continue
            n_v, n_f, colours = head
            if n_f > 0:
                src = ModelSource(name, str(rel), path, "mesh", n_v, colours)
                rank = (2, int(colours), order)
            else:
                src = ModelSource(name, str(rel), path, "points", n_v, colours)
                rank = (1, n_v, order)
        else:
            continue
        if best_rank is None or rank > best_rank:
            best, best_rank = src, rank
    return best


# ------------------------------------------------------------------------------------------
# Reading and capping it
# ------------------------------------------------------------------------------------------


def _texture_image(visual):
    """The base-colour image of a trimesh texture visual (PIL), or None."""
    mat = getattr(visual, "material", None)
    if mat is None:
        return None
    for attr in ("baseColorTexture", "image"):
        img = getattr(mat, attr, None)
        if img is not None:
            return img
    return None


def _load(src: ModelSource) -> dict:
    """``{"V": (N, 3), "F": (M, 3) | None, "uv": (N, 2) OpenGL convention | None,
    "image": PIL | None, "C": (N, 3) uint8 | None}`` of a model file (trimesh)."""
    import trimesh

    loaded = trimesh.load(str(src.path), process=False)
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            clouds = [g for g in loaded.dump() if isinstance(g, trimesh.PointCloud)]
            if not clouds:
                raise ValueError(f"{src.rel}: no mesh or points inside")
            loaded = clouds[0]
        elif len(meshes) == 1:
            loaded = meshes[0]
        else:
            loaded = trimesh.util.concatenate(meshes)
    if isinstance(loaded, trimesh.PointCloud):
        C = getattr(loaded, "colors", None)
        C = None if C is None or len(C) != len(loaded.vertices) else np.asarray(C)[:, :3]
        return {"V": np.asarray(loaded.vertices, np.float64), "F": None, "uv": None,
                "image": None, "C": None if C is None else C.astype(np.uint8)}  # fmt: skip
    V = np.asarray(loaded.vertices, np.float64)
    F = np.asarray(loaded.faces, np.int64).reshape(-1, 3)
    visual = loaded.visual
    uv = getattr(visual, "uv", None)
    image = _texture_image(visual) if uv is not None else None
    C = None
    if image is None:
        uv = None
        try:
            colour = visual.to_color() if hasattr(visual, "to_color") else visual
            C = np.asarray(colour.vertex_colors)[:, :3].astype(np.uint8)
        except Exception:  # no colour information at all
            C = None
        if C is not None and (len(C) != len(V) or (C == C[:1]).all()):
            C = None  # one colour everywhere (an uncoloured mesh's grey): shade instead
    return {"V": V, "F": F, "uv": None if uv is None else np.asarray(uv, np.float64),
            "image": image, "C": C}  # fmt: skip


def _decimate(V, F, C=None, target: int = MAX_FACES):
    """Quadric edge collapse to about ``target`` faces (pymeshlab); returns (V, F, C)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    kw = {}
    if C is not None:
        kw["v_color_matrix"] = np.c_[C / 255.0, np.ones(len(C))]
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32), **kw))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target), preserveboundary=True, preservenormal=True
    )
    m = ms.current_mesh()
    Cd = None
    if C is not None:
        Cd = np.clip(np.round(m.vertex_color_matrix()[:, :3] * 255), 0, 255).astype(np.uint8)
    return m.vertex_matrix(), m.face_matrix().astype(np.int64), Cd


def _decimate_textured(path: Path, target: int = MAX_FACES):
    """The textured mesh file at ``path`` decimated to about ``target`` faces, keeping its
    texture coordinates; returns (V (N, 3), F (M, 3), uv (N, 2) OpenGL convention).

    pymeshlab reads the file itself (its texture-aware collapse needs the mesh's texture
    binding, which a mesh built from arrays lacks); vertices that a glTF splits at texture
    seams are merged first, so that seams are seams of texture coordinates on one surface,
    not open boundaries; afterwards vertices are split again where a corner's texture
    coordinates differ (WebGL has one coordinate per vertex)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_decimation_quadric_edge_collapse_with_texture(
        targetfacenum=int(target), preserveboundary=True, planarquadric=True
    )
    m = ms.current_mesh()
    V, F = m.vertex_matrix(), m.face_matrix().astype(np.int64)
    # texture coordinates to the 16 bits the viewer carries anyway: one integer key per
    # (vertex, coordinate) pair, so that splitting is a 1-D unique
    q = np.round(np.clip(m.wedge_tex_coord_matrix(), 0.0, 1.0) * 65535).astype(np.int64)
    key = (F.reshape(-1) << 32) | (q[:, 0] << 16) | q[:, 1]
    uniq, inv = np.unique(key, return_inverse=True)
    uv = np.stack([(uniq >> 16) & 0xFFFF, uniq & 0xFFFF], 1) / 65535.0
    return V[uniq >> 32], inv.reshape(-1, 3), uv


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).astype(a.dtype.newbyteorder("<")).tobytes()
                            ).decode("ascii")  # fmt: skip


def _read_colmap_cameras(folder: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """[(centre (3,), optical axis (3,), image up (3,))] in world coordinates of the images in
    a COLMAP text model's ``images.txt`` (``QW QX QY QZ TX TY TZ``: cam_from_world), by name."""
    path = folder / "images.txt"
    rows = []
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return []
    # each image: a pose line, then a line of 2D points (empty for an image without any)
    data = [ln for ln in lines if not ln.startswith("#")]
    for ln in data[::2]:
        p = ln.split()
        if len(p) < 10:
            continue
        try:
            qw, qx, qy, qz, tx, ty, tz = (float(x) for x in p[1:8])
        except ValueError:
            continue
        q = np.array([qw, qx, qy, qz])
        if not np.isfinite(q).all() or np.linalg.norm(q) == 0:
            continue
        qw, qx, qy, qz = q / np.linalg.norm(q)
        R = np.array(
            [
                [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
                [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
                [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)],
            ]
        )
        t = np.array([tx, ty, tz])
        rows.append((p[9], -R.T @ t, R.T @ [0.0, 0.0, 1.0], -(R.T @ [0.0, 1.0, 0.0])))
    rows.sort(key=lambda r: r[0])
    return [r[1:] for r in rows]


def first_view(V: np.ndarray, cameras: list) -> dict:
    """``{"target", "eye", "up"}`` (lists) of the viewer's first view (module docstring)."""
    lo, hi = V.min(0), V.max(0)
    centre = np.median(V, axis=0) if len(V) else np.zeros(3)
    radius = 0.5 * float(np.linalg.norm(hi - lo)) or 1.0
    if len(cameras) >= 2:
        C = np.array([c[0] for c in cameras])
        D = np.array([c[1] for c in cameras])
        up = np.array([c[2] for c in cameras]).mean(0)
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for c, d in zip(C, D):
            P = np.eye(3) - np.outer(d, d)
            A += P
            b += P @ c
        target = centre
        if np.linalg.cond(A) < 1e6:
            p = np.linalg.solve(A, b)
            if np.all(p > lo - 0.5 * (hi - lo)) and np.all(p < hi + 0.5 * (hi - lo)):
                target = p
        eye = C[0]
        if np.linalg.norm(up) > 1e-6 and np.linalg.norm(eye - target) > 1e-9 * radius:
            return {"target": target.tolist(), "eye": eye.tolist(), "up": up.tolist()}
    # No cameras: the thinnest axis of the points is up (a table, a facade, a terrain).
    X = V - centre
    if len(V) >= 3:
        _, _, vt = np.linalg.svd(X[:: max(1, len(X) // 20000)], full_matrices=False)
        up, a1, a2 = vt[2], vt[0], vt[1]
    else:
        up, a1, a2 = np.array([0.0, 0, 1]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    eye = centre + radius * 1.8 * (0.6 * a1 - 0.5 * a2 + 0.62 * up)
    return {"target": centre.tolist(), "eye": eye.tolist(), "up": up.tolist()}


def viewer_model(src: ModelSource, cameras: list | None = None) -> ViewerModel:
    """The capped, quantised model of ``src`` (module docstring) as ``model.js`` data."""
    from PIL import Image

    t0 = time.perf_counter()
    m = _load(src)
    V, F, uv, image, C = m["V"], m["F"], m["uv"], m["image"], m["C"]
    if F is not None and len(F) == 0:
        F = None
    mode = (
        "points"
        if F is None
        else "texture"
        if uv is not None
        else "colour"
        if C is not None
        else "plain"
    )
    out = ViewerModel(data={}, source=src, mode=mode)
    if F is None:
        out.points_total = len(V)
        if len(V) > MAX_POINTS:
            keep = np.sort(np.random.default_rng(0).choice(len(V), MAX_POINTS, replace=False))
            V = V[keep]
            C = None if C is None else C[keep]
        out.points_shown = len(V)
        if C is None:
            C = np.full((len(V), 3), 200, np.uint8)
    else:
        out.faces_total = len(F)
        if len(F) > MAX_FACES and uv is not None:
            V, F, uv = _decimate_textured(src.path, MAX_FACES)
        elif len(F) > MAX_FACES:
            V, F, C = _decimate(V, F, C, MAX_FACES)
        out.faces_shown = len(F)
    V = np.asarray(V, np.float64)
    finite = np.isfinite(V).all(1)
    if not finite.all():
        V = np.where(finite[:, None], V, np.nanmedian(V[finite], axis=0))
    lo, hi = V.min(0), V.max(0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    q = np.round((V - lo) / span * 65535).astype(np.uint16)
    data = {
        "mode": mode,
        "box_min": lo.tolist(),
        "box_max": (lo + span).tolist(),
        "positions": _b64(q.reshape(-1)),
        "view": first_view(V, cameras or []),
    }
    if F is not None:
        data["indices"] = _b64(np.asarray(F, np.uint32).reshape(-1))
    if mode == "texture":
        uv_img = np.c_[uv[:, 0], 1.0 - uv[:, 1]]  # OpenGL (v up) to image rows (v down)
        data["uvs"] = _b64(np.round(np.clip(uv_img, 0, 1) * 65535).astype(np.uint16).reshape(-1))
        img = image.convert("RGB") if isinstance(image, Image.Image) else Image.fromarray(image)
        out.texture_total_px = img.size
        if max(img.size) > MAX_TEXTURE_PX:
            s = MAX_TEXTURE_PX / max(img.size)
            img = img.resize((max(1, round(img.width * s)), max(1, round(img.height * s))),
                             Image.Resampling.LANCZOS)  # fmt: skip
        out.texture_px = img.size
        buf = io.BytesIO()
        img.save(buf, format="JPEG", quality=90)
        data["texture"] = "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode()
    elif C is not None:
        data["colors"] = _b64(np.asarray(C, np.uint8).reshape(-1))
    out.data = data
    out.seconds = time.perf_counter() - t0
    return out


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def viewer_source() -> str:
    """The text of the hand-written viewer (``pipeline/viewer/viewer.js``, package data)."""
    return resources.files(__package__).joinpath(VIEWER_JS).read_text(encoding="utf-8")


def write_viewer(run_dir: Path, files_dir: str, exports: dict) -> ViewerModel | None:
    """Write ``<files_dir>/viewer.js`` and ``<files_dir>/model.js`` for the run's model;
    returns what they show, or None when the run exported no model."""
    run_dir = Path(run_dir)
    src = find_model(run_dir, exports)
    if src is None:
        return None
    cameras = []
    for rel in exports.values():
        folder = run_dir / str(rel)
        if folder.is_dir() and (folder / "images.txt").is_file():
            cameras = _read_colmap_cameras(folder)
            break
    model = viewer_model(src, cameras)
    out = run_dir / files_dir
    _write(out / VIEWER_JS, viewer_source())
    _write(out / MODEL_JS, "window.RECON_MODEL = " + json.dumps(model.data) + ";\n")
    log.info(
        "report: viewer model from %s (%s, %d faces / %d points shown) in %.1f s",
        src.rel,
        model.mode,
        model.faces_shown,
        model.points_shown,
        model.seconds,
    )
    return model
