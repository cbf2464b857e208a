"""The run report: ``report.html`` in the run folder, and in the sweep folder of a multirun.

Reads only what a run leaves: its manifest (``run.json``: tasks, exports, the stage that
exported each, config, the failure paragraph of a failed run), ``metrics.json`` and the
exported files.  It knows no stage: every exported JSON document (``measurements.json``, the
ground truth's ``objects.json``) is shown as tables under its export name, every exported
picture (``.png``, ``.jpg``, ``.gif``, ``.svg``, ``.webp``; also those inside an exported
folder) is shown under the stage that exported it, every other export is listed as a link.

The first screen (1400 x 900) shows the result before any table: a title line (status,
experiment, run folder), the failure paragraph of a failed run, the run's model in a 3D viewer
(:mod:`pipeline.viewer`: the textured mesh, else the vertex-coloured or plain mesh, else the
point cloud) beside the headline figures in words and units (:func:`headline`: views
registered, points, faces, texture, held-out PSNR / SSIM, scale and its source, time, and the
measured objects with their dimensions, area and volume in readable units), then a strip of
the main pictures (:func:`main_pictures`).  Below: the sweep (when the run is a job of a
Hydra multirun), every picture by stage, then folded (``<details>``): the metrics (grouped by
the prefix of their dotted names), the exported JSON documents (measurements), the exported
files, the tasks (per stage, then each task with status, seconds and key) and the
configuration (the run's facts and the YAML).

Pictures are referenced by relative URLs, not embedded as ``data:`` URIs: they are files of
the run folder already, so the page stays a few tens of kB instead of duplicating every
picture (a run exports megabytes of them), and a picture a stage rewrites is what the page
shows.  The page needs its folder beside it, which is how a run folder is kept and copied.
No external CSS, JavaScript or fonts: the page reads the same offline; the viewer's script
and data are files of ``report_files/`` (``viewer.js``, ``model.js``), loaded by
``<script src>`` (which a browser allows from ``file://``, unlike ``fetch()``).

Sweeps: a run folder whose parent holds ``multirun.yaml`` is a job of a Hydra multirun
(``outputs/sweeps/<time>/<job num>/``).  The swept parameters are the sweep overrides of
``multirun.yaml`` (``hydra.overrides.task``, parsed by Hydra's own override parser); each job's
values come from its ``.hydra/overrides.yaml``.  Every numeric metric that differs between the
jobs finished so far is plotted against the first swept parameter (one line per combination
of the others), with matplotlib, into ``report_files/`` of the run folder (for its own report)
and of the sweep folder, whose ``report.html`` lists the jobs, the plots and every metric.
"""

from __future__ import annotations

import html
import io
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import numpy as np
from PIL import Image

from pipeline import viewer as viewer_pkg

log = logging.getLogger(__name__)

REPORT = "report.html"
FILES_DIR = "report_files"  # the report's own pictures (sweep plots)
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".gif", ".svg", ".webp"}
MAX_FOLDER_PICTURES = 48  # pictures shown from one exported folder
PLOTS_PER_FIGURE = 16  # metric panels per sweep figure


# ------------------------------------------------------------------------------------------
# Reading a run folder
# ------------------------------------------------------------------------------------------


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("report: cannot read %s (%s)", path, exc)
        return None


def _is_number(v) -> bool:
    return isinstance(v, int | float)  # bool included: a flag metric is 0 / 1


def _fmt(v) -> str:
    """A number for a table: integers as they are, floats to 4 significant digits."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:.0f}" if 1e4 <= abs(v) < 1e6 else f"{v:.4g}"
    if v is None:
        return ""
    if isinstance(v, list | tuple):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, dict):
        return json.dumps(v, default=str)
    return str(v)


def _esc(v) -> str:
    return html.escape(str(v), quote=True)


def _url(rel: str | Path) -> str:
    """A relative URL (percent-encoded, '/'-separated) for an attribute value."""
    return _esc(quote(Path(rel).as_posix(), safe="/"))


def _inside(root: Path, rel: str) -> Path | None:
    """``root / rel`` when it exists and stays inside ``root``; else None."""
    try:
        path = (root / rel).resolve()
        path.relative_to(root.resolve())
    except (ValueError, OSError):
        return None
    return path if path.exists() else None


def _image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) in pixels of a raster picture, or None (SVG, unreadable)."""
    if path.suffix.lower() == ".svg":
        return None
    try:
        with Image.open(path) as im:
            return im.size
    except Exception:  # a broken picture is shown as such; the report must not fail on it
        return None


@dataclass
class Picture:
    name: str  # export name, or the file name inside an exported folder
    rel: str  # path relative to the page's folder of what the page shows
    size: tuple[int, int] | None = None
    link: str | None = None  # the exported file, when the page shows a preview of it
    note: str = ""


def _picture(run_dir: Path, name: str, path: Path, rel: str) -> Picture:
    """A picture of an exported image file; a data image gets a colour preview.

    A one-channel 16-bit or float image (depth in mm, disparities) is data: a browser shows
    it nearly black.  The page shows a colour preview instead (``report_files/data/``, turbo
    colour map over the 1st-99th percentile of the non-zero values, zero in black) and links
    the original file.
    """
    size = _image_size(path)
    try:
        with Image.open(path) as im:
            mode = im.mode
            if mode not in ("I;16", "I;16B", "I;16L", "I", "F"):
                return Picture(name, rel, size)
            values = np.asarray(im, dtype=np.float64)
    except Exception:  # unreadable here: let the browser try the file itself
        return Picture(name, rel, size)
    from matplotlib import colormaps

    valid = np.isfinite(values) & (values != 0)
    lo, hi = np.percentile(values[valid], [1, 99]) if valid.any() else (0.0, 1.0)
    t = np.clip((values - lo) / ((hi - lo) or 1.0), 0.0, 1.0)
    rgb = (colormaps["turbo"](t)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = 0
    flat = Path(rel).with_suffix("").as_posix().replace("/", "__")
    preview = Path(FILES_DIR) / "data" / f"{flat}.png"
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    _write_bytes(run_dir / preview, buf.getvalue())
    note = (
        f"{mode} values {_fmt(float(lo))} (blue) to {_fmt(float(hi))} (red), 0 black"
        if valid.any()
        else f"{mode}, every value is 0"
    )
    return Picture(name, preview.as_posix(), size, link=rel, note=note)


@dataclass
class ExportedFile:
    name: str
    rel: str
    bytes: int | None  # None: a folder
    missing: bool = False


@dataclass
class RunContent:
    """What a report shows of one run folder."""

    run_dir: Path
    manifest: dict
    metrics: dict
    pictures: dict = field(default_factory=dict)  # stage -> [Picture]
    files: list = field(default_factory=list)  # [ExportedFile]
    # every exported JSON document (other than metrics.json) by export name, shown as tables:
    # e.g. "measurements" (measurements.json), "ground_truth"
    tables: dict = field(default_factory=dict)


def _stage_of(manifest: dict, name: str) -> str:
    stages = manifest.get("export_stages") or {}
    if name in ("metrics", "report"):
        return "run"
    # A run.json written before exports recorded their stage: one group.
    return stages.get(name) or "exports"


def read_run(run_dir: Path, manifest: dict | None = None) -> RunContent:
    """The manifest (given, or ``run.json``), metrics and exports of a run folder."""
    run_dir = Path(run_dir).resolve()  # outputs/latest: name the run folder itself
    if manifest is None:
        manifest = _read_json(run_dir / "run.json")
        if manifest is None:
            raise FileNotFoundError(f"{run_dir / 'run.json'}: no run manifest to report on")
    metrics = _read_json(run_dir / "metrics.json") or {}
    content = RunContent(run_dir=run_dir, manifest=manifest, metrics=metrics)
    seen: set[Path] = set()
    for name, rel in (manifest.get("exports") or {}).items():
        if name == "report":
            continue
        rel = str(rel)
        path = _inside(run_dir, rel)
        stage = _stage_of(manifest, name)
        if path is None:
            content.files.append(ExportedFile(name, rel, None, missing=True))
            continue
        if path.is_dir():
            content.files.append(ExportedFile(name, rel, None))
            images = sorted(
                p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
            )
            for p in images[:MAX_FOLDER_PICTURES]:
                if p not in seen:
                    seen.add(p)
                    sub = p.relative_to(run_dir.resolve()).as_posix()
                    pic = _picture(run_dir, p.relative_to(path).as_posix(), p, sub)
                    content.pictures.setdefault(stage, []).append(pic)
            continue
        if path.suffix.lower() in IMAGE_SUFFIXES:
            if path not in seen:
                seen.add(path)
                pic = _picture(run_dir, name, path, rel)
                content.pictures.setdefault(stage, []).append(pic)
            continue
        content.files.append(ExportedFile(name, rel, path.stat().st_size))
        if path.suffix.lower() == ".json" and name not in ("metrics", "run"):
            data = _read_json(path)
            if data is not None:
                content.tables[name] = data
    return content


# ------------------------------------------------------------------------------------------
# HTML pieces
# ------------------------------------------------------------------------------------------

_CSS = """
:root { --fg: #1d2327; --muted: #5f6b73; --line: #d9dee2; --bg2: #f4f6f8; --accent: #1f5f99; }
* { box-sizing: border-box; }
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, Helvetica, Arial,
       sans-serif; color: var(--fg); margin: 0 auto; max-width: 1400px; padding: 0 24px 48px; }
h1 { font-size: 22px; margin: 22px 0 4px; }
h2 { font-size: 18px; margin: 30px 0 8px; padding-bottom: 4px; border-bottom: 1px solid
     var(--line); }
h3 { font-size: 15px; margin: 18px 0 6px; }
a { color: var(--accent); }
.muted { color: var(--muted); }
nav { margin: 8px 0 4px; }
nav a { margin-right: 14px; }
table { border-collapse: collapse; margin: 4px 0 10px; }
th, td { border-bottom: 1px solid var(--line); padding: 3px 10px 3px 0; text-align: left;
         vertical-align: top; }
th { font-weight: 600; background: var(--bg2); padding-left: 6px; }
td:first-child { padding-left: 6px; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.total td { font-weight: 600; border-top: 2px solid var(--line); }
tr.vary td { font-weight: 600; }
code, pre, td.key { font: 12px/1.4 ui-monospace, SFMono-Regular, Menlo, Consolas, monospace; }
pre { background: var(--bg2); padding: 10px 12px; overflow-x: auto; border-radius: 4px; }
.scroll { overflow-x: auto; }
.groups { display: flex; flex-wrap: wrap; gap: 4px 36px; align-items: flex-start; }
.cards { display: grid; grid-template-columns: repeat(auto-fill, minmax(300px, 1fr));
         gap: 14px; }
figure { margin: 0; background: var(--bg2); border-radius: 4px; padding: 6px; }
figure.wide { grid-column: 1 / -1; }
figure.big { grid-column: span 2; }
figure img { display: block; max-width: 100%; height: auto; margin: 0 auto;
             image-rendering: auto; }
figcaption { font-size: 12px; color: var(--muted); margin-top: 4px; word-break: break-all; }
.badge { display: inline-block; padding: 0 7px; border-radius: 9px; font-size: 12px; }
.computed { background: #dbeedd; color: #1f5d27; }
.cached { background: #e3ebf5; color: #1f4f80; }
.waited { background: #efe7f7; color: #553a7a; }
.failed { background: #f6d6d6; color: #8a1c1c; }
.notrun, .running { background: #eeeeee; color: #555; }
.finished { background: #dbeedd; color: #1f5d27; }
.error { border-left: 4px solid #b3261e; background: #fbeaea; padding: 8px 14px;
         white-space: pre-wrap; }
details summary { cursor: pointer; color: var(--accent); margin: 6px 0; }
header h1 { margin: 16px 0 2px; }
header .sub { margin: 0 0 12px; color: var(--muted); font-size: 13px; }
header .sub code { font-size: 12px; }
section > details > summary { list-style: none; margin: 0; }
section > details > summary::-webkit-details-marker { display: none; }
section > details > summary h2 { color: var(--fg); }
section > details > summary h2::before { content: "\25B8"; display: inline-block; width: 18px;
  color: var(--accent); }
section > details[open] > summary h2::before { content: "\25BE"; }
section > details > summary h2 .muted { font-size: 13px; font-weight: 400; }
.hero { display: grid; grid-template-columns: minmax(0, 1fr) 470px; gap: 20px;
        align-items: start; }
.hero.single { grid-template-columns: minmax(0, 1fr); }
.viewer { position: relative; background: #212529; border-radius: 6px; overflow: hidden; }
.viewer canvas { display: block; width: 100%; height: 520px; cursor: grab;
                 touch-action: none; }
.viewer canvas:active { cursor: grabbing; }
.viewer-status { position: absolute; inset: 0; display: flex; align-items: center;
                 justify-content: center; color: #d7dde2; padding: 20px; text-align: center; }
.viewer-reset { position: absolute; top: 10px; right: 10px; font: 12px system-ui, sans-serif;
                color: #e9edf0; background: rgba(255, 255, 255, 0.12); border: 1px solid
                rgba(255, 255, 255, 0.25); border-radius: 4px; padding: 4px 10px;
                cursor: pointer; }
.viewer-reset:hover { background: rgba(255, 255, 255, 0.22); }
.viewer-note { font-size: 12px; color: var(--muted); margin: 6px 0 0; }
.headline { background: var(--bg2); border-radius: 6px; padding: 12px 16px 8px; }
.headline dl { display: grid; grid-template-columns: max-content minmax(0, 1fr);
               gap: 7px 14px; margin: 0; }
.headline dt { color: var(--muted); }
.headline dd { margin: 0; }
.headline h3 { margin: 14px 0 4px; font-size: 14px; }
.headline table.objects { width: 100%; margin: 0 0 6px; }
.headline table.objects td, .headline table.objects th { padding: 3px 5px; }
.headline table.objects { font-size: 13px; }
.headline table.objects th { background: #e7ebee; }
.headline table.objects td.num, .headline table.objects th { white-space: nowrap; }
.headline td.unc { color: var(--muted); font-size: 12px; padding-left: 0;
                   vertical-align: baseline; }
.headline table.objects td { vertical-align: baseline; }
.strip { display: flex; gap: 12px; margin: 16px 0 4px; overflow-x: auto; }
.strip figure { flex: 0 0 auto; padding: 4px; }
.strip img { height: 160px; width: auto; max-width: none; }
"""


def _page(title: str, body: list[str]) -> str:
    return (
        "<!DOCTYPE html>\n<html lang='en'>\n<head>\n<meta charset='utf-8'>\n"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>\n"
        f"<title>{_esc(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )


def _table(header: list[str], rows: list[list], num: set[int] = frozenset(), cls=None) -> str:
    """An HTML table; cells are escaped unless given as ``("html", markup)``."""

    def cell(tag, i, v, row_cls=None):
        c = ' class="num"' if i in num else ""
        if isinstance(v, tuple) and len(v) == 2 and v[0] == "html":
            return f"<{tag}{c}>{v[1]}</{tag}>"
        return f"<{tag}{c}>{_esc(_fmt(v))}</{tag}>"

    out = ["<div class='scroll'><table>", "<tr>"]
    out += [cell("th", i, h) for i, h in enumerate(header)]
    out.append("</tr>")
    for k, r in enumerate(rows):
        rc = cls[k] if cls else None
        out.append(f"<tr class='{rc}'>" if rc else "<tr>")
        out += [cell("td", i, v) for i, v in enumerate(r)]
        out.append("</tr>")
    out.append("</table></div>")
    return "".join(out)


def _badge(status: str) -> tuple[str, str]:
    cls = status.replace(" ", "")
    return ("html", f"<span class='badge {_esc(cls)}'>{_esc(status)}</span>")


def _figure(pic: Picture, caption: str | None = None) -> str:
    cls = ""
    if pic.size is not None and pic.size[0] > 1.9 * pic.size[1]:
        cls = " class='wide'"  # a strip (side by side comparisons, panels): the whole row
    elif pic.size is not None and pic.size[0] >= 900:
        cls = " class='big'"  # a large figure with text: two cards wide
    dims = f" width='{pic.size[0]}' height='{pic.size[1]}'" if pic.size else ""
    target = pic.link or pic.rel
    cap = caption if caption is not None else f"{pic.name} — {target}"
    if pic.note:
        cap += f" (preview: {pic.note})"
    return (
        f"<figure{cls}><a href='{_url(target)}'>"
        f"<img src='{_url(pic.rel)}' alt='{_esc(pic.name)}'{dims}></a>"
        f"<figcaption>{_esc(cap)}</figcaption></figure>"
    )


def metric_groups(names) -> dict[str, list[str]]:
    """Metric names grouped by their first dotted part; a long group (over 24 names) is
    split further by the second part where that part has 5 names or more
    (``dense.mvs_only.*`` beside ``dense.*``).  Values: the names, sorted."""
    first: dict[str, list[str]] = {}
    for name in sorted(names):
        first.setdefault(name.partition(".")[0], []).append(name)
    groups: dict[str, list[str]] = {}
    for prefix, members in first.items():
        if len(members) <= 24:
            groups[prefix] = members
            continue
        second: dict[str, list[str]] = {}
        for n in members:
            parts = n.split(".")
            second.setdefault(".".join(parts[:2]) if len(parts) >= 3 else prefix, []).append(n)
        for sub, ms in second.items():
            groups.setdefault(sub if len(ms) >= 5 else prefix, []).extend(ms)
    return {g: sorted(ms) for g, ms in sorted(groups.items())}


def _metrics_html(metrics: dict) -> str:
    groups = {
        g: [[n[len(g) + 1 :] or n, metrics[n]] for n in names]
        for g, names in metric_groups(metrics).items()
    }
    parts = ["<div class='groups'>"]
    for prefix, rows in groups.items():
        parts.append(f"<div><h3>{_esc(prefix)}</h3>{_table(['metric', 'value'], rows, {1})}</div>")
    parts.append("</div>")
    return "".join(parts)


def _flatten(d, prefix: str = "") -> dict:
    out: dict = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _json_tables_html(data) -> str:
    """An exported JSON document as tables: top-level scalars, then each collection of
    entries (e.g. measurements.json: one row per object)."""
    if isinstance(data, list):
        data = {"entries": data}
    if not isinstance(data, dict):
        return f"<pre>{_esc(json.dumps(data, indent=2, default=str))}</pre>"
    scalars = [[k, v] for k, v in data.items() if not isinstance(v, dict | list)]
    parts = [_table(["field", "value"], scalars)] if scalars else []
    for k, v in data.items():
        entries = None
        if isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
            entries = [(str(e.get("name", e.get("id", i))), _flatten(e)) for i, e in enumerate(v)]
        elif isinstance(v, dict) and v and all(isinstance(e, dict) for e in v.values()):
            entries = [(str(n), _flatten(e)) for n, e in v.items()]
        if entries is None:
            if isinstance(v, dict):  # one record: its fields
                rows = [[f, x] for f, x in _flatten(v).items()]
                parts.append(f"<h3>{_esc(k)}</h3>" + _table(["field", "value"], rows))
            elif isinstance(v, list):
                parts.append(f"<h3>{_esc(k)}</h3><p>{_esc(_fmt(v))}</p>")
            continue
        # One row per entry, a column per scalar field (nested fields dotted); vectors and
        # other lists only in the JSON under the table.
        cols: list[str] = []
        for _, e in entries:
            cols += [
                c
                for c, x in e.items()
                if c not in cols and c not in ("name", "id") and not isinstance(x, list)
            ]
        cols = [c for c in cols if any(e.get(c) is not None for _, e in entries)]
        rows = [[n, *[e.get(c, "") for c in cols]] for n, e in entries]
        numeric = {i + 1 for i, c in enumerate(cols) if all(_is_number(r[i + 1]) for r in rows)}
        parts.append(f"<h3>{_esc(k)}</h3>" + _table(["name", *cols], rows, numeric))
        parts.append(
            f"<details><summary>{_esc(k)}: every field (JSON)</summary>"
            f"<pre>{_esc(json.dumps(v, indent=1, default=str))}</pre></details>"
        )
    return "".join(parts)


def _tasks_html(tasks: list[dict]) -> str:
    by_stage: dict[str, dict] = {}
    for t in tasks:
        s = by_stage.setdefault(t.get("stage") or "-", {"n": 0, "seconds": 0.0})
        s["n"] += 1
        st = t.get("status", "?")
        s[st] = s.get(st, 0) + 1
        s["seconds"] += float(t.get("seconds") or 0.0)
    statuses = ["computed", "cached", "waited", "failed", "not run"]
    rows = [
        [stage, s["n"], *[s.get(st, 0) for st in statuses], s["seconds"]]
        for stage, s in by_stage.items()
    ]
    tot = [
        "all",
        len(tasks),
        *[sum(s.get(st, 0) for s in by_stage.values()) for st in statuses],
        sum(s["seconds"] for s in by_stage.values()),
    ]
    summary = _table(
        ["stage", "tasks", *statuses, "task seconds"],
        [*rows, tot],
        {1, 2, 3, 4, 5, 6},
        cls=[None] * len(rows) + ["total"],
    )
    detail = _table(
        ["#", "task", "stage", "status", "seconds", "key"],
        [
            [
                i + 1,
                t.get("name", ""),
                t.get("stage", ""),
                _badge(t.get("status", "?")),
                float(t.get("seconds") or 0.0),
                ("html", f"<code>{_esc(t.get('key', ''))}</code>"),
            ]
            for i, t in enumerate(tasks)
        ],
        {0, 4},
    )
    return (
        summary + "<p class='muted'>Task seconds are compute times of the tasks that ran; "
        "tasks run in parallel, so they may add up to more than the run's wall time.</p>"
        f"<details><summary>All {len(tasks)} tasks with status, seconds and cache key"
        f"</summary>{detail}</details>"
    )


def _config_html(config: dict) -> str:
    try:
        import yaml

        text = yaml.safe_dump(config, sort_keys=False, default_flow_style=False, width=100)
    except Exception:  # not plain data after all: JSON with str() fallbacks
        text = json.dumps(config, indent=2, default=str)
    return f"<pre>{_esc(text)}</pre>"


def _file_size(n: int | None) -> str:
    if n is None:
        return "folder"
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return ""


# ------------------------------------------------------------------------------------------
# The run report
# ------------------------------------------------------------------------------------------


# ------------------------------------------------------------------------------------------
# The first screen: the model, the headline figures in words and units, the main pictures
# ------------------------------------------------------------------------------------------


def _count(n) -> str:
    return f"{int(round(n)):,}"


def _duration(seconds: float) -> str:
    s = float(seconds)
    if s < 60:
        return f"{s:.1f} s"
    m, sec = divmod(int(round(s)), 60)
    if m < 60:
        return f"{m} min {sec:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


def _sig(v: float, digits: int = 3) -> str:
    """``v`` to ``digits`` significant digits, without an exponent for everyday sizes."""
    if v == 0 or not math.isfinite(v):
        return _fmt(v)
    decimals = max(0, digits - 1 - int(math.floor(math.log10(abs(v)))))
    return f"{v:,.{decimals}f}" if abs(v) >= 1e-4 else f"{v:.{digits}g}"


# (unit, factor from the SI unit) by quantity: the first whose value is at least 1 (else the
# last); metres give cm below 1 m and mm below 1 cm.
_LENGTH_UNITS = [("m", 1.0), ("cm", 1e-2), ("mm", 1e-3)]
_AREA_UNITS = [("m²", 1.0), ("cm²", 1e-4), ("mm²", 1e-6)]
_VOLUME_UNITS = [("m³", 1.0), ("L", 1e-3), ("cm³", 1e-6), ("mm³", 1e-9)]


def _unit_for(values, units: list) -> tuple[str, float]:
    vals = [abs(v) for v in values if _is_number(v) and math.isfinite(v) and v != 0]
    ref = max(vals) if vals else 1.0
    for name, f in units:
        if ref >= f:
            return name, f
    return units[-1]


def _quantity(values, quantity: str, metric: bool, units: str) -> tuple[list[str], str]:
    """Values as strings in one readable unit for ``quantity`` (length, area, volume), and the
    unit; in arbitrary units the values as they are, the unit named after the model's."""
    if not metric:
        short = {"length": "", "area": "²", "volume": "³"}[quantity]
        return [_sig(v) if _is_number(v) else "" for v in values], f"{units}{short}".strip()
    table = {"length": _LENGTH_UNITS, "area": _AREA_UNITS, "volume": _VOLUME_UNITS}[quantity]
    name, f = _unit_for(values, table)
    return [_sig(v / f) if _is_number(v) else "" for v in values], name


def _first_number(d: dict, *keys) -> float | None:
    for k in keys:
        if _is_number(d.get(k)):
            return float(d[k])
    return None


def _objects(doc: dict) -> list[dict]:
    """The measured objects of a ``measurements.json`` document, each as
    ``{"name", "dims": [..], "dims_unc": [..], "area", "volume", "note"}`` (None where absent).

    Reads what the measure stage writes (``objects``: a list, or a dict by name; per object
    ``dimensions`` {length, width, height} or ``dims_m`` / ``dims``, ``area`` / ``area_m2``,
    ``volume`` / ``volume_m3``, ``uncertainty``) and names an object by its ground-truth match
    (``gt_name``) when there is one."""
    objs = doc.get("objects") if isinstance(doc, dict) else None
    if isinstance(objs, dict):
        objs = [{"name": k, **v} for k, v in objs.items() if isinstance(v, dict)]
    if not isinstance(objs, list):
        return []
    out = []
    for i, o in enumerate(objs):
        if not isinstance(o, dict):
            continue
        dims = o.get("dimensions")
        unc = o.get("uncertainty") if isinstance(o.get("uncertainty"), dict) else {}
        dims_unc = None
        if isinstance(dims, dict):
            keys = [k for k in ("length", "width", "height") if k in dims] or list(dims)
            dims_unc = [unc.get(k) for k in keys]
            dims = [dims[k] for k in keys]
        else:
            dims = o.get("dims_m", o.get("dims"))
        if not (isinstance(dims, list) and all(_is_number(d) for d in dims)):
            dims = None

        name = str(o.get("gt_name") or o.get("name") or f"object {i}")
        note = str(o.get("name")) if o.get("gt_name") and o.get("name") else ""
        out.append(
            {
                "name": name,
                "note": note,
                "dims": dims,
                "dims_unc": dims_unc,
                "area": _first_number(o, "area", "area_m2"),
                "volume": _first_number(o, "volume", "volume_m3"),
                "volume_problem": o.get("volume_problem"),
            }
        )
    return out


def _objects_table(doc: dict) -> str:
    objs = _objects(doc)
    if not objs:
        return ""
    units = str(doc.get("units", "") or "")
    metric = units == "m" or doc.get("metric") is True
    all_dims = [d for o in objs for d in (o["dims"] or [])]
    _, len_unit = _quantity(all_dims, "length", metric, units)
    _, area_unit = _quantity([o["area"] for o in objs], "area", metric, units)
    _, vol_unit = _quantity([o["volume"] for o in objs], "volume", metric, units)
    rows = []
    for o in objs:
        dims, _ = _quantity(o["dims"], "length", metric, units) if o["dims"] else ([], len_unit)
        # every row in the table's units (one unit per column)
        if metric and o["dims"]:
            f = dict(_LENGTH_UNITS)[len_unit]
            dims = [_sig(d / f) for d in o["dims"]]
        area = vol = ""
        if o["area"] is not None:
            area = _sig(o["area"] / dict(_AREA_UNITS)[area_unit]) if metric else _sig(o["area"])
        if o["volume"] is not None:
            vol = _sig(o["volume"] / dict(_VOLUME_UNITS)[vol_unit]) if metric else _sig(o["volume"])
        elif o["volume_problem"]:
            vol = "not closed"
        unc = ""
        if metric and o["dims_unc"] and all(_is_number(u) for u in o["dims_unc"]):
            f = dict(_LENGTH_UNITS)[len_unit]
            unc = f"± {_sig(max(o['dims_unc']) / f, 1)}"
        title = f" title='{_esc(o['note'])}'" if o["note"] else ""
        rows.append(
            f"<tr><td{title}>{_esc(o['name'])}</td><td class='num'>{_esc(' × '.join(dims))}</td>"
            f"<td class='num unc'>{_esc(unc)}</td><td class='num'>{_esc(area)}</td>"
            f"<td class='num'>{_esc(vol)}</td></tr>"
        )
    head = (
        f"<tr><th>object</th><th class='num'>dimensions ({_esc(len_unit)})</th><th></th>"
        f"<th class='num'>area ({_esc(area_unit)})</th>"
        f"<th class='num'>volume ({_esc(vol_unit)})</th></tr>"
    )
    return f"<table class='objects'>{head}{''.join(rows)}</table>"


def headline(content: RunContent, model=None) -> list[tuple[str, str]]:
    """The run's headline figures in words and units: ``[(label, html)]``.

    From the DESIGN's metric names (``sfm.registered_views``, ``dense.points``,
    ``heldout.psnr_db`` ...), ``measurements.json`` (units and scale source) and the manifest
    (time, tasks); a figure the run does not have is left out."""
    m, man = content.metrics, content.manifest
    doc = content.tables.get("measurements") if isinstance(content.tables, dict) else None
    doc = doc if isinstance(doc, dict) else {}

    def num(key):
        v = m.get(key)
        return float(v) if _is_number(v) and math.isfinite(float(v)) else None

    rows: list[tuple[str, str]] = []
    reg, total = num("sfm.registered_views"), num("sfm.total_views")
    if reg is not None:
        text = f"<b>{_count(reg)}</b>" + (f" of {_count(total)}" if total is not None else "")
        text += " registered"
        heldout = {k.split(".")[1] for k in m if k.startswith("heldout.") and k.count(".") == 2}
        if heldout:
            text += f", {len(heldout)} held out"
        rows.append(("Views", text))
    pts = []
    if num("sfm.points") is not None:
        pts.append(f"<b>{_count(num('sfm.points'))}</b> sparse (SfM)")
    if num("dense.points") is not None:
        pts.append(f"<b>{_count(num('dense.points'))}</b> dense")
    if pts:
        rows.append(("Points", ", ".join(pts)))
    faces = num("mesh.faces")
    if faces is None and isinstance(doc.get("mesh"), dict) and _is_number(doc["mesh"].get("faces")):
        faces = float(doc["mesh"]["faces"])
    if faces is None and model is not None and model.faces_total:
        faces = float(model.faces_total)
    if faces is not None:
        text = f"<b>{_count(faces)}</b> faces"
        if num("mesh.vertices") is not None:
            text += f", {_count(num('mesh.vertices'))} vertices"
        if num("mesh.area_m2") is not None:
            vals, unit = _quantity([num("mesh.area_m2")], "area", True, "m")
            text += f", surface {vals[0]}\u00a0{unit}"
        rows.append(("Mesh", text))
    if num("texture.atlas_width") is not None and num("texture.atlas_height") is not None:
        text = (
            f"atlas {_count(num('texture.atlas_width'))} × {_count(num('texture.atlas_height'))} px"
        )
        if num("texture.views_chosen") is not None:
            text += f" from {_count(num('texture.views_chosen'))} views"
        if num("texture.faces_unseen_share") is not None:
            text += f", {100 * num('texture.faces_unseen_share'):.1f}\u00a0% of faces unseen"
        rows.append(("Texture", text))
    psnr = num("heldout.psnr_db")
    if psnr is not None:
        text = f"PSNR <b>{psnr:.2f}\u00a0dB</b>"
        if num("heldout.ssim") is not None:
            text += f", SSIM {num('heldout.ssim'):.3f}"
        if num("heldout.coverage") is not None:
            text += f", {100 * num('heldout.coverage'):.0f}\u00a0% of pixels covered"
        rows.append(("Held-out views", text))
    units = doc.get("units")
    if units:
        scale = doc.get("scale") if isinstance(doc.get("scale"), dict) else {}
        metric = units == "m" or doc.get("metric") is True
        text = "<b>metres</b>" if units == "m" else f"<b>{_esc(units)}</b>"
        source = scale.get("source") if scale else doc.get("scale_source")
        if source:
            text += f", from the {_esc(source)}" if metric else f" ({_esc(source)})"
        rel = scale.get("rel_uncertainty") if scale else None
        if metric and _is_number(rel) and math.isfinite(rel) and rel > 0:
            text += f", ±\u00a0{100 * rel:.2g}\u00a0%"
        if not metric and doc.get("how_to_fix"):
            text += f" <span class='muted'>({_esc(doc['how_to_fix'])})</span>"
        rows.append(("Scale", text))
    if "seconds" in man:
        tasks = man.get("tasks") or []
        n_computed = sum(t.get("status") == "computed" for t in tasks)
        n_cached = sum(t.get("status") == "cached" for t in tasks)
        text = f"<b>{_duration(man['seconds'])}</b>"
        if tasks:
            text += f", {len(tasks)} tasks ({n_computed} computed, {n_cached} cached)"
        rows.append(("Time", text))
    return rows


def _headline_html(content: RunContent, model) -> str:
    rows = headline(content, model)
    doc = content.tables.get("measurements")
    objects = _objects_table(doc) if isinstance(doc, dict) else ""
    if not rows and not objects:
        return ""
    dl = "".join(f"<dt>{_esc(k)}</dt><dd>{v}</dd>" for k, v in rows)
    more = ""
    if objects:
        more = f"<h3>Measured objects</h3>{objects}"
    return f"<div id='headline' class='headline'><dl>{dl}</dl>{more}</div>"


def _viewer_html(model) -> str:
    note = _esc(model.describe())
    return (
        "<div class='viewer-box'><div id='viewer' class='viewer'>"
        "<canvas id='viewer-canvas' aria-label='3D view of the model'></canvas>"
        "<div id='viewer-status' class='viewer-status'>Loading the model…</div>"
        "<button type='button' class='viewer-reset' data-viewer-reset>Reset view</button>"
        "</div>"
        f"<p class='viewer-note'>{note} Drag to turn, wheel to zoom, right-drag or shift-drag "
        "to pan, double-click to reset.</p>"
        f"<script src='{FILES_DIR}/{_esc(viewer_pkg.MODEL_JS)}'></script>"
        f"<script src='{FILES_DIR}/{_esc(viewer_pkg.VIEWER_JS)}'></script></div>"
    )


MAIN_PICTURES = 4


def main_pictures(content: RunContent, model=None) -> list[Picture]:
    """The pictures of the first screen: the first picture of each stage, from the last stage
    that exported pictures backwards, at most :data:`MAIN_PICTURES`; data previews and the
    files of the model the viewer shows (a texture atlas beside its mesh) left out."""
    model_dir = None
    if model is not None and Path(model.source.rel).parent != Path("."):
        model_dir = Path(model.source.rel).parent
    out = []
    for _stage, pics in reversed(list(content.pictures.items())):
        shown = [
            p for p in pics if not p.note and (model_dir is None or Path(p.rel).parent != model_dir)
        ]
        if shown:
            out.append(shown[0])
        if len(out) == MAIN_PICTURES:
            break
    return out


def _strip_html(pics: list[Picture]) -> str:
    if not pics:
        return ""
    parts = ["<div class='strip'>"]
    for p in pics:
        dims = f" width='{p.size[0]}' height='{p.size[1]}'" if p.size else ""
        parts.append(
            f"<figure><a href='{_url(p.link or p.rel)}'><img src='{_url(p.rel)}' "
            f"alt='{_esc(p.name)}'{dims}></a><figcaption>{_esc(p.link or p.rel)}</figcaption>"
            "</figure>"
        )
    parts.append("</div>")
    return "".join(parts)


def _fold(anchor: str, heading: str, markup: str, note: str = "", open_: bool = False) -> str:
    """A section whose content is folded under its heading (``<details>``)."""
    extra = f" <span class='muted'>{_esc(note)}</span>" if note else ""
    return (
        f"<section id='{anchor}'><details{' open' if open_ else ''}><summary><h2>{_esc(heading)}"
        f"{extra}</h2></summary>{markup}</details></section>"
    )


# ------------------------------------------------------------------------------------------
# The run report
# ------------------------------------------------------------------------------------------


def render_run(content: RunContent, sweep_html: str = "", model=None) -> str:
    """The HTML of a run's report (pictures referenced relative to the run folder).

    First screen: the title line, the failure paragraph of a failed run, the model in the 3D
    viewer (``model``: :class:`pipeline.viewer.ViewerModel`, whose ``report_files/model.js``
    and ``viewer.js`` are written beside the page) beside the headline figures, and the main
    pictures.  Below: the sweep, every picture by stage, then folded: the metrics, each
    exported JSON document, the exported files, the tasks, the configuration and the run's
    facts."""
    man = content.manifest
    tasks = man.get("tasks") or []
    config = man.get("config") or {}
    failed = "error" in man
    n_computed = sum(t.get("status") == "computed" for t in tasks)
    n_cached = sum(t.get("status") == "cached" for t in tasks)
    n_waited = sum(t.get("status") == "waited" for t in tasks)
    in_sweep = bool(sweep_html)
    name = content.run_dir.name
    title = f"Run report: {content.run_dir.parent.name + '/' if in_sweep else ''}{name}"
    status = "failed" if failed else "finished"
    written = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    facts = [
        ["status", _badge(status)],
        ["run folder", str(content.run_dir)],
        ["experiment", config.get("experiment", "")],
        ["wall time", f"{man['seconds']:.1f} s" if "seconds" in man else "-"],
        [
            "tasks",
            f"{len(tasks)} ({n_computed} computed, {n_cached} from the cache"
            + (f", {n_waited} computed by another run meanwhile)" if n_waited else ")"),
        ],
        ["cache", (config.get("cache") or {}).get("root", "")],
        ["report written", written],
    ]
    top: list[str] = []
    sub = [_badge(status)[1]]
    if config.get("experiment"):
        sub.append(f"experiment <b>{_esc(config['experiment'])}</b>")
    sub.append(f"<code>{_esc(content.run_dir)}</code>")
    sub.append(_esc(written))
    top.append(f"<header><h1>{_esc(title)}</h1><p class='sub'>{' · '.join(sub)}</p></header>")
    sections: list[tuple[str, str, str]] = []  # (anchor, heading, html) of the nav
    if failed:
        err = f"<div class='error'>{_esc(man['error'])}</div>"
        if (content.run_dir / "error.log").exists():
            err += "<p>The traceback is in <a href='error.log'>error.log</a>.</p>"
        top.append(f"<section id='failure'><h2>The run failed</h2>{err}</section>")
    figures = _headline_html(content, model)
    if model is not None or figures:
        cls = "hero" if model is not None and figures else "hero single"
        top.append(
            f"<section id='result' class='{cls}'>"
            + (_viewer_html(model) if model is not None else "")
            + figures
            + "</section>"
        )
    strip = _strip_html(main_pictures(content, model))
    if strip:
        top.append(strip)
    if sweep_html:
        sections.append(
            ("sweep", "Sweep", f"<section id='sweep'><h2>Sweep</h2>{sweep_html}</section>")
        )
    if content.pictures:
        parts = []
        for stage, pics in content.pictures.items():
            parts.append(f"<h3>{_esc(stage)}</h3><div class='cards'>")
            parts += [_figure(p) for p in pics]
            parts.append("</div>")
        n = sum(len(p) for p in content.pictures.values())
        sections.append(
            (
                "pictures",
                "Pictures",
                _fold("pictures", "Pictures", "".join(parts), f"{n} by stage", open_=True),
            )  # fmt: skip
        )
    if content.metrics:
        sections.append(
            (
                "metrics",
                "Metrics",
                _fold(
                    "metrics",
                    "Metrics",
                    _metrics_html(content.metrics),
                    f"{len(content.metrics)} values",
                ),
            )  # fmt: skip
        )
    for tname, data in content.tables.items():
        heading = tname.replace("_", " ").capitalize()
        rel = dict((f.name, f.rel) for f in content.files).get(tname, "")
        sections.append((tname, heading, _fold(tname, heading, _json_tables_html(data), rel)))
    if content.files:
        rows = []
        for f in content.files:
            link = ("html", f"<a href='{_url(f.rel)}'>{_esc(f.rel)}</a>")
            size = "missing" if f.missing else _file_size(f.bytes)
            rows.append([f.name, _stage_of(man, f.name), link if not f.missing else f.rel, size])
        table = _table(["export", "stage", "path", "size"], rows)
        sections.append(
            (
                "files",
                "Exported files",
                _fold("files", "Exported files", table, f"{len(content.files)}"),
            )  # fmt: skip
        )
    if tasks:
        sections.append(
            ("tasks", "Tasks", _fold("tasks", "Tasks", _tasks_html(tasks), f"{len(tasks)}"))
        )
    facts_html = _facts([f for f in facts if f[1] not in ("", None)])
    sections.append(
        (
            "config",
            "Configuration",
            _fold("config", "Configuration", facts_html + _config_html(config)),
        )  # fmt: skip
    )
    nav = " ".join(f"<a href='#{a}'>{_esc(h)}</a>" for a, h, _ in sections)
    body = [*top, f"<nav>{nav}</nav>", *[markup for _, _, markup in sections]]
    return _page(title, body)


def _facts(rows: list[list]) -> str:
    out = ["<table>"]
    for k, v in rows:
        val = v[1] if isinstance(v, tuple) and v[0] == "html" else _esc(_fmt(v))
        out.append(f"<tr><th>{_esc(k)}</th><td>{val}</td></tr>")
    out.append("</table>")
    return "".join(out)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def _write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def sweep_dir_of(run_dir: Path) -> Path | None:
    """The Hydra multirun folder that ``run_dir`` is a job of (``multirun.yaml`` beside it)."""
    parent = Path(run_dir).resolve().parent
    return parent if (parent / "multirun.yaml").is_file() else None


def write_report(run_dir: Path, manifest: dict | None = None) -> Path:
    """Write ``run_dir/report.html`` (and, for a sweep job, the sweep's report); its path.

    ``manifest`` is the run's ``run.json`` content (read from the folder when None).
    """
    run_dir = Path(run_dir)
    content = read_run(run_dir, manifest)
    sweep_html, sweep, figures = "", None, []
    sweep_dir = sweep_dir_of(run_dir)
    if sweep_dir is not None:
        sweep = read_sweep(sweep_dir, current=(run_dir, content.manifest))
        figures = sweep_figures(sweep)
        for fname, data in figures:
            _write_bytes(run_dir / FILES_DIR / f"sweep_{fname}", data)
        sweep_html = _sweep_section(sweep, figures, run_dir)
    model = None
    try:
        model = viewer_pkg.write_viewer(run_dir, FILES_DIR, content.manifest.get("exports") or {})
    except Exception as exc:  # the page stands without its viewer
        log.warning("report: no 3D viewer (%s: %s)", type(exc).__name__, exc)
    path = run_dir / REPORT
    _write_text(path, render_run(content, sweep_html, model))
    if sweep is not None:  # after the run's page, which the sweep's page links to
        _write_sweep_page(sweep, figures)
    return path


# ------------------------------------------------------------------------------------------
# Sweeps
# ------------------------------------------------------------------------------------------


@dataclass
class Job:
    name: str  # the job folder's name (Hydra's job number)
    run_dir: Path
    status: str  # finished | failed | running
    values: dict  # swept parameter -> value of this job
    metrics: dict  # numeric metrics, plus run.seconds / run.computed_tasks / computed_seconds
    manifest: dict | None = None


@dataclass
class Sweep:
    sweep_dir: Path
    params: list  # swept parameters (override keys), in command-line order
    planned: dict  # parameter -> list of the values asked for (strings), when known
    jobs: list  # [Job], by job number
    expected_jobs: int | None = None


def _parse_overrides(lines: list[str]) -> list:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create().parse_overrides(list(lines))


def _job_values(job_dir: Path) -> dict:
    """{override key: value} of a job's ``.hydra/overrides.yaml`` (values as Hydra parses)."""
    path = job_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return {}
    import yaml

    try:
        lines = yaml.safe_load(path.read_text()) or []
        out = {}
        for o in _parse_overrides([str(x) for x in lines]):
            if not o.is_delete():
                v = o.value()
                out[o.key_or_group] = v if isinstance(v, int | float | str | bool) else str(v)
        return out
    except Exception as exc:  # a hand-edited file: report what can be read
        log.warning("report: cannot parse %s (%s)", path, exc)
        return {}


def _sweep_overrides(sweep_dir: Path) -> tuple[list, dict, int | None]:
    """Swept keys, their planned values and the number of jobs, from ``multirun.yaml``."""
    import yaml

    try:
        cfg = yaml.safe_load((sweep_dir / "multirun.yaml").read_text()) or {}
        task = ((cfg.get("hydra") or {}).get("overrides") or {}).get("task") or []
        overrides = _parse_overrides([str(x) for x in task])
    except Exception as exc:
        log.warning("report: cannot read the sweep of %s (%s)", sweep_dir, exc)
        return [], {}, None
    params, planned = [], {}
    total: int | None = 1
    for o in overrides:
        if o.is_sweep_override():
            params.append(o.key_or_group)
            try:
                planned[o.key_or_group] = list(o.sweep_string_iterator())
                total = None if total is None else total * len(planned[o.key_or_group])
            except Exception:  # e.g. an interval sweep of an optimising sweeper: no count
                total = None
    return params, planned, total


def read_sweep(sweep_dir: Path, current: tuple[Path, dict] | None = None) -> Sweep:
    """The sweep's parameters and its jobs so far (``current``: a run whose manifest is given)."""
    sweep_dir = Path(sweep_dir).resolve()
    params, planned, expected = _sweep_overrides(sweep_dir)
    cur_dir = Path(current[0]).resolve() if current else None
    jobs = []
    for d in sweep_dir.iterdir():
        if not d.is_dir() or not ((d / ".hydra").is_dir() or (d / "run.json").is_file()):
            continue
        man = current[1] if cur_dir is not None and d.resolve() == cur_dir else None
        if man is None:
            man = _read_json(d / "run.json")
        if man is None:
            status = "failed" if (d / "error.log").exists() else "running"
        else:
            status = "failed" if "error" in man else "finished"
        metrics = {}
        if status == "finished":
            raw = _read_json(d / "metrics.json") or {}
            metrics = {k: float(v) for k, v in raw.items() if _is_number(v)}
            tasks = man.get("tasks") or []
            if "seconds" in man:
                metrics["run.seconds"] = float(man["seconds"])
            metrics["run.computed_tasks"] = float(sum(t.get("status") == "computed" for t in tasks))
            # what this job cost itself: a sweep's jobs share the cache, so its wall seconds
            # include waiting and what an earlier job computed is a cache hit here
            metrics["run.computed_seconds"] = float(
                sum(t.get("seconds") or 0.0 for t in tasks if t.get("status") == "computed")
            )
            # what the job costs on an empty cache: every task's own compute seconds, whichever
            # job computed it (the figure to compare configurations by)
            if any("compute_seconds" in t for t in tasks):
                metrics["run.cost_seconds"] = float(
                    sum(t.get("compute_seconds") or 0.0 for t in tasks)
                )
        jobs.append(Job(d.name, d, status, _job_values(d), metrics, man))
    jobs.sort(key=lambda j: (0, int(j.name), "") if j.name.isdigit() else (1, 0, j.name))
    if not params:  # no readable multirun.yaml: what differs between the jobs
        keys = sorted({k for j in jobs for k in j.values})
        params = [k for k in keys if len({repr(j.values.get(k)) for j in jobs}) > 1]
    return Sweep(sweep_dir, params, planned, jobs, expected)


def _series_label(params: list, values: tuple) -> str:
    return ", ".join(f"{k}={v}" for k, v in zip(params, values))


def sweep_figures(sweep: Sweep) -> list[tuple[str, bytes]]:
    """PNG plots of every numeric metric that varies over the finished jobs.

    One figure per metric group (dotted prefix), up to :data:`PLOTS_PER_FIGURE` panels each;
    x is the first swept parameter (numeric axis when every value is a number, else the values
    in order of appearance), one line per combination of the other swept parameters.
    Returns ``[(file name, png bytes)]``; empty when fewer than two jobs have finished.
    """
    done = [j for j in sweep.jobs if j.status == "finished"]
    if len(done) < 2:
        return []
    names = sorted({k for j in done for k in j.metrics})
    varying = []
    for n in names:
        vals = {j.metrics.get(n) for j in done}
        finite = {v for v in vals if v is not None and math.isfinite(v)}
        if len(finite) >= 1 and len(vals) > 1:
            varying.append(n)
    if not varying:
        return []
    trade = tradeoff_figure(sweep)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    xkey = sweep.params[0] if sweep.params else None
    others = sweep.params[1:]

    def xval(j):
        return j.values.get(xkey, "?") if xkey else int(j.name) if j.name.isdigit() else j.name

    xs = [xval(j) for j in done]
    numeric_x = all(_is_number(x) for x in xs)
    order = list(dict.fromkeys(str(x) for x in xs))  # categorical: order of appearance
    series: dict[tuple, list] = {}
    for j in done:
        series.setdefault(tuple(j.values.get(k, "?") for k in others), []).append(j)

    groups: dict[str, list] = {}
    for n in varying:
        groups.setdefault(n.partition(".")[0], []).append(n)
    out = []
    for prefix, metric_names in groups.items():
        for c in range(0, len(metric_names), PLOTS_PER_FIGURE):
            chunk = metric_names[c : c + PLOTS_PER_FIGURE]
            ncols = min(4, len(chunk))
            nrows = math.ceil(len(chunk) / ncols)
            fig = Figure(figsize=(3.4 * ncols, 2.6 * nrows + 0.5), dpi=100, layout="constrained")
            FigureCanvasAgg(fig)
            handles = []
            for k, n in enumerate(chunk):
                ax = fig.add_subplot(nrows, ncols, k + 1)
                for sv, js in series.items():
                    pts = [(xval(j), j.metrics.get(n)) for j in js]
                    pts = [(x, y) for x, y in pts if y is not None and math.isfinite(y)]
                    if numeric_x:
                        pts.sort(key=lambda p: p[0])
                        px = [p[0] for p in pts]
                    else:
                        pts.sort(key=lambda p: order.index(str(p[0])))
                        px = [order.index(str(p[0])) for p in pts]
                    (h,) = ax.plot(px, [p[1] for p in pts], "o-", ms=4, lw=1.2)
                    if k == 0:
                        handles.append((h, _series_label(others, sv)))
                if not numeric_x:
                    ax.set_xticks(range(len(order)), order, rotation=30, ha="right", fontsize=8)
                ax.set_title(n, fontsize=9)
                ax.set_xlabel(xkey or "job", fontsize=8)
                ax.tick_params(labelsize=8)
                ax.grid(True, lw=0.3, alpha=0.6)
            if others and len(series) > 1:
                fig.legend(
                    [h for h, _ in handles],
                    [lbl for _, lbl in handles],
                    loc="outside upper center",
                    ncols=min(4, len(handles)),
                    fontsize=8,
                )
            buf = io.BytesIO()
            fig.savefig(buf, format="png")
            part = f"_{c // PLOTS_PER_FIGURE + 1}" if len(metric_names) > PLOTS_PER_FIGURE else ""
            out.append((f"{prefix}{part}.png", buf.getvalue()))
    return ([trade] if trade else []) + out


def _sweep_runs_table(sweep: Sweep, page_dir: Path) -> str:
    rows = []
    for j in sweep.jobs:
        rel = os.path.relpath(j.run_dir / REPORT, page_dir)
        has = (j.run_dir / REPORT).exists()
        link = ("html", f"<a href='{_url(rel)}'>{_esc(j.name)}</a>") if has else j.name
        man = j.manifest or {}
        tasks = man.get("tasks") or []
        rows.append(
            [
                link,
                *[j.values.get(k, "") for k in sweep.params],
                _badge(j.status),
                man.get("seconds", ""),
                sum(t.get("status") == "computed" for t in tasks) if tasks else "",
                sum(t.get("status") == "cached" for t in tasks) if tasks else "",
            ]
        )
    n = len(sweep.params)
    results = [(m, h) for m, h in RESULT_COLUMNS if any(m in j.metrics for j in sweep.jobs)]
    for row, j in zip(rows, sweep.jobs):
        row.insert(n + 3, j.metrics.get("run.computed_seconds", ""))
        row.insert(n + 4, j.metrics.get("run.cost_seconds", ""))
        row += [j.metrics.get(m, "") for m, _ in results]
    head = ["job", *sweep.params, "status", "seconds", "computed s", "cost s", "computed",
            "cached"]  # fmt: skip
    return _table(
        [*head, *[h for _, h in results]],
        rows,
        set(range(n + 2, len(head) + len(results))),
    )


# The result figures a sweep's runs table shows beside their times, when a job has them (the
# quality-against-cost table of METHODS.md's view selection: views, seconds, PSNR, SSIM).
RESULT_COLUMNS = (
    ("views.selected", "views"),
    ("heldout.psnr_db", "held-out dB"),
    ("heldout.ssim", "held-out SSIM"),
    ("synth.psnr_db", "synth dB"),
    ("synth.ssim", "synth SSIM"),
    ("synth.coverage", "synth coverage"),
    ("dense.fscore", "F-score"),
)
# The quality figures plotted against the job's cost (sweep_figures' first plot).
TRADEOFF_METRICS = ("heldout.psnr_db", "synth.psnr_db")


def tradeoff_figure(sweep: Sweep) -> tuple[str, bytes] | None:
    """PNG of each quality figure of :data:`TRADEOFF_METRICS` against the job's cost
    (``run.cost_seconds``: its tasks' compute seconds, whichever job computed them; a run
    whose manifest predates them: its computed seconds), every point labelled with its swept
    values; None when fewer than two finished jobs have one."""
    done = [j for j in sweep.jobs if j.status == "finished"]
    present = [m for m in TRADEOFF_METRICS if sum(m in j.metrics for j in done) >= 2]
    if not present:
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.2 * len(present), 3.8), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    for k, m in enumerate(present):
        ax = fig.add_subplot(1, len(present), k + 1)
        for j in done:
            x = j.metrics.get("run.cost_seconds", j.metrics.get("run.computed_seconds"))
            if m not in j.metrics or x is None:
                continue
            y = j.metrics[m]
            ax.plot([x], [y], "o", ms=5, color="tab:blue")
            label = ", ".join(f"{v}" for v in (j.values.get(p, "?") for p in sweep.params))
            ax.annotate(label, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xlabel("seconds of its tasks (cost on an empty cache)", fontsize=8)
        ax.set_title(f"{m} against time ({', '.join(sweep.params) or 'job'})", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(True, lw=0.3, alpha=0.6)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return ("tradeoff.png", buf.getvalue())


def _sweep_intro(sweep: Sweep) -> str:
    done = sum(j.status == "finished" for j in sweep.jobs)
    total = sweep.expected_jobs or len(sweep.jobs)
    params = (
        "; ".join(
            f"<code>{_esc(k)}</code> = {_esc(', '.join(sweep.planned.get(k, [])) or '?')}"
            for k in sweep.params
        )
        or "none found"
    )
    return (
        f"<p>Swept: {params}. {done} of {total} runs finished so far"
        f"{' (the plots grow as runs finish)' if done < total else ''}.</p>"
    )


def _figures_html(sweep: Sweep, figures: list, rel_dir: str, prefix: str = "") -> str:
    if not figures:
        return (
            "<p class='muted'>No plots yet: they need two finished runs whose metrics differ.</p>"
        )
    parts = ["<div class='cards'>"]
    for fname, data in figures:
        with Image.open(io.BytesIO(data)) as im:  # our own PNG
            size = im.size
        pic = Picture(fname.removesuffix(".png"), f"{rel_dir}/{prefix}{fname}", size)
        cap = f"{pic.name} metrics against {sweep.params[0] if sweep.params else 'job'}"
        parts.append(_figure(pic, cap))
    parts.append("</div>")
    return "".join(parts)


def _sweep_section(sweep: Sweep, figures: list, run_dir: Path) -> str:
    rel = os.path.relpath(sweep.sweep_dir / REPORT, run_dir)
    return (
        f"<p>This run is job <b>{_esc(run_dir.name)}</b> of the sweep in "
        f"<code>{_esc(sweep.sweep_dir)}</code> (<a href='{_url(rel)}'>sweep report</a>).</p>"
        + _sweep_intro(sweep)
        + _sweep_runs_table(sweep, run_dir)
        + _figures_html(sweep, figures, FILES_DIR, "sweep_")
    )


def _write_sweep_page(sweep: Sweep, figures: list) -> Path:
    for fname, data in figures:
        _write_bytes(sweep.sweep_dir / FILES_DIR / fname, data)
    done = [j for j in sweep.jobs if j.status == "finished"]
    names = sorted({k for j in done for k in j.metrics})
    rows = [[n, *[j.metrics.get(n, "") for j in done]] for n in names]
    varies = ["vary" if len({repr(v) for v in r[1:]}) > 1 else None for r in rows]
    metrics_table = (
        _table(
            ["metric", *[f"job {j.name}" for j in done]], rows, set(range(1, len(done) + 1)), varies
        )
        + "<p class='muted'>Bold: differs between the runs.</p>"
    )
    title = f"Sweep report: {sweep.sweep_dir.name}"
    body = [
        f"<h1>{_esc(title)}</h1>",
        f"<p class='muted'>{_esc(sweep.sweep_dir)} — written "
        f"{time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}</p>",
        "<nav><a href='#runs'>Runs</a> <a href='#plots'>Plots</a> <a href='#metrics'>"
        "Metrics</a></nav>",
        "<section id='runs'><h2>Runs</h2>"
        + _sweep_intro(sweep)
        + _sweep_runs_table(sweep, sweep.sweep_dir)
        + "</section>",
        "<section id='plots'><h2>Plots</h2>"
        + _figures_html(sweep, figures, FILES_DIR)
        + "</section>",
        "<section id='metrics'><h2>Metrics of the finished runs</h2>"
        + (metrics_table if done else "<p class='muted'>No run has finished yet.</p>")
        + "</section>",
    ]
    path = sweep.sweep_dir / REPORT
    _write_text(path, _page(title, body))
    return path


def write_sweep_report(sweep_dir: Path) -> Path:
    """Write ``sweep_dir/report.html`` (and its plots) from the job folders on disk."""
    sweep = read_sweep(sweep_dir)
    return _write_sweep_page(sweep, sweep_figures(sweep))
