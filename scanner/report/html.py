"""A scan session's report as one self-contained HTML page.

The page works offline and from a single file: the preview picture is a
``data:`` URI, the step chart is inline SVG, and the point cloud (and mesh, if
any) is embedded as base64 typed arrays that the inlined WebGL viewer
(``scanner/report/viewer.js``) draws.  A Content-Security-Policy forbids the page to
load anything, so a report never reaches the network when it is opened.

The embedded data live in ``<script type="application/json" id="triscan-data">``::

    {"cloud": {"count": n, "total": N, "has_color": bool, "lasers": [...],
               "positions": ARRAY, "colors": ARRAY, "laser": ARRAY} | null,
     "mesh": {"vertex_count": V, "triangle_count": T,
              "vertices": ARRAY, "triangles": ARRAY, "colors": ARRAY | null} | null,
     "frame": {"center": [x, y, z], "radius": r}, "z_range": [lo, hi]}

where each ``ARRAY`` is ``{"dtype": "float32" | "uint8" | "int8" | "uint32",
"shape": [...], "b64": "..."}``, little-endian, row-major.
"""

from __future__ import annotations

import base64
import html
import importlib.resources
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from scanner.errors import InputError
from scanner.io.atomic import atomic_write
from scanner.models.cloud import PointCloud

__all__ = ["subsample_indices", "write_html_report"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# Only inline code and data: URIs may run or load; nothing can be fetched.
_CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; "
        "script-src 'unsafe-inline'")

_CSS = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 0 auto; max-width: 1100px;
       padding: 1em 1.5em 3em; color: #1d2126; background: #fafafa; }
h1 { font-size: 1.6em; margin: .3em 0; } h2 { font-size: 1.2em; margin: 1.6em 0 .5em; }
table { border-collapse: collapse; } td, th { padding: .2em .8em .2em 0; text-align: left;
  vertical-align: top; border-bottom: 1px solid #e2e4e8; }
td.v { font-family: ui-monospace, monospace; white-space: pre-wrap; word-break: break-all; }
.muted { color: #6b7280; } .warn { color: #b42318; font-weight: 600; }
ul.notes { background: #fff8e6; border: 1px solid #f0d48a; padding: .6em 1.6em; }
#viewer-canvas { width: 100%; height: 62vh; min-height: 360px; display: block;
  background: #1c1f24; border-radius: 4px; cursor: grab; touch-action: none; }
#viewer-canvas:active { cursor: grabbing; }
.controls { display: flex; flex-wrap: wrap; gap: .4em 1.4em; align-items: center;
  margin: .4em 0; }
#viewer-legend { min-height: 1.5em; } #viewer-legend .ramp { display: inline-block;
  width: 160px; height: .8em; vertical-align: middle; border-radius: 2px; }
#viewer-legend .swatch { display: inline-block; width: .9em; height: .9em;
  vertical-align: middle; margin-right: .3em; border-radius: 2px; }
#viewer-msg { padding: .8em 1em; background: #fdecea; border: 1px solid #f5b5ae; }
img.preview { max-width: 100%; border: 1px solid #d0d4da; }
svg.steps { max-width: 100%; height: auto; background: #fff; border: 1px solid #e2e4e8; }
svg.steps rect.bar { fill: #3b6fb6; } svg.steps rect.band { fill: #e5484d; opacity: .55; }
svg.steps text { font: 11px system-ui, sans-serif; fill: #4b5563; }
"""

# Step chart geometry, in SVG user units.
_SVG_W, _SVG_H = 800, 220
_PLOT_X0, _PLOT_X1, _PLOT_Y0, _PLOT_Y1 = 56, 790, 12, 190


def subsample_indices(n: int, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """Choose which of ``n`` points a report embeds.

    Parameters
    ----------
    n : int
        Number of points in the cloud.
    max_points : int
        Most points to keep, at least 1.
    rng : numpy.random.Generator
        Source of the random choice; the same generator state gives the same points.

    Returns
    -------
    (min(n, max_points),) intp array
        Increasing indices without repeats, so the kept points stay in capture
        order; all of ``range(n)`` (and no draw from ``rng``) when ``n <= max_points``.
    """
    if max_points < 1:
        raise ValueError(f"max_points must be at least 1, got {max_points}")
    if n <= max_points:
        return np.arange(n, dtype=np.intp)
    return np.sort(rng.choice(n, size=max_points, replace=False)).astype(np.intp)


def write_html_report(
    path: str | os.PathLike[str], *, title: str, settings: Mapping[str, object],
    calibration_quality: Mapping[str, object] | None,
    step_counts: Sequence[int], preview_png: bytes | str | os.PathLike[str] | None,
    cloud: PointCloud | None = None,
    mesh: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None,
    notes: Sequence[str] = (), max_points: int = 300_000,
    rng: np.random.Generator | None = None,
) -> Path:
    """Write a scan session's report as one self-contained HTML file.

    Parameters
    ----------
    path : str or path-like
        Destination ``.html`` file; its directory must exist.  Written to a
        temporary name beside it and renamed, so a failed write never leaves a
        partial page.
    title : str
        Page heading (escaped).
    settings : mapping
        Scan settings, shown as a table.  Nested mappings are flattened to
        dotted keys (``camera.exposure_us``); keys and values are escaped.
    calibration_quality : mapping or None
        Calibration figures (``reprojection_rms_px``, ``axis_residual_mm``, ...),
        shown like ``settings``; None shows "no calibration figures".
    step_counts : sequence of int
        Points captured at each turntable step: drawn as an SVG bar chart with
        min / median / max, steps with no points highlighted.
    preview_png : bytes, path or None
        The preview picture as PNG bytes or a PNG file, embedded as a data URI.
    cloud : PointCloud or None
        Points for the 3D view; at most ``max_points`` are embedded (positions
        as float32, colours as uint8, laser index as int8).
    mesh : (vertices, triangles, vertex_colors) or None
        ``(V, 3)`` float vertices in mm, ``(T, 3)`` integer triangles indexing
        them, and ``(V, 3)`` uint8 colours or None (drawn grey).  Embedded in
        full, as float32 / uint32 / uint8.
    notes : sequence of str
        Lines shown at the top of the page (escaped).
    max_points : int
        Most points embedded; a larger cloud is subsampled without
        replacement (see `subsample_indices`).  300 000 points make a page of
        about 6.5 MB.
    rng : numpy.random.Generator or None
        Generator for the subsample; None uses ``default_rng(0)`` so that the
        same inputs always give the same page.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InputError
        ``cannot write HTML report to <path>: <reason>`` when the directory
        does not exist or the file cannot be written, and ``cannot read
        preview picture <file>: <reason>`` for a preview file that is missing,
        unreadable or not a PNG.
    ValueError
        For a negative step count, ``max_points < 1``, preview bytes that are
        not a PNG, or a malformed mesh (the message says which part).
    """
    path = Path(path)
    counts = _check_counts(step_counts)
    png = _preview_bytes(preview_png)
    data, summary = _viewer_data(cloud, mesh, max_points,
                                 np.random.default_rng(0) if rng is None else rng)
    page = _page(title=title, settings=settings, calibration_quality=calibration_quality,
                 counts=counts, png=png, data=data, summary=summary, notes=notes)
    _write_atomic(path, page.encode("utf-8"))
    return path


# --- inputs ----------------------------------------------------------------------------


def _check_counts(step_counts: Sequence[int]) -> np.ndarray:
    counts = np.asarray(step_counts)
    if counts.size == 0:
        return np.zeros(0, np.int64)
    if counts.ndim != 1 or counts.dtype.kind not in "biu":
        raise ValueError(f"step_counts must be a sequence of integers, got {counts.dtype} "
                         f"array of shape {counts.shape}")
    if counts.min() < 0:
        raise ValueError(f"step_counts must not be negative, got {int(counts.min())}")
    return counts.astype(np.int64)


def _preview_bytes(preview: bytes | str | os.PathLike[str] | None) -> bytes | None:
    if preview is None:
        return None
    if isinstance(preview, bytes | bytearray | memoryview):
        png = bytes(preview)
        if not png.startswith(PNG_SIGNATURE):
            raise ValueError("preview_png bytes are not a PNG image")
        return png
    file = Path(preview)
    try:
        png = file.read_bytes()
    except OSError as exc:
        reason = "no such file" if not file.exists() else (exc.strerror or str(exc))
        raise InputError(f"cannot read preview picture {file}: {reason}") from exc
    if not png.startswith(PNG_SIGNATURE):
        raise InputError(f"cannot read preview picture {file}: not a PNG file")
    return png


def _array(a: np.ndarray, dtype: str) -> dict[str, object]:
    # "<" pins little-endian, which is what typed arrays use on every browser's hardware.
    arr = np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<"))
    return {"dtype": dtype, "shape": list(arr.shape),
            "b64": base64.b64encode(arr.tobytes()).decode("ascii")}


def _check_mesh(
    mesh: tuple[np.ndarray, np.ndarray, np.ndarray | None],
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    try:
        vertices, triangles, colors = mesh
    except (TypeError, ValueError) as exc:
        raise ValueError("mesh must be a tuple (vertices, triangles, vertex_colors)") from exc
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3 or v.dtype.kind not in "biuf":
        raise ValueError(f"mesh vertices must be a (V, 3) numeric array, got {v.dtype} {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("mesh vertices contain NaN or infinite values")
    t = np.asarray(triangles)
    if t.size == 0:
        t = t.reshape(0, 3).astype(np.int64)
    if t.ndim != 2 or t.shape[1] != 3 or t.dtype.kind not in "iu":
        raise ValueError(f"mesh triangles must be a (T, 3) integer array, got {t.dtype} {t.shape}")
    if t.size and (t.min() < 0 or t.max() >= len(v)):
        raise ValueError(f"mesh triangles index vertices outside [0, {len(v)})")
    c = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != v.shape or c.dtype.kind not in "iu":
            raise ValueError(f"mesh vertex_colors must be a (V, 3) = {v.shape} integer array, "
                             f"got {c.dtype} {c.shape}")
        if c.size and (c.min() < 0 or c.max() > 255):
            raise ValueError("mesh vertex_colors must lie in [0, 255]")
    return v, t, c


def _viewer_data(
    cloud: PointCloud | None, mesh: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None,
    max_points: int, rng: np.random.Generator,
) -> tuple[dict[str, object] | None, dict[str, object]]:
    """Return the JSON-ready viewer data (None if there is nothing to draw) and a summary."""
    if max_points < 1:
        raise ValueError(f"max_points must be at least 1, got {max_points}")
    summary: dict[str, object] = {"total": 0, "shown": 0, "vertices": 0, "triangles": 0}
    data: dict[str, object] = {"cloud": None, "mesh": None}
    extent: list[np.ndarray] = []
    if cloud is not None:
        idx = subsample_indices(len(cloud), max_points, rng)
        pts = cloud.points[idx]
        colors = cloud.colors[idx]
        data["cloud"] = {
            "count": len(idx), "total": len(cloud), "has_color": bool(colors.any()),
            "lasers": sorted(int(x) for x in np.unique(cloud.laser[idx])),
            "positions": _array(pts, "float32"), "colors": _array(colors, "uint8"),
            "laser": _array(cloud.laser[idx], "int8"),
        }
        summary.update(total=len(cloud), shown=len(idx))
        if len(idx):
            extent.append(pts)
    if mesh is not None:
        v, t, c = _check_mesh(mesh)
        data["mesh"] = {
            "vertex_count": len(v), "triangle_count": len(t),
            "vertices": _array(v, "float32"), "triangles": _array(t, "uint32"),
            "colors": None if c is None else _array(c, "uint8"),
        }
        summary.update(vertices=len(v), triangles=len(t))
        if len(t):
            extent.append(v[np.unique(t)])
    if not extent:
        return (data if cloud is not None or mesh is not None else None), summary
    allpts = np.concatenate(extent)
    # Frame the view on the bulk of the points: a few stray ones far away would
    # otherwise shrink the object to a dot.
    lo, hi = np.percentile(allpts, [0.5, 99.5], axis=0)
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo)) / 2
    zlo, zhi = np.percentile(allpts[:, 2], [1, 99])
    data["frame"] = {"center": [round(float(x), 4) for x in center],
                     "radius": round(max(radius, 1.0), 4)}
    data["z_range"] = [round(float(zlo), 4), round(float(zhi), 4)]
    return data, summary


# --- page ------------------------------------------------------------------------------


def _fmt(value: object) -> str:
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, float | np.floating):
        return "n/a" if math.isnan(value) else format(float(value), ".6g")
    if isinstance(value, np.ndarray):
        return np.array2string(value, precision=6, separator=", ", threshold=20)
    return str(value)


def _flatten(mapping: Mapping[str, object], prefix: str = "") -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            rows.extend(_flatten(value, name + ".") if value else [(name, "(empty)")])
        else:
            rows.append((name, _fmt(value)))
    return rows


def _table(mapping: Mapping[str, object]) -> str:
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td class=\"v\">{html.escape(v)}</td></tr>"
                   for k, v in _flatten(mapping))
    return f"<table>{rows}</table>" if rows else "<p class=\"muted\">(none)</p>"


def _step_chart(counts: np.ndarray) -> str:
    """Inline SVG bar chart of points per step; each empty step gets a red band."""
    n = len(counts)
    if n == 0:
        return "<p class=\"muted\">no steps recorded</p>"
    top = max(int(counts.max()), 1)
    width = (_PLOT_X1 - _PLOT_X0) / n
    gap = width * 0.15 if width >= 3 else 0.0  # thin bars would vanish into their gaps
    plot_h = _PLOT_Y1 - _PLOT_Y0
    parts = [f'<svg class="steps" viewBox="0 0 {_SVG_W} {_SVG_H}" width="{_SVG_W}" '
             f'height="{_SVG_H}" role="img" aria-label="points per turntable step">']
    for i, c in enumerate(counts):
        x = _PLOT_X0 + i * width + gap / 2
        h = plot_h * int(c) / top
        cls = "bar empty" if c == 0 else "bar"
        parts.append(f'<rect class="{cls}" data-step="{i}" data-count="{int(c)}" '
                     f'x="{x:.2f}" y="{_PLOT_Y1 - h:.2f}" width="{max(width - gap, 0.5):.2f}" '
                     f'height="{h:.2f}"><title>step {i}: {int(c)} points</title></rect>')
    # Bands go over the bars, at least 3 units wide: one lost step among hundreds still shows.
    band = max(width, 3.0)
    for i in np.flatnonzero(counts == 0):
        x = _PLOT_X0 + (i + 0.5) * width - band / 2
        parts.append(f'<rect class="band" x="{x:.2f}" y="{_PLOT_Y0}" width="{band:.2f}" '
                     f'height="{plot_h}"/>')
    parts += [
        f'<line x1="{_PLOT_X0}" y1="{_PLOT_Y1}" x2="{_PLOT_X1}" y2="{_PLOT_Y1}" stroke="#9aa1ab"/>',
        f'<text x="{_PLOT_X0 - 6}" y="{_PLOT_Y0 + 4}" text-anchor="end">{top}</text>',
        f'<text x="{_PLOT_X0 - 6}" y="{_PLOT_Y1 + 4}" text-anchor="end">0</text>',
        f'<text x="{_PLOT_X0}" y="{_PLOT_Y1 + 18}">step 0</text>',
        f'<text x="{_PLOT_X1}" y="{_PLOT_Y1 + 18}" text-anchor="end">step {n - 1}</text>',
        "</svg>",
    ]
    empty = np.flatnonzero(counts == 0)
    stats = (f"<p>{n} steps, {int(counts.sum()):,} points: min {int(counts.min()):,}, "
             f"median {_median(counts)}, max {int(counts.max()):,} per step.</p>")
    if len(empty):
        listed = ", ".join(str(i) for i in empty[:40]) + (" ..." if len(empty) > 40 else "")
        stats += (f'<p class="warn">{len(empty)} step{"s" if len(empty) > 1 else ""} '
                  f"with no points: {listed}</p>")
    return "".join(parts) + stats


def _median(counts: np.ndarray) -> str:
    m = float(np.median(counts))
    return f"{m:,.0f}" if m.is_integer() else f"{m:,.1f}"


def _viewer_js() -> str:
    js = importlib.resources.files("scanner.report").joinpath("viewer.js").read_text("utf-8")
    # Inlined verbatim, so it must not be able to close its own <script> element.
    if "</script" in js.lower():
        raise RuntimeError("scanner/report/viewer.js contains '</script' and cannot be inlined")
    return js


def _viewer_section(data: dict[str, object] | None, summary: dict[str, object]) -> str:
    if data is None:
        return "<p class=\"muted\">no point cloud or mesh in this report</p>"
    shown, total = summary["shown"], summary["total"]
    what = []
    if data["cloud"] is not None:
        what.append(f"{shown:,} of {total:,} points" if shown != total else f"{total:,} points")
    if data["mesh"] is not None:
        what.append(f"{summary['triangles']:,} triangles")
    # JSON inside <script>: "<" escaped so no string can end the element early.
    blob = json.dumps(data, separators=(",", ":")).replace("<", "\\u003c")
    return f"""<p>{' and '.join(what)}; embedded 3D data {len(blob) / 1e6:.1f} MB.</p>
<p id="viewer-msg" hidden></p>
<noscript><p>JavaScript is off, so the interactive 3D view cannot be shown.</p></noscript>
<div id="viewer">
<div class="controls">
<button type="button" id="viewer-reset">Reset view</button>
<label>Point size <input type="range" id="viewer-size" min="1" max="10" step="0.5"
 value="2"></label>
<label>Colour <select id="viewer-mode"><option value="rgb">RGB</option>
<option value="height">height</option><option value="laser">laser</option></select></label>
<label><input type="checkbox" id="viewer-show-points" checked> points</label>
<label><input type="checkbox" id="viewer-show-mesh" checked> mesh</label>
</div>
<canvas id="viewer-canvas" tabindex="0"></canvas>
<div id="viewer-legend" class="muted"></div>
<p class="muted">Drag to orbit; right-drag or shift-drag to pan; wheel to zoom;
double-click or <kbd>r</kbd> to reset.</p>
</div>
<script type="application/json" id="triscan-data">{blob}</script>
<script>
{_viewer_js()}
</script>"""


def _page(*, title: str, settings: Mapping[str, object],
          calibration_quality: Mapping[str, object] | None, counts: np.ndarray,
          png: bytes | None, data: dict[str, object] | None, summary: dict[str, object],
          notes: Sequence[str]) -> str:
    esc = html.escape
    notes_html = ("<ul class=\"notes\">" + "".join(f"<li>{esc(str(n))}</li>" for n in notes)
                  + "</ul>") if notes else ""
    if png is None:
        preview = "<p class=\"muted\">no preview picture</p>"
    else:
        uri = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
        preview = f'<img class="preview" alt="preview of the scanned points" src="{uri}">'
    calib = ("<p class=\"muted\">no calibration figures</p>" if calibration_quality is None
             else _table(calibration_quality))
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta http-equiv="Content-Security-Policy" content="{_CSP}">
<meta name="generator" content="triscan">
<title>{esc(title)}</title>
<style>{_CSS}</style>
</head>
<body>
<h1>{esc(title)}</h1>
{notes_html}
<h2>3D view</h2>
{_viewer_section(data, summary)}
<h2>Preview</h2>
{preview}
<h2>Points per step</h2>
{_step_chart(counts)}
<h2>Calibration quality</h2>
{calib}
<h2>Settings</h2>
{_table(settings)}
</body>
</html>
"""


def _write_atomic(path: Path, payload: bytes) -> None:
    atomic_write(path, payload, "HTML report")
