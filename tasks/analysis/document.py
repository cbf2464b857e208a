"""The measure stage's result: the measurements document (``measurements.json``), the
segmentation picture and the closed object meshes, and their exports."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact, empty
from tasks.analysis.dimensions import DIMENSIONS
from tasks.io.ply import write_ply


@dataclass
class Measurements(Artifact, stored_as="measurements"):
    """``measure.objects``: the JSON document of measurements.json and the segmentation.

    ``document``: see :func:`tasks.analysis.measure.measure_mesh`.  For the picture:
    ``plot_xy`` (P, 2) vertices in the scene frame (model units), ``plot_label`` (P,) object
    index, -1 planes / structure, -2 not kept.  The closed meshes: ``obj_vertices`` (sum V, 3)
    model frame, ``obj_faces`` (sum F, 3) indices local to each object, ``obj_v_offsets`` /
    ``obj_f_offsets`` (K + 1,).
    """

    document: dict = field(default_factory=dict)
    plot_xy: np.ndarray = empty(0, 2, dtype=np.float32)
    plot_label: np.ndarray = empty(0, dtype=np.int16)
    obj_vertices: np.ndarray = empty(0, 3)
    obj_faces: np.ndarray = empty(0, 3, dtype=np.int32)
    obj_v_offsets: np.ndarray = empty(1, dtype=np.int64)
    obj_f_offsets: np.ndarray = empty(1, dtype=np.int64)


def rounded(x, nd=6):
    """``x`` (a number, an array or a list) to ``nd`` significant digits; None for NaN / inf."""
    if x is None:
        return None
    if isinstance(x, (list, tuple, np.ndarray)):
        return [rounded(v, nd) for v in np.asarray(x).tolist()]
    v = float(x)
    return float(f"{v:.{nd}g}") if math.isfinite(v) else None


def public(doc: dict) -> dict:
    """The document without its private keys (``_gt_axes``, ...): what measurements.json holds."""

    def clean(x):
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items() if not str(k).startswith("_")}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    return clean(doc)


def object_entry(
    o: dict,
    info: dict,
    closed: dict,
    meas: dict,
    alt: dict,
    sigma: float,
    s: float,
    us: float,
    base: str,
) -> dict:
    """One object of the document, in the document's units.

    ``o``: its name (and ground-truth match); ``info``: its segmentation (support plane,
    vertices); ``closed``: :func:`~tasks.analysis.closing.close_object`; ``meas``:
    :func:`~tasks.analysis.dimensions.measure_closed`; ``alt``: area / volume of the other
    closure (for the uncertainty, {} when none); ``sigma``: surface noise (model units);
    ``s``: metres per model unit (1 without a scale) and ``us`` its relative uncertainty;
    ``base``: the closure of the base (``measure.base``).
    """
    dims = {k: meas[k] * s for k in DIMENSIONS}
    sig = sigma * s
    u_dim = {k: math.hypot(math.sqrt(2.0) * sig, us * v) for k, v in dims.items()}
    area = meas["area"] * s**2
    vol = meas["volume"] * s**3 if meas["volume"] is not None else None
    d_area = abs(alt["area"] - meas["area"]) * s**2 if alt else 0.0
    u_area = math.hypot(2 * us * area, d_area)
    u_vol = None
    if vol is not None:
        d_vol = abs(alt["volume"] - meas["volume"]) * s**3 if alt else 0.0
        u_vol = math.sqrt((area * sig) ** 2 + (3 * us * vol) ** 2 + d_vol**2)
    entry = {
        "name": o["name"],
        **({"gt_name": o["gt_name"]} if "gt_name" in o else {}),
        "support_plane": info["support"],
        "vertices": int(info["n_vertices"]),
        "dimensions": {k: rounded(v) for k, v in dims.items()},
        "max_extents": rounded(np.asarray(meas["max_extents"]) * s),
        "axes_model": {
            "length": rounded(meas["axis_long"]),
            "width": rounded(meas["axis_short"]),
            "height": rounded(meas["up"]),
        },
        "aabb_scene": rounded(np.asarray(meas["aabb_scene"]) * s),
        "aabb_model": rounded(np.asarray(meas["aabb_model"]) * s),
        "area": rounded(area),
        "volume": rounded(vol),
        "volume_problem": meas["volume_problem"],
        "volume_method": meas.get("volume_method", "divergence theorem on the closed mesh"),
        "centroid_model": rounded(meas["centroid"]),
        "uncertainty": {
            **{k: rounded(v) for k, v in u_dim.items()},
            "area": rounded(u_area),
            "volume": rounded(u_vol),
        },
        "closing": {
            "base": base if info["support"] is not None else None,
            "cut_height": rounded(closed["cut_height"] * s),
            "taper": rounded(closed["taper"]),
            "holes_filled": closed["holes_filled"],
            "holes_left_perimeters": [rounded(x * s) for x in closed["holes_left"]],
            "topology": meas["topology"],
            "notes": closed["notes"],
        },
    }
    if "_gt_axes" in o:
        entry["_gt_axes"] = o["_gt_axes"]
    return entry


def planes_entries(planes: list[dict], s: float) -> list[dict]:
    """The document's ``planes``: kind, normal and offset (model frame), inliers, noise (in
    the document's units, ``s`` metres per model unit), front share, objects standing."""
    return [
        {
            "index": k,
            "kind": pl["kind"],
            "normal_model": rounded(pl["normal"]),
            "offset_model": rounded(pl["d"]),
            "inliers": pl["n_inliers"],
            "noise": rounded(pl["sigma"] * s),
            "front_share": rounded(pl["front_share"], 3),
            "objects_standing": pl["n_standing"],
        }
        for k, pl in enumerate(planes)
    ]


def draw_objects(meas: Measurements, path: Path) -> None:
    """Top view of the segmented scene (matplotlib): grey planes, coloured labelled objects."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    doc = meas.document
    xy, lab = np.asarray(meas.plot_xy, np.float64), np.asarray(meas.plot_label)
    s = doc.get("scale", {}).get("metres_per_model_unit") if doc.get("metric") else None
    xy = xy * (s or 1.0)
    fig, ax = plt.subplots(figsize=(9, 7), dpi=110)
    for value, colour, size in ((-2, "#dddddd", 0.3), (-1, "#9a9a9a", 0.3)):
        sel = lab == value
        ax.scatter(xy[sel, 0], xy[sel, 1], s=size, c=colour, linewidths=0, rasterized=True)
    cmap = plt.get_cmap("tab10")
    units = doc.get("units", "")
    short = "m" if units == "m" else "u"
    for k, o in enumerate(doc.get("objects", [])):
        sel = lab == k
        if not sel.any():
            continue
        ax.scatter(xy[sel, 0], xy[sel, 1], s=0.6, color=cmap(k % 10), linewidths=0, rasterized=True)
        c = xy[sel].mean(0)
        dims = o["dimensions"]
        text = (
            o.get("gt_name", o["name"])
            + "\n"
            + " x ".join(f"{dims[d]:.3g}" for d in DIMENSIONS)
            + f" {short}"
        )
        if o.get("volume") is not None:
            text += f"\nV {o['volume']:.3g} {short}³"
        ax.annotate(
            text,
            c,
            ha="center",
            va="center",
            fontsize=8,
            bbox={"boxstyle": "round", "fc": "white", "alpha": 0.8},
        )
    ax.set_aspect("equal")
    ax.set_title(
        f"measure: {len(doc.get('objects', []))} objects, units: {units}"
        + (f" ({doc['scale']['source']})" if doc.get("metric") else "")
        + "\ntop view along the support plane's normal (grey: planes, light: other)",
        fontsize=9,
    )
    ax.set_xlabel(f"scene x ({'m' if units == 'm' else 'model units'})")
    ax.set_ylabel(f"scene y ({'m' if units == 'm' else 'model units'})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def export_measurements(meas: Measurements, run_dir: Path) -> dict:
    """``measurements.json`` (the document without its private ``_`` keys),
    ``measure/objects.png`` and ``measure/<object>.ply`` (each closed mesh, model frame)."""
    run_dir = Path(run_dir)
    doc = public(meas.document)
    tmp = run_dir / "measurements.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=False))
    tmp.replace(run_dir / "measurements.json")
    out = {"measurements": "measurements.json"}
    draw_objects(meas, run_dir / "measure" / "objects.png")
    out["measure_picture"] = "measure/objects.png"
    vo, fo = np.asarray(meas.obj_v_offsets), np.asarray(meas.obj_f_offsets)
    for k, o in enumerate(doc.get("objects", [])):
        name = o.get("gt_name", o["name"])
        write_ply(
            run_dir / "measure" / f"{name}.ply",
            meas.obj_vertices[vo[k] : vo[k + 1]],
            faces=meas.obj_faces[fo[k] : fo[k + 1]],
        )
    return out
