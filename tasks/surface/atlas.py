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


def rasterize_faces(corner_px: np.ndarray, faces: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) int64 atlas buffer of the face each texel lies in (-1: none).

    ``corner_px``: (F, 3, 2) atlas positions of the corners (pixel-centre coordinates, texel
    (x, y) centred at x, y); ``faces``: the face indices to draw.  OpenCV fills each triangle
    at 1/16 texel precision (``fillConvexPoly``; a texel whose centre is on a shared edge goes
    to the face drawn last).
    """
    import cv2

    H, W = shape
    ids = np.full((H, W), -1, np.int32)
    pts = np.rint(np.asarray(corner_px, np.float64)[faces] * 16.0).astype(np.int32)
    for f, tri in zip(np.asarray(faces, np.int64), pts):
        cv2.fillConvexPoly(ids, tri, int(f), lineType=cv2.LINE_8, shift=4)
    return ids.astype(np.int64)


def barycentric(tri: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(n, 3) barycentric coordinates of the points ``xy`` (n, 2) in the triangles ``tri``
    (n, 3, 2); degenerate triangles give their first corner (1, 0, 0)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, xy - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-12 * np.maximum(d00 * d11, 1e-300)
    den = np.where(ok, den, 1.0)
    w1 = np.where(ok, (d11 * d20 - d01 * d21) / den, 0.0)
    w2 = np.where(ok, (d00 * d21 - d01 * d20) / den, 0.0)
    return np.stack([1.0 - w1 - w2, w1, w2], 1)


def blend_atlas(
    atlas: np.ndarray,
    corner_px: np.ndarray,
    V: np.ndarray,
    F: np.ndarray,
    labels: np.ndarray,
    weights: np.ndarray,
    views: Sequence[TextureView],
    gains: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """The atlas with every textured texel set to the weighted mean of its views (step 7).

    Each texel inside a textured face's atlas triangle is lifted to its surface point (the
    face's corners interpolated with the texel's barycentric coordinates), projected into
    every view with a non-zero ``weights[l, f]`` (L, F) for its face and sampled there
    (bilinear); the texel takes the weighted mean, each view's colour times its ``gains[l]``
    (L, 3) when given.  Texels outside the triangles (patch padding) keep their view's image.
    Returns the blended atlas and the number of texels blended.
    """
    H, W = atlas.shape[:2]
    seen = np.flatnonzero(labels >= 0)
    ids = rasterize_faces(corner_px, seen, (H, W))
    ty, tx = np.nonzero(ids >= 0)
    if len(tx) == 0:
        return atlas, 0
    tf = ids[ty, tx]
    bary = barycentric(
        np.asarray(corner_px, np.float64)[tf], np.stack([tx, ty], 1).astype(np.float64)
    )
    X = np.einsum("nk,nkj->nj", bary, V[F[tf]])
    acc = np.zeros((len(tf), 3))
    wsum = np.zeros(len(tf))
    for lv, view in enumerate(views):
        w = weights[lv, tf]
        sel = np.flatnonzero(w > 0)
        if len(sel) == 0:
            continue
        u, v, _ = project_uvz(view.K, view.cam_from_world, X[sel])
        c = bilinear(view.rgb, u, v)
        if gains is not None:
            c = c * gains[lv]
        acc[sel] += w[sel, None] * c
        wsum[sel] += w[sel]
    ok = wsum > 0
    out = atlas.copy()
    out[ty[ok], tx[ok]] = np.clip(np.rint(acc[ok] / wsum[ok, None]), 0, 255).astype(np.uint8)
    return out, int(ok.sum())


def exposure_gains(
    colour: np.ndarray, weights: np.ndarray, iterations: int = 4, min_level: float = 16.0
) -> np.ndarray:
    """(L, 3) per-view RGB gains bringing every view's face colours to their consensus.

    ``colour``: (L, F, 3) mean colour of each face in each view; ``weights``: (L, F), > 0
    where the view may texture the face.  Alternately, each face's consensus is the weighted
    mean of its views' gained colours, and each view's gain per channel the median over its
    faces of consensus / colour (faces darker than ``min_level`` in either left out: their
    ratios are noise); the gains are then divided by their geometric mean over the views, so
    that the atlas keeps the photos' overall level.  Views with fewer than 20 usable faces
    keep gain 1; gains are clipped to [0.5, 2].
    """
    L = colour.shape[0]
    c = colour.astype(np.float64)
    w = np.asarray(weights, np.float64)
    gains = np.ones((L, 3))
    shared = (w > 0).sum(axis=0) >= 2  # faces seen by two views or more
    for _ in range(iterations):
        gc = c * gains[:, None, :]
        wsum = w.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            cons = np.einsum("lf,lfc->fc", w, gc) / wsum[:, None]
        for lv in range(L):
            sel = (w[lv] > 0) & shared
            for k in range(3):
                a, b = cons[sel, k], c[lv, sel, k]
                ok = (a >= min_level) & (b >= min_level)
                if ok.sum() >= 20:
                    gains[lv, k] = np.median(a[ok] / b[ok])
        gains = np.clip(gains, 0.5, 2.0)
        gains /= np.exp(np.log(gains).mean(axis=0, keepdims=True))
    return gains


def fill_unseen_colours(
    face_colour: np.ndarray, seen: np.ndarray, pairs: np.ndarray, max_rings: int = 1000
) -> tuple[np.ndarray, np.ndarray]:
    """Colours for the faces no view sees, grown in from their seen neighbours (step 8).

    ``face_colour``: (F, 3) colour of every seen face; ``seen``: (F,) bool; ``pairs``: (E, 2)
    faces sharing an edge.  Ring by ring, every unseen face next to a coloured face takes the
    mean colour of its coloured neighbours, until no face is added.  Returns ``(colour (F, 3)
    float64, filled (F,) bool)``: ``filled`` marks the unseen faces that got a colour (those
    in components without any seen face get none).
    """
    col = np.asarray(face_colour, np.float64).copy()
    seen = np.asarray(seen, bool)
    have = seen.copy()
    nF = len(have)
    src = np.concatenate([pairs[:, 0], pairs[:, 1]])  # each shared edge, both ways
    dst = np.concatenate([pairs[:, 1], pairs[:, 0]])
    for _ in range(max_rings):
        m = have[src] & ~have[dst]
        if not m.any():
            break
        cnt = np.bincount(dst[m], minlength=nF).astype(np.float64)
        new = cnt > 0
        for k in range(3):
            col[new, k] = np.bincount(dst[m], col[src[m], k], nF)[new] / cnt[new]
        have |= new
    filled = have & ~seen
    return col, filled


def append_colour_blocks(
    atlas: np.ndarray, corner_px: np.ndarray, faces: np.ndarray, colours: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The atlas grown by rows of 4 x 4 texel blocks, one per distinct colour of ``colours``
    (n, 3), and the ``faces`` (n,) pointed at the centre of their colour's block (a flat
    colour per face)."""
    if len(faces) == 0:
        return atlas, corner_px
    c8 = np.clip(np.rint(np.asarray(colours, np.float64)), 0, 255).astype(np.uint8)
    uniq, inv = np.unique(c8, axis=0, return_inverse=True)
    H, W = atlas.shape[:2]
    per_row = max(W // 4, 1)
    rows = -(-len(uniq) // per_row)
    extra = np.zeros((4 * rows, W, 3), np.uint8)
    bx = (np.arange(len(uniq)) % per_row) * 4
    by = (np.arange(len(uniq)) // per_row) * 4
    for k in range(len(uniq)):
        extra[by[k] : by[k] + 4, bx[k] : bx[k] + 4] = uniq[k]
    out = np.concatenate([atlas, extra])
    cp = np.asarray(corner_px).copy()
    inv = np.asarray(inv).reshape(-1)
    cp[faces, :, 0] = (bx[inv] + 1.5)[:, None]
    cp[faces, :, 1] = (H + by[inv] + 1.5)[:, None]
    return out, cp
