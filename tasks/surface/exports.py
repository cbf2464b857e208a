"""The surface stages' exports: ``mesh.ply``, ``mesh_views/<view>.png``, ``textured/mesh.obj``
+ ``.mtl`` + ``.png`` and ``textured/mesh.glb`` (atlas), ``textured/mesh.ply`` (vertex
colours).  PLY through :func:`tasks.io.ply.write_ply`; glTF through trimesh."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tasks.core.artifacts import TexturedMesh, TriangleMesh
from tasks.io.ply import write_ply
from tasks.surface.meshops import MESH_GREY
from tasks.surface.pictures import MeshViews


def write_mesh_ply(mesh: TriangleMesh, path: Path) -> Path:
    """``mesh.ply``: binary little-endian, float x y z nx ny nz, uchar red green blue, int32
    faces, a comment with the units and the method (vertices without a colour in
    :data:`~tasks.surface.meshops.MESH_GREY`)."""
    n = len(np.asarray(mesh.vertices).reshape(-1, 3))
    C = np.asarray(mesh.vertex_colors, np.uint8).reshape(-1, 3)
    if len(C) != n:
        C = np.full((n, 3), MESH_GREY, np.uint8)
    return write_ply(
        path,
        mesh.vertices,
        normals=mesh.vertex_normals,
        colors=C,
        faces=mesh.faces,
        comments=[f"units {mesh.units}, method {mesh.method}"],
    )


def export_mesh(mesh: TriangleMesh, run_dir: Path) -> dict:
    write_mesh_ply(mesh, Path(run_dir) / "mesh.ply")
    return {"mesh": "mesh.ply"}


def export_views(views: MeshViews, run_dir: Path) -> dict:
    import cv2

    out = {}
    folder = Path(run_dir) / "mesh_views"
    for name, img in zip(views.names, views.images):
        folder.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        out[f"mesh_view_{name}"] = f"mesh_views/{name}.png"
    return out


def atlas_uv_mesh(tm: TexturedMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices split where their texture position differs (patch seams).

    Returns ``(vertex_index (U,), uv (U, 2), faces (F, 3))``: each new vertex's original
    vertex, its texture coordinate in the OBJ / OpenGL convention (u right, v up, (0, 0) the
    bottom-left corner of the image) and the faces over the new vertices.
    """
    F = np.asarray(tm.faces, np.int64)
    patch = np.asarray(tm.face_patch, np.int64)
    h, w = np.asarray(tm.atlas).shape[:2]
    key = F * (int(patch.max()) + 2) + (patch[:, None] + 1)
    uniq, first, inv = np.unique(key.reshape(-1), return_index=True, return_inverse=True)
    corner = np.asarray(tm.corner_px, np.float64).reshape(-1, 2)[first]
    uv = np.stack([(corner[:, 0] + 0.5) / w, 1.0 - (corner[:, 1] + 0.5) / h], 1)
    return F.reshape(-1)[first], uv, inv.reshape(-1, 3)


def write_obj(tm: TexturedMesh, folder: Path, stem: str = "mesh") -> list[Path]:
    """``<stem>.obj`` + ``<stem>.mtl`` + ``<stem>.png`` (the atlas) in ``folder``."""
    import io

    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    V = np.asarray(tm.vertices, np.float64)
    vidx, uv, faces = atlas_uv_mesh(tm)
    png, mtl, obj = folder / f"{stem}.png", folder / f"{stem}.mtl", folder / f"{stem}.obj"
    cv2.imwrite(str(png), cv2.cvtColor(np.asarray(tm.atlas), cv2.COLOR_RGB2BGR))
    mtl.write_text(
        "newmtl material_0\nKa 1.000 1.000 1.000\nKd 1.000 1.000 1.000\n"
        f"Ks 0.000 0.000 0.000\nd 1.0\nillum 1\nmap_Kd {png.name}\n"
    )
    buf = io.StringIO()
    buf.write(f"# textured mesh: {len(V)} vertices, {len(faces)} faces\nmtllib {mtl.name}\n")
    np.savetxt(buf, V, fmt="v %.9g %.9g %.9g")
    np.savetxt(buf, uv, fmt="vt %.7f %.7f")
    buf.write("usemtl material_0\n")
    fv = np.asarray(tm.faces, np.int64) + 1
    ft = faces + 1
    np.savetxt(buf, np.stack([fv, ft], 2).reshape(-1, 6), fmt="f %d/%d %d/%d %d/%d")
    obj.write_text(buf.getvalue())
    return [obj, mtl, png]


def write_glb(tm: TexturedMesh, path: Path) -> Path:
    """Binary glTF (trimesh) with the atlas as its base-colour texture, or vertex colours."""
    import trimesh
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    V = np.asarray(tm.vertices, np.float64)
    if tm.mode == "atlas":
        vidx, uv, faces = atlas_uv_mesh(tm)
        material = trimesh.visual.material.PBRMaterial(
            baseColorTexture=Image.fromarray(np.asarray(tm.atlas)),
            metallicFactor=0.0,
            roughnessFactor=1.0,
        )
        visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
        mesh = trimesh.Trimesh(vertices=V[vidx], faces=faces, visual=visual, process=False)
    else:
        mesh = trimesh.Trimesh(
            vertices=V,
            faces=np.asarray(tm.faces),
            vertex_colors=np.asarray(tm.vertex_colors),
            process=False,
        )
    mesh.export(str(path), file_type="glb")
    return path


def write_vertex_ply(tm: TexturedMesh, path: Path) -> Path:
    """Binary little-endian PLY: float x y z, uchar red green blue; faces as int lists
    (vertices without a colour in the mesh's ``empty_color``)."""
    n = len(np.asarray(tm.vertices).reshape(-1, 3))
    C = np.asarray(tm.vertex_colors, np.uint8).reshape(-1, 3)
    if len(C) != n:
        C = np.empty((n, 3), np.uint8)
        C[:] = np.asarray(tm.empty_color, np.uint8)
    return write_ply(path, tm.vertices, colors=C, faces=tm.faces)


def export_textured(tm: TexturedMesh, run_dir: Path) -> dict:
    out = Path(run_dir) / "textured"
    if tm.mode == "atlas":
        write_obj(tm, out)
        write_glb(tm, out / "mesh.glb")
        return {
            "textured_obj": "textured/mesh.obj",
            "textured_mtl": "textured/mesh.mtl",
            "textured_png": "textured/mesh.png",
            "textured_glb": "textured/mesh.glb",
        }
    write_vertex_ply(tm, out / "mesh.ply")
    return {"textured_ply": "textured/mesh.ply"}
