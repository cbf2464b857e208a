"""``terrain=dem``: absolute depth of outdoor photos from an elevation model, aligned.

Reads the dataset's :class:`~tasks.core.artifacts.TerrainModel` (``DatasetOutput.terrain``),
each view's given K and pose (``DatasetMeta``: a phone's compass and gyroscope, off by about
0.01 rad per angle) and its photo.  Writes per view a
:class:`~tasks.core.artifacts.DepthMap`-like :class:`TerrainDepth` (z-depth in metres, inf for
the sky) and, on scenes with ground truth, ``terrain.*`` metrics.

Method, per view (after METHODS.md "Depth from a terrain model"):

1. Ray cast the elevation model's mesh (:func:`tasks.core.terrain.terrain_mesh`, open3d) at the
   given pose: z-depth, inf where no terrain is hit.
2. Orientation: the photo's edges are found (Canny on the smoothed grey image, plus the
   boundary of its sky: bright, smooth pixels connected to the top edge) and turned into a
   distance map; the rendered depth's edges (the skyline and depth discontinuities, where
   log-depth jumps) are mapped through the homography ``K R K^-1`` of a small rotation R
   (exact for a camera turning about its centre) and R (yaw, pitch, roll offsets) minimises
   their mean truncated distance to the photo's edges (Nelder-Mead, coarse to fine:
   distance maps of the blurred then the sharp edges).  The depth is rendered again at the
   refined pose.
3. Free-form warp to the photo: the photo's sky pixels become sky; pixels the model leaves
   as sky but the photo shows as ground (trees or buildings above a ridge, a ridge a few
   pixels off) take the depth just below them; then, within ``guided_radius`` of a depth edge
   (log-depth spanning more than ``depth_edge_log`` there), log-depth is filtered by a guided
   filter with the photo as the guide (He et al.), bounded by the depths on either side, so
   that depth edges follow the photo's edges; away from the edges the model's depth is kept
   (filtering it everywhere pulled the far ridges 1-3 % nearer: measured 0.061 against 0.043
   normalised E_absr at the true poses).  Chosen over as-rigid-as-possible registration and
   matting: it needs no trimap, runs in milliseconds and handles the two errors that dominate
   here (the skyline and objects the model lacks).

Evaluation (``terrain.metrics``, views with ground-truth depth): E_absr = mean |d - d*| / d*
over the pixels of finite true depth, on absolute depth and on depth normalised to [0, 1]
(divided by its maximum over those pixels); for the unaligned model depth, the aligned one
and the dark channel prior's depth (``-ln t / beta``, beta from the model's depth, as
:mod:`tasks.enhance.haze` sets it); and, over ``trials`` random pose distortions of the
true pose (N(0, ``trial_sigma_rad``) per angle), the mean of each and of the orientation
error after alignment.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.artifacts import Artifact, InputError, Metrics, export_metrics
from pipeline.artifacts import empty as _empty
from pipeline.taskdef import schema, task
from tasks.core.artifacts import ImageArtifact, TerrainModel
from tasks.core.geometry import cam_from_ypr, camera_center, rotation_angle_deg, ypr_from_cam
from tasks.core.raycast import RayCaster
from tasks.core.terrain import terrain_mesh

log = logging.getLogger(__name__)

DEFAULT_PARAMS: dict = {
    "align": True,  # false: the model's depth at the given pose
    "max_angle_rad": 0.05,  # the orientation search stays within this of the given pose
    "edge_cap_px": 12.0,  # truncation of the edge distance
    "depth_edge_log": 0.5,  # a depth edge: |log depth| jumps by this between neighbours
    # an edge's weight in the orientation: its depth over this (at most 1); a model's
    # height errors shift near edges by larger angles than far ones
    "edge_weight_depth_m": 1000.0,
    "guided_radius": 4,  # guided filter of log depth (px) ...
    "guided_eps": 1e-3,  # ... and its regularisation (guide in [0, 1])
    "trials": 50,  # evaluation: random pose distortions per view with ground truth
    "trial_sigma_rad": 0.01,
    "seed": 0,
}
DEPTH_KEYS = ("align", "max_angle_rad", "edge_cap_px", "depth_edge_log",
              "edge_weight_depth_m", "guided_radius", "guided_eps")  # fmt: skip
EVAL_KEYS = (*DEPTH_KEYS, "trials", "trial_sigma_rad", "seed")
VERSION = {"depth": "2", "metrics": "2"}


@dataclass
class TerrainDepth(Artifact, stored_as="terrain_depth"):
    """A view's depth from the elevation model (z-depth, metres; inf: sky)."""

    name: str
    depth_z_m: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W) aligned
    unaligned_z_m: np.ndarray = _empty(0, 0, dtype=np.float32)  # (H, W) at the given pose
    cam_from_world: np.ndarray = _empty(3, 4)  # the refined pose
    given_cam_from_world: np.ndarray = _empty(3, 4)
    edge_cost_px: list = None  # [before, after] mean truncated edge distance


# ------------------------------------------------------------------------------------------
# Pieces
# ------------------------------------------------------------------------------------------


def render_depth(caster: RayCaster, K, pose, w, h) -> np.ndarray:
    """(H, W) z-depth of the model at ``pose``; inf where the ray meets no terrain."""
    z, _, _ = caster.cast(K, pose, w, h)
    return np.where(np.isfinite(z), z, np.inf)


def grey01(rgb: np.ndarray) -> np.ndarray:
    return np.asarray(rgb, np.float64) @ np.array([0.299, 0.587, 0.114]) / 255.0


def sky_mask(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool: the photo's sky, bright smooth pixels connected to the top row."""
    import cv2

    g = grey01(rgb)
    gs = cv2.GaussianBlur(g, (0, 0), 1.5)
    grad = np.hypot(cv2.Sobel(gs, cv2.CV_64F, 1, 0), cv2.Sobel(gs, cv2.CV_64F, 0, 1))
    top = g[: max(g.shape[0] // 20, 1)]
    level = float(np.median(top))
    cand = ((grad < 0.02) & (np.abs(g - level) < 0.12)).astype(np.uint8)
    n, lab = cv2.connectedComponents(cand, connectivity=4)
    keep = np.unique(lab[0][cand[0] > 0])
    sky = np.isin(lab, keep[keep > 0])
    if not sky.any():
        return sky
    # the smoothed gradient stops the core short of the skyline: grow it back over the
    # pixels as bright as the sky next to them (a few pixels, the blur's reach)
    level_img = cv2.blur(np.where(sky, g, 0.0), (9, 9)) / np.maximum(
        cv2.blur(sky.astype(np.float64), (9, 9)), 1e-9
    )
    for _ in range(5):
        ring = cv2.dilate(sky.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~sky
        add = ring & (np.abs(g - level_img) < 0.03)
        if not add.any():
            break
        sky |= add
    return sky


def photo_edges(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool: Canny edges of the smoothed grey photo and its sky's boundary."""
    import cv2

    g = (cv2.GaussianBlur(grey01(rgb), (0, 0), 1.5) * 255).astype(np.uint8)
    e = cv2.Canny(g, 20, 60) > 0
    sky = sky_mask(rgb).astype(np.uint8)
    boundary = (cv2.dilate(sky, np.ones((3, 3), np.uint8)) - sky) > 0
    return e | boundary


def depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """(H, W) bool: the near side of skyline and depth discontinuities of a depth map."""
    d = np.where(np.isfinite(depth), depth, 1e9)
    ld = np.log(d)
    e = np.zeros(d.shape, bool)
    for ax in (0, 1):
        diff = np.diff(ld, axis=ax)
        big = np.abs(diff) > jump
        near_first = diff > 0  # the first pixel is nearer
        if ax == 0:
            e[:-1] |= big & near_first
            e[1:] |= big & ~near_first
        else:
            e[:, :-1] |= big & near_first
            e[:, 1:] |= big & ~near_first
    return e & np.isfinite(depth)


def haze_density(photo_rgb: np.ndarray, patch: int = 1) -> np.ndarray:
    """(H, W) the photo's dark channel (linear light): in haze it grows with distance
    (``A (1 - t)``, the dark channel prior), whatever the colours of the scene.  Per pixel
    (``patch`` 1) by default: the prior's 15 px minimum filter moves the skyline up by half
    its size, which biases the orientation (measured: 0.015 rad of pitch with 7 px)."""
    from tasks.core.haze import dark_channel

    lin = (np.asarray(photo_rgb, np.float64) / 255.0) ** 2.2
    return dark_channel(lin, patch)


def model_haze(depth: np.ndarray) -> np.ndarray:
    """(H, W) ``1 - exp(-beta d)`` of a depth map (1 for the sky), beta = 1 / median depth:
    what :func:`haze_density` should look like, up to an affine change of intensity."""
    fin = np.isfinite(depth)
    beta = 1.0 / max(float(np.median(depth[fin])), 1e-9) if fin.any() else 1.0
    return np.where(fin, 1.0 - np.exp(-beta * np.where(fin, depth, 0.0)), 1.0)


def refine_orientation(depth, K, pose, photo_rgb, p) -> tuple[np.ndarray, list]:
    """The orientation under which the model agrees with the photo (step 2 of the module
    doc): ``(cam_from_world, [cost before, cost after])``.

    Cost of yaw / pitch / roll offsets x: the rendered image maps to the rotated view by
    the homography ``K R(x) R0^T K^-1`` (exact for a camera turning about its centre); over
    a grid of the rendered pixels, ``1 - NCC`` between the photo's haze density
    (:func:`haze_density`, sampled at the mapped pixels) and the model's
    (:func:`model_haze`), plus the mean truncated distance (``edge_cap_px``) of the model's
    depth edges to the photo's edges over ``edge_cap_px``.  Nelder-Mead, on blurred maps
    first, then sharp ones; offsets within ``max_angle_rad``.
    """
    import cv2
    from scipy.optimize import minimize

    h, w = depth.shape
    cap = float(p["edge_cap_px"])
    edges = photo_edges(photo_rgb)
    dist = np.minimum(cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5), cap)
    dens = haze_density(photo_rgb)
    ys, xs = np.nonzero(depth_edges(depth, float(p["depth_edge_log"])))
    gy, gx = np.mgrid[0:h:2, 0:w:2]
    target = model_haze(depth)[gy, gx].ravel()
    target = (target - target.mean()) / max(target.std(), 1e-9)
    grid = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], 0).astype(np.float64)
    epts = np.stack([xs, ys, np.ones_like(xs)], 0).astype(np.float64)
    ew = np.minimum(depth[ys, xs] / float(p["edge_weight_depth_m"]), 1.0)
    ew = ew / max(ew.sum(), 1e-9)
    Kinv = np.linalg.inv(K)
    R0 = pose[:, :3]
    ypr0 = np.array(ypr_from_cam(pose))
    C = camera_center(pose)
    lim = float(p["max_angle_rad"])

    def sample(img, pts, H, fill):
        q = H @ pts
        n = q.shape[1]
        rows = -(-n // 256)  # remap's maps are images: at most 32767 columns
        u = np.full(rows * 256, -1e6, np.float32)
        v = np.full(rows * 256, -1e6, np.float32)
        u[:n], v[:n] = q[0] / q[2], q[1] / q[2]
        out = cv2.remap(img.astype(np.float32), u.reshape(rows, 256), v.reshape(rows, 256),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=fill)  # fmt: skip
        return out.ravel()[:n].astype(np.float64)

    def cost(x, dmap, dimg):
        x = np.clip(x, -lim, lim)
        H = K @ cam_from_ypr(C, *(ypr0 + x))[:, :3] @ R0.T @ Kinv
        s = sample(dimg, grid, H, float("nan"))
        ok = np.isfinite(s)
        if ok.sum() < 50:
            return 2.0
        a, b = s[ok], target[ok]
        a = (a - a.mean()) / max(a.std(), 1e-9)
        ncc = float(np.mean(a * b))  # b: the model haze, standardised over the grid
        e = float(sample(dmap, epts, H, cap) @ ew) / cap if len(xs) else 0.0
        return (1.0 - ncc) + e

    blurred = (cv2.GaussianBlur(dist, (0, 0), 3.0), cv2.GaussianBlur(dens, (0, 0), 3.0))
    before = cost(np.zeros(3), dist, dens)
    # yaw and pitch on a grid first (the skyline's shape pins yaw only weakly: Nelder-Mead
    # alone stayed at the given yaw in some trials), then all three by Nelder-Mead
    span = np.linspace(-0.6 * lim, 0.6 * lim, 13)
    grid_costs = [(cost(np.array([a, b, 0.0]), *blurred), a, b) for a in span for b in span]
    _, a0, b0 = min(grid_costs)
    best = np.array([a0, b0, 0.0])
    for (dmap, dimg), step in ((blurred, 0.01), ((dist, dens), 0.004)):
        res = minimize(
            cost,
            best,
            args=(dmap, dimg),
            method="Nelder-Mead",
            options={"initial_simplex": best + np.vstack([np.zeros(3), np.eye(3) * step]),
                     "xatol": 1e-5, "fatol": 1e-5, "maxiter": 400},
        )  # fmt: skip
        best = np.clip(res.x, -lim, lim)
    after = cost(best, dist, dens)
    if after >= before:
        return pose, [before, before]
    return cam_from_ypr(C, *(ypr0 + best)), [before, after]


def warp_to_photo(depth: np.ndarray, photo_rgb: np.ndarray, p) -> np.ndarray:
    """Step 3 of the module doc: the photo's sky, the model's missing ground filled from
    below, log-depth guided-filtered by the photo within ``guided_radius`` of a depth edge
    (a jump of ``depth_edge_log``), bounded there by the depths on either side."""
    import cv2

    from tasks.core.haze import guided_filter

    sky = sky_mask(photo_rgb)
    d = np.array(depth, np.float64)
    ground = ~sky
    # ground the model leaves as sky: the depth just below (columns filled upwards)
    miss = ground & ~np.isfinite(d)
    if miss.any():
        h, w = d.shape
        filled = d.copy()
        for r in range(h - 2, -1, -1):
            row = miss[r]
            filled[r, row] = filled[r + 1, row]
        left = ~np.isfinite(filled) & ground
        if left.any():  # a column without any ground below: the farthest ground depth
            finite = filled[np.isfinite(filled)]
            filled[left] = finite.max() if finite.size else 1.0
        d = filled
    d[sky] = np.inf
    fin = np.isfinite(d)
    if fin.any():
        r = int(p["guided_radius"])
        ld = np.where(fin, np.log(np.where(fin, d, 1.0)), np.log(d[fin].max()))
        sm = guided_filter(grey01(photo_rgb), ld, r, float(p["guided_eps"]))
        # only within the filter's reach of a depth edge: elsewhere the model's smooth
        # relief is what the photo shows, and averaging it would only pull the far ridges
        # nearer (the farthest depth 1-3 % short, measured; E_absr normalised by it rose)
        k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        ld32 = ld.astype(np.float32)
        lo, hi = cv2.erode(ld32, k), cv2.dilate(ld32, k)
        edge = (hi - lo) > float(p["depth_edge_log"])
        d = np.where(fin & edge, np.exp(np.clip(sm, lo, hi)), d)
    return d


def terrain_depth(
    terrain: TerrainModel, K, pose, photo: ImageArtifact, p, caster: RayCaster | None = None
) -> TerrainDepth:
    """Steps 1-3 of the module doc for one view."""
    K = np.asarray(K, np.float64)
    pose = np.asarray(pose, np.float64)
    if caster is None:
        caster = RayCaster(*terrain_mesh(terrain))
    rgb = np.asarray(photo.rgb)
    h, w = rgb.shape[:2]
    unaligned = render_depth(caster, K, pose, w, h)
    cost = [float("nan"), float("nan")]
    refined = pose
    depth = unaligned
    if p["align"]:
        refined, cost = refine_orientation(unaligned, K, pose, rgb, p)
        depth = render_depth(caster, K, refined, w, h)
        depth = warp_to_photo(depth, rgb, p)
    return TerrainDepth(
        name=photo.name,
        depth_z_m=depth.astype(np.float32),
        unaligned_z_m=unaligned.astype(np.float32),
        cam_from_world=refined,
        given_cam_from_world=pose,
        edge_cost_px=cost,
    )


def e_absr(depth: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(absolute, normalised) E_absr = mean |d - d*| / d* over the finite true pixels; a
    predicted inf there counts as the largest finite prediction (normalised: each map
    divided by its maximum over those pixels)."""
    t = np.asarray(truth, np.float64)
    m = np.isfinite(t) & (t > 0)
    d = np.asarray(depth, np.float64)[m]
    fin = np.isfinite(d)
    if not fin.any():
        return float("inf"), float("inf")
    d = np.where(fin, d, d[fin].max())
    tt = t[m]
    absolute = float(np.mean(np.abs(d - tt) / tt))
    dn, tn = d / d.max(), tt / tt.max()
    return absolute, float(np.mean(np.abs(dn - tn) / tn))


def dark_channel_depth(photo_rgb: np.ndarray, beta: float) -> np.ndarray:
    """The baseline: depth from the dark channel prior's transmission, ``-ln t / beta``."""
    from tasks.core.haze import dehaze_dark_channel, depth_from_transmission

    lin = (np.asarray(photo_rgb, np.float64) / 255.0) ** 2.2
    _, t, _ = dehaze_dark_channel(lin)
    return depth_from_transmission(t, beta)


def evaluate_view(terrain, caster, K, true_pose, truth, photo: ImageArtifact, p, n_trials, rng):
    """E_absr of the unaligned, aligned and dark-channel depths over ``n_trials`` pose
    distortions of the true pose, and the orientation errors (rad) before and after."""
    from tasks.core.haze import beta_from_depth

    rows = []
    ypr = np.array(ypr_from_cam(true_pose))
    C = camera_center(true_pose)
    for _ in range(n_trials):
        given = cam_from_ypr(C, *(ypr + rng.normal(0.0, float(p["trial_sigma_rad"]), 3)))
        out = terrain_depth(terrain, K, given, photo, p, caster)
        ua, un = e_absr(out.unaligned_z_m, truth)
        aa, an = e_absr(out.depth_z_m, truth)
        err0 = np.radians(rotation_angle_deg(given[:, :3] @ true_pose[:, :3].T))
        err1 = np.radians(rotation_angle_deg(out.cam_from_world[:, :3] @ true_pose[:, :3].T))
        rows.append((ua, un, aa, an, err0, err1))
    beta = beta_from_depth(out.unaligned_z_m)  # its finite depths
    da, dn = e_absr(dark_channel_depth(photo.rgb, beta), truth)
    return np.asarray(rows), (da, dn)


@task("terrain.depth", version=VERSION["depth"], reads=DEPTH_KEYS)
def _depth_task(params, terrain: TerrainModel, image: ImageArtifact, meta) -> TerrainDepth:
    i = list(meta.names).index(image.name)
    if not image.ok:
        raise InputError(f"terrain: view {image.name} has no usable photo ({image.problem})")
    return terrain_depth(terrain, meta.K[i], meta.cam_from_world[i], image, params)


@task("terrain.metrics", version=VERSION["metrics"], reads=EVAL_KEYS)
def _metrics_task(params, terrain, depths: list, images: list, renders: list) -> Metrics:
    caster = RayCaster(*terrain_mesh(terrain))
    rng = np.random.default_rng(int(params["seed"]))
    per_view = max(int(np.ceil(int(params["trials"]) / max(len(renders), 1))), 1)
    v: dict = {}
    trials, dcp = [], []
    for d, im, gt in zip(depths, images, renders):
        truth = np.asarray(gt.depth_z_m, np.float64)
        a, an = e_absr(d.depth_z_m, truth)
        ua, un = e_absr(d.unaligned_z_m, truth)
        v[f"terrain.{d.name}.e_absr"], v[f"terrain.{d.name}.e_absr_norm"] = a, an
        v[f"terrain.{d.name}.unaligned.e_absr"] = ua
        v[f"terrain.{d.name}.unaligned.e_absr_norm"] = un
        rows, dc = evaluate_view(
            terrain, caster, gt.K, np.asarray(gt.cam_from_world), truth, im, params,
            per_view, rng,
        )  # fmt: skip
        trials.append(rows)
        dcp.append(dc)
    rows = np.vstack(trials)
    v.update(
        {
            "terrain.trials": int(len(rows)),
            "terrain.unaligned.e_absr": float(rows[:, 0].mean()),
            "terrain.unaligned.e_absr_norm": float(rows[:, 1].mean()),
            "terrain.e_absr": float(rows[:, 2].mean()),
            "terrain.e_absr_norm": float(rows[:, 3].mean()),
            "terrain.unaligned.rotation_error_rad": float(rows[:, 4].mean()),
            "terrain.rotation_error_rad": float(rows[:, 5].mean()),
            "terrain.dcp.e_absr": float(np.mean([d[0] for d in dcp])),
            "terrain.dcp.e_absr_norm": float(np.mean([d[1] for d in dcp])),
        }
    )
    log.info(
        "terrain: %d trials, E_absr normalised %.3f aligned / %.3f unaligned / %.3f dark "
        "channel; rotation error %.4f rad after, %.4f before",
        len(rows), v["terrain.e_absr_norm"], v["terrain.unaligned.e_absr_norm"],
        v["terrain.dcp.e_absr_norm"], v["terrain.rotation_error_rad"],
        v["terrain.unaligned.rotation_error_rad"],
    )  # fmt: skip
    return Metrics(values=v)


def export_depth(d: TerrainDepth, run_dir) -> dict:
    """``terrain/<view>.png``: model depth at the given pose | aligned depth (log colour)."""
    from pathlib import Path

    import cv2

    from tasks.core.image import depth_picture

    out = Path(run_dir) / "terrain"
    out.mkdir(parents=True, exist_ok=True)
    pics = [depth_picture(z)[..., ::-1] for z in (d.unaligned_z_m, d.depth_z_m)]  # BGR
    path = out / f"{d.name}.png"
    cv2.imwrite(str(path), np.hstack(pics))
    return {f"terrain_{d.name}": f"terrain/{d.name}.png"}


TerrainConfig = schema("TerrainConfig", "tasks.dense.terrain:plan_dem", DEFAULT_PARAMS)
CONFIGS = {("terrain", "dem"): TerrainConfig}


def plan_dem(cfg: dict, g):
    """One ``terrain.depth`` task per view; ``terrain.metrics`` on scenes with ground truth."""
    from tasks.core.outputs import TerrainOutput

    ds = g.stage("dataset")
    if ds.terrain is None:
        raise InputError(
            "terrain=dem needs an elevation model: dataset=outdoor (built in) or a dataset "
            "that gives one"
        )
    ing = g.stage("ingest")
    depth = g.map(
        _depth_task,
        {
            n: {
                "inputs": {"terrain": ds.terrain, "image": im, "meta": ing.meta},
                "describes": f"terrain depth of {n}",
            }
            for n, im in ing.images.items()
        },
        exports=export_depth,
    )
    metrics = None
    if ds.ground_truth and ds.renders:
        names = [n for n in depth if n in ds.renders]
        metrics = g.task(
            _metrics_task,
            inputs={
                "terrain": ds.terrain,
                "depths": [depth[n] for n in names],
                "images": [ing.images[n] for n in names],
                "renders": [ds.renders[n] for n in names],
            },
            exports=export_metrics,
            describes=f"terrain depth of {len(names)} views against the truth",
        )
    return TerrainOutput(depth=depth, metrics=metrics)
