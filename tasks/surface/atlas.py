"""Steps 5-6 of the texture stage (:mod:`tasks.surface.texture`): patches of faces with one
view, seam levelling (per-patch colour offsets) and the packed texture atlas."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from pipeline.artifacts import InputError
from tasks.core.geometry import project_uvz
from tasks.surface.visibility import TextureView, bilinear

log = logging.getLogger(__name__)


def empty_color(p) -> np.ndarray:
    """``empty_color`` of the texture values as (3,) uint8 (InputError when not an sRGB triple)."""
    c = np.asarray(p["empty_color"], np.float64).reshape(-1)
    if c.shape != (3,) or not np.all((c >= 0) & (c <= 255)):
        raise InputError(f"texture.empty_color={p['empty_color']!r}: give [r, g, b] in 0..255")
    return np.round(c).astype(np.uint8)


def label_patches(labels: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(F,) patch index (connected faces with one label), -1 for unlabelled faces."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nF = len(labels)
    seen = labels >= 0
    m = seen[pairs[:, 0]] & seen[pairs[:, 1]] & (labels[pairs[:, 0]] == labels[pairs[:, 1]])
    e = pairs[m]
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nF, nF))
    _, comp = connected_components(graph, directed=False)
    out = np.full(nF, -1, np.int64)
    _, out[seen] = np.unique(comp[seen], return_inverse=True)
    return out


def seam_offsets(
    V: np.ndarray,
    labels: np.ndarray,
    patches: np.ndarray,
    pairs: np.ndarray,
    pair_verts: np.ndarray,
    views: Sequence[TextureView],
    p,
) -> tuple[np.ndarray, int]:
    """(P, 3) float per-patch RGB offsets levelling the seams (step 6) and the sample count."""
    from scipy.sparse import coo_matrix, identity
    from scipy.sparse.linalg import splu

    P = int(patches.max()) + 1 if len(patches) and patches.max() >= 0 else 0
    if P == 0:
        return np.zeros((0, 3)), 0
    fi, fj = pairs[:, 0], pairs[:, 1]
    seam = (labels[fi] >= 0) & (labels[fj] >= 0) & (patches[fi] != patches[fj])
    if not seam.any():
        return np.zeros((P, 3)), 0
    fi, fj, ev = fi[seam], fj[seam], pair_verts[seam]
    X = np.concatenate([V[ev[:, 0]], V[ev[:, 1]], 0.5 * (V[ev[:, 0]] + V[ev[:, 1]])])
    side_i = np.tile(fi, 3)
    side_j = np.tile(fj, 3)
    ci = np.zeros((len(X), 3))
    cj = np.zeros((len(X), 3))
    for side, col in ((side_i, ci), (side_j, cj)):
        lab = labels[side]
        for lv in np.unique(lab):
            sel = np.flatnonzero(lab == lv)
            view = views[int(lv)]
            u, v, _ = project_uvz(view.K, view.cam_from_world, X[sel])
            col[sel] = bilinear(view.rgb, u, v)
    r = cj - ci  # g_i - g_j should equal c_j - c_i
    ok = np.linalg.norm(r, axis=1) <= float(p["seam_max_diff"])
    pi, pj, r = patches[side_i[ok]], patches[side_j[ok]], r[ok]
    n = len(r)
    lam = float(p["seam_regularization"])
    # normal equations of sum (g_pi - g_pj - r)^2 + lam sum g^2: (Laplacian + lam I) g = b
    rows = np.concatenate([pi, pj, pi, pj])
    cols = np.concatenate([pi, pj, pj, pi])
    vals = np.concatenate([np.ones(n), np.ones(n), -np.ones(n), -np.ones(n)])
    A = coo_matrix((vals, (rows, cols)), shape=(P, P)).tocsc() + max(lam, 1e-6) * identity(
        P, format="csc"
    )
    b = np.zeros((P, 3))
    for k in range(3):
        b[:, k] = np.bincount(pi, r[:, k], P) - np.bincount(pj, r[:, k], P)
    g = splu(A).solve(b)
    return g, n


def _shelf_pack(sizes: np.ndarray, width: int) -> tuple[np.ndarray, int]:
    """Shelf packing of (P, 2) (w, h) boxes into ``width`` columns: (P, 2) x, y and height."""
    order = np.lexsort((-sizes[:, 0], -sizes[:, 1]))
    pos = np.zeros_like(sizes)
    x = y = shelf_h = 0
    for i in order:
        w, h = int(sizes[i, 0]), int(sizes[i, 1])
        if x + w > width:
            y += shelf_h
            x = shelf_h = 0
        pos[i] = (x, y)
        x += w
        shelf_h = max(shelf_h, h)
    return pos, int(y + shelf_h)


def build_atlas(
    V: np.ndarray,
    F: np.ndarray,
    labels: np.ndarray,
    patches: np.ndarray,
    views: Sequence[TextureView],
    p,
    offsets: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Pack every patch's image region into one atlas (step 5).

    Returns ``(atlas (H, W, 3) uint8, corner_px (F, 3, 2) float32, info)``.  ``offsets``:
    (P, 3) colour offsets added to each patch (seam levelling).
    """
    import cv2

    pad = max(int(p["padding"]), 0)
    empty = empty_color(p)
    nF = len(F)
    P = int(patches.max()) + 1 if nF and patches.max() >= 0 else 0
    corner_img = np.zeros((nF, 3, 2))  # corner positions in their view's image
    for lv in np.unique(labels[labels >= 0]):
        sel = np.flatnonzero(labels == lv)
        view = views[int(lv)]
        u, v, _ = project_uvz(view.K, view.cam_from_world, V[F[sel]].reshape(-1, 3))
        corner_img[sel] = np.stack([u, v], 1).reshape(-1, 3, 2)
    # bounding boxes of the patches (pixel-centre coordinates, inclusive), padded
    seen = np.flatnonzero(patches >= 0)
    pid = patches[seen]
    cu, cv_ = corner_img[seen, :, 0], corner_img[seen, :, 1]
    lo = np.full((P, 2), np.inf)
    hi = np.full((P, 2), -np.inf)
    np.minimum.at(lo[:, 0], pid, cu.min(1))
    np.minimum.at(lo[:, 1], pid, cv_.min(1))
    np.maximum.at(hi[:, 0], pid, cu.max(1))
    np.maximum.at(hi[:, 1], pid, cv_.max(1))
    patch_view = np.zeros(P, np.int64)
    patch_view[pid] = labels[seen]
    x0 = np.floor(lo).astype(np.int64) - pad
    x1 = np.ceil(hi).astype(np.int64) + pad
    sizes = np.vstack([x1 - x0 + 1, [[4, 4]]])  # the last box: the empty_color block
    total = float((sizes[:, 0] * sizes[:, 1]).sum())
    max_side = int(p["atlas_max_size"])
    scale = 1.0
    for _ in range(20):
        sz = np.maximum(np.ceil(sizes * scale).astype(np.int64), 1)
        sz[-1] = (4, 4)
        width = int(max(sz[:, 0].max(), np.ceil(np.sqrt(total * scale * scale * 1.2))))
        width = int(np.ceil(width / 4.0) * 4)
        pos, height = _shelf_pack(sz, width)
        if max(width, height) <= max_side:
            break
        scale *= 0.97 * max_side / max(width, height)
    else:
        raise InputError(f"texture: the patches do not fit into atlas_max_size={max_side}")
    if scale < 1.0:
        log.warning("texture: patches scaled by %.3f to fit the %d px atlas", scale, max_side)
    height = int(np.ceil(height / 4.0) * 4)
    atlas = np.empty((height, width, 3), np.uint8)
    atlas[:] = empty
    border = pad + 2
    padded = {}
    for k in range(P):
        lv = int(patch_view[k])
        if lv not in padded:
            padded[lv] = cv2.copyMakeBorder(
                views[lv].rgb, border, border, border, border, cv2.BORDER_REPLICATE
            )
        img = padded[lv]
        (a0, b0), (a1, b1) = x0[k], x1[k]
        crop = img[b0 + border : b1 + border + 1, a0 + border : a1 + border + 1]
        w_k, h_k = int(sz[k, 0]), int(sz[k, 1])
        if (w_k, h_k) != (crop.shape[1], crop.shape[0]):
            crop = cv2.resize(crop, (w_k, h_k), interpolation=cv2.INTER_AREA)
        if offsets is not None and np.any(offsets[k] != 0):
            crop = np.clip(crop.astype(np.float32) + offsets[k], 0, 255).round().astype(np.uint8)
        ox, oy = int(pos[k, 0]), int(pos[k, 1])
        atlas[oy : oy + h_k, ox : ox + w_k] = crop
    # corner atlas positions: image position relative to the box, scaled, plus the box origin
    corner_px = np.zeros((nF, 3, 2), np.float32)
    if len(seen):
        sx = (sz[pid, 0] / (x1[pid, 0] - x0[pid, 0] + 1.0))[:, None]
        sy = (sz[pid, 1] / (x1[pid, 1] - x0[pid, 1] + 1.0))[:, None]
        bx, by = x0[pid, 0][:, None], x0[pid, 1][:, None]
        px, py = pos[pid, 0][:, None], pos[pid, 1][:, None]
        corner_px[seen, :, 0] = (cu - bx + 0.5) * sx - 0.5 + px
        corner_px[seen, :, 1] = (cv_ - by + 0.5) * sy - 0.5 + py
    unseen = patches < 0
    corner_px[unseen] = (pos[-1, 0] + 1.5, pos[-1, 1] + 1.5)
    info = {"atlas_width": width, "atlas_height": height, "atlas_scale": float(scale)}
    return atlas, corner_px, info
