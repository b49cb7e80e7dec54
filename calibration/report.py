"""A one-page PNG report to look at after calibrating.

`write_report` draws, in one figure of 1600 x 1100 px:

1. where the checkerboard corners fell in the image (a heat map of the corners
   of the views that were used, rejected views' corners as red crosses);
2. each intrinsics view's reprojection RMS;
3. each laser plane's point-to-plane residuals;
4. the fitted turntable axis and the board origins it explains, seen from above
   (down the axis) and from the side;
5. a text panel with a summary and the caller's notes.

Every panel copes with missing data (no views, no lasers, NaNs) by saying so,
so a picture is written whatever the calibration produced.  The figure is drawn
with matplotlib's Agg canvas directly; pyplot's global state is never touched.
"""

from __future__ import annotations

import io
import math
import os
import secrets
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from scanner.errors import InputError
from scanner.processing.geometry import CameraModel

__all__ = ["ReportData", "camera_uncertainty_text", "plus_minus", "render_report",
           "uncertainty_lines", "write_png", "write_report"]

FIGURE_SIZE_IN = (16.0, 11.0)
DPI = 100
_TITLE_FS = 13
_LABEL_FS = 11
_TICK_FS = 10
_USED_COLOUR = "tab:blue"
_REJECTED_COLOUR = "tab:red"
_GOOD_COLOUR = "tab:green"
_WARN_COLOUR = "tab:orange"
_MAX_NOTE_LINES = 40
_NOTE_WIDTH = 46  # characters of 10 pt monospace that fit the notes panel


@dataclass
class ReportData:
    """Everything the report shows.  All arrays may be empty or hold NaNs.

    Parameters
    ----------
    image_size : tuple of int
        ``(width, height)`` of the camera image, pixels.
    corners : list of (K_i, 2) arrays
        Detected corner pixels ``(u, v)`` of each intrinsics view.  ``(K_i, 1, 2)``
        as OpenCV returns them is accepted too.
    view_rms_px : (V,) array
        Reprojection RMS of each view, pixels; NaN where the view was unusable.
    view_used : (V,) bool array
        Whether each view went into the final intrinsics fit.
    rms_px : float
        Overall reprojection RMS, pixels.
    coverage_hint : str
        ``""`` when the corners cover the image, else a hint such as
        ``"no corners yet in: top-left"``.
    laser_residuals_mm : dict of str to (N,) array
        Signed point-to-plane residuals of each laser's inlier points, mm.
    laser_rms_mm : dict of str to float
        RMS of each laser's inlier residuals, mm.
    laser_outlier_fraction : dict of str to float
        Fraction (0..1) of each laser's points rejected as outliers.
    axis_point_mm : (3,) array
        A point on the turntable axis (the table top centre), camera frame, mm.
    axis_direction : (3,) array
        Unit direction of the axis (the table's z, up), camera frame.
    board_origins_mm : (A, 3) array
        The board origin at each table angle as observed (PnP), camera frame, mm.
    board_model_origins_mm : (A, 3) array
        The same origins as predicted by the fitted axis model, camera frame, mm.
    angles_deg : (A,) array
        Table angle of each board observation, degrees.
    axis_residual_mm : float
        RMS distance between observed and model origins, mm.
    title : str
        Figure title.
    notes : list of str
        Free lines (figures, warnings) printed in the text panel.
    """

    image_size: tuple[int, int]
    corners: list[np.ndarray]
    view_rms_px: np.ndarray
    view_used: np.ndarray
    rms_px: float
    coverage_hint: str
    laser_residuals_mm: dict[str, np.ndarray]
    laser_rms_mm: dict[str, float]
    laser_outlier_fraction: dict[str, float]
    axis_point_mm: np.ndarray
    axis_direction: np.ndarray
    board_origins_mm: np.ndarray
    board_model_origins_mm: np.ndarray
    angles_deg: np.ndarray
    axis_residual_mm: float
    title: str = "triscan calibration"
    notes: list[str] = field(default_factory=list)


def write_report(data: ReportData, path: str | Path) -> None:
    """Render the report and write it as a PNG, atomically.

    The picture is rendered in memory first, then written to a temporary file
    in the destination folder and renamed over ``path``, so an interrupted run
    never leaves half a file.  The PNG is 1600 x 1100 px whatever ``path``'s
    suffix.

    Parameters
    ----------
    data : ReportData
        What to show.
    path : str or Path
        Destination file.

    Raises
    ------
    InputError
        If ``path`` cannot be written; the message names the file.
    """
    write_png(render_report(data), path)


def write_png(png: bytes, path: str | Path, what: str = "calibration report") -> None:
    """Write a picture atomically: to a temporary file beside ``path``, renamed over it.

    Raises
    ------
    InputError
        If ``path`` cannot be written; the message names ``what`` and the file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        try:
            with open(tmp, "xb") as fh:
                fh.write(png)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise InputError(f"cannot write {what} {path}: {reason}") from exc


def render_report(data: ReportData) -> bytes:
    """Render the report to PNG bytes (1600 x 1100 px).

    Parameters
    ----------
    data : ReportData
        What to show.

    Returns
    -------
    bytes
        The PNG file's contents.
    """
    fig = Figure(figsize=FIGURE_SIZE_IN, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(data.title, fontsize=16, fontweight="bold")
    grid = fig.add_gridspec(2, 3)
    _coverage_panel(fig, fig.add_subplot(grid[0, 0]), data)
    _view_rms_panel(fig.add_subplot(grid[0, 1]), data)
    _laser_panel(fig.add_subplot(grid[0, 2]), data)
    _axis_panels(fig, fig.add_subplot(grid[1, 0]), fig.add_subplot(grid[1, 1]), data)
    _notes_panel(fig.add_subplot(grid[1, 2]), data)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


# --- helpers -------------------------------------------------------------------------------------


def _no_data(ax: Axes, title: str, reason: str = "no data") -> None:
    """Title an empty panel and write ``reason`` in its middle."""
    ax.set_title(title, fontsize=_TITLE_FS)
    ax.text(0.5, 0.5, reason, transform=ax.transAxes, ha="center", va="center",
            fontsize=14, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _finite_float(x: object) -> float:
    """``x`` as a float, NaN if it is not a finite number."""
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def _points(a: object, dim: int) -> np.ndarray:
    """``a`` as an (N, dim) float array of its finite rows; (0, dim) if it is not one."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        return np.zeros((0, dim))
    if arr.size == 0 or arr.size % dim:
        return np.zeros((0, dim))
    arr = arr.reshape(-1, dim)
    return arr[np.all(np.isfinite(arr), axis=1)]


def _vector(a: object, n: int) -> np.ndarray:
    """``a`` as a flat float array of length ``n`` (padded with NaN, or cut)."""
    try:
        arr = np.asarray(a, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        arr = np.zeros(0)
    out = np.full(n, np.nan)
    out[: min(n, arr.size)] = arr[:n]
    return out


def _used_flags(data: ReportData, n: int) -> np.ndarray:
    """(n,) bool used-flag of each view; views without a flag count as rejected."""
    try:
        flags = np.asarray(data.view_used, dtype=bool).ravel()
    except (TypeError, ValueError):
        flags = np.zeros(0, dtype=bool)
    out = np.zeros(n, dtype=bool)
    out[: min(n, flags.size)] = flags[:n]
    return out


def _style(ax: Axes) -> None:
    ax.tick_params(labelsize=_TICK_FS)
    ax.grid(True, alpha=0.3)


# --- panel 1: corner coverage ---------------------------------------------------------------------


def _coverage_panel(fig: Figure, ax: Axes, data: ReportData) -> None:
    title = "Corner coverage"
    try:
        W, H = (float(s) for s in data.image_size)
    except (TypeError, ValueError):
        W = H = math.nan
    if not (math.isfinite(W) and math.isfinite(H) and W > 0 and H > 0):
        _no_data(ax, title, "no data (image size unknown)")
        return
    n_views = len(data.corners)
    used = _used_flags(data, n_views)
    good = [_points(c, 2) for c, u in zip(data.corners, used, strict=True) if u]
    bad = [_points(c, 2) for c, u in zip(data.corners, used, strict=True) if not u]
    good_xy = np.concatenate(good) if good else np.zeros((0, 2))
    bad_xy = np.concatenate(bad) if bad else np.zeros((0, 2))

    # ~24 cells along the longer side, square cells.
    cell = max(W, H) / 24.0
    nx, ny = max(1, round(W / cell)), max(1, round(H / cell))
    counts, xe, ye = np.histogram2d(good_xy[:, 0], good_xy[:, 1], bins=(nx, ny),
                                    range=((0.0, W), (0.0, H)))
    masked = np.ma.masked_equal(counts.T, 0)  # empty cells stay white: gaps stand out
    mesh = ax.pcolormesh(xe, ye, masked, cmap="viridis", shading="flat",
                         vmin=1, vmax=max(1.0, float(counts.max())))
    if len(good_xy):
        cbar = fig.colorbar(mesh, ax=ax, fraction=0.05, pad=0.02)
        cbar.set_label("corners per cell (used views)", fontsize=_TICK_FS)
        cbar.ax.tick_params(labelsize=_TICK_FS)
    if len(bad_xy):
        ax.plot(bad_xy[:, 0], bad_xy[:, 1], "x", color=_REJECTED_COLOUR, ms=4, mew=1, alpha=0.7)
    ax.add_patch(Rectangle((0, 0), W, H, fill=False, ec="black", lw=1.5))
    margin = 0.02 * max(W, H)
    ax.set_xlim(-margin, W + margin)
    ax.set_ylim(H + margin, -margin)  # y down, as in the image
    ax.set_aspect("equal")
    rejected_txt = f"   (red x: corners of {len(bad)} rejected views)" if len(bad_xy) else ""
    ax.set_xlabel("u [px]" + rejected_txt, fontsize=_LABEL_FS)
    ax.set_ylabel("v [px]", fontsize=_LABEL_FS)
    ax.tick_params(labelsize=_TICK_FS)
    n_used = int(used.sum())
    ax.set_title(f"{title} ({n_used}/{n_views} views, {len(good_xy)} corners)",
                 fontsize=_TITLE_FS, pad=22)
    hint = (data.coverage_hint or "").strip()
    if not len(good_xy):
        ax.text(0.5, 0.5, "no corners in used views", transform=ax.transAxes,
                ha="center", va="center", fontsize=14, color="0.4")
        hint = hint or "no corners yet"  # an empty hint must not read as full coverage
    ax.text(0.5, 1.01, hint or "full coverage", transform=ax.transAxes, ha="center",
            va="bottom", fontsize=_LABEL_FS, color=_WARN_COLOUR if hint else _GOOD_COLOUR,
            fontweight="bold")


# --- panel 2: per-view reprojection RMS ---------------------------------------------------------


def _view_rms_panel(ax: Axes, data: ReportData) -> None:
    title = "Reprojection RMS per view"
    try:
        rms = np.asarray(data.view_rms_px, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        rms = np.zeros(0)
    n = rms.size
    if n == 0:
        _no_data(ax, title, "no views")
        return
    used = _used_flags(data, n)
    finite = np.isfinite(rms)
    overall = _finite_float(data.rms_px)
    if not finite.any():
        _no_data(ax, title, "no usable views (all RMS NaN)")
        return

    # Clip the y range so one wild rejected view does not flatten the others.
    ref = rms[finite & used] if (finite & used).any() else rms[finite]
    top = 1.3 * max(float(ref.max()), overall if math.isfinite(overall) else 0.0)
    top = top if top > 0 else 1.0
    x = np.arange(n)
    heights = np.where(finite, np.minimum(rms, top), 0.0)
    colours = np.where(used, _USED_COLOUR, _REJECTED_COLOUR)
    ax.bar(x, heights, color=colours, width=0.8)
    for i in np.flatnonzero(finite & (rms > top)):
        ax.text(i, top * 0.98, f"{rms[i]:.3g}", ha="center", va="top", rotation=90,
                fontsize=8, color="white", fontweight="bold")
    for i in np.flatnonzero(~finite):
        ax.text(i, top * 0.02, "n/a", ha="center", va="bottom", rotation=90, fontsize=8,
                color="0.3")
    handles = [Patch(color=_USED_COLOUR, label=f"used ({int(used.sum())})"),
               Patch(color=_REJECTED_COLOUR, label=f"rejected ({int((~used).sum())})")]
    if math.isfinite(overall):
        ax.axhline(overall, color="black", ls="--", lw=1.5)
        handles.append(Line2D([], [], color="black", ls="--", label=f"overall {overall:.3f} px"))
    ax.legend(handles=handles, fontsize=_TICK_FS, loc="upper right", framealpha=0.8)
    ax.set_ylim(0, top * 1.4)  # headroom for the legend
    ax.set_xlim(-0.6, n - 0.4)
    if n <= 30:
        ax.set_xticks(x)
    ax.set_xlabel("view", fontsize=_LABEL_FS)
    ax.set_ylabel("RMS [px]", fontsize=_LABEL_FS)
    overall_txt = f"{overall:.3f} px" if math.isfinite(overall) else "n/a"
    ax.set_title(f"{title} (overall {overall_txt})", fontsize=_TITLE_FS)
    _style(ax)
    ax.grid(False, axis="x")


# --- panel 3: laser-plane residuals ---------------------------------------------------------------


def _laser_panel(ax: Axes, data: ReportData) -> None:
    title = "Laser-plane residuals"
    residuals = {name: _points(r, 1).ravel() for name, r in (data.laser_residuals_mm or {}).items()}
    if not residuals:
        _no_data(ax, title, "no lasers calibrated")
        return
    pooled = np.concatenate(list(residuals.values()))
    if pooled.size == 0:
        edges = np.linspace(-0.5, 0.5, 21)
    else:
        lo, hi = float(pooled.min()), float(pooled.max())
        if hi - lo < 1e-6:  # all equal: make a usable range around the value
            lo, hi = lo - 0.05, hi + 0.05
        edges = np.histogram_bin_edges(pooled, bins="auto", range=(lo, hi))
        if edges.size > 61:
            edges = np.linspace(lo, hi, 61)
    colours = ["tab:red", "tab:green", "tab:blue", "tab:purple", "tab:orange", "tab:brown"]
    for i, (name, r) in enumerate(residuals.items()):
        colour = colours[i % len(colours)]
        rms = _finite_float((data.laser_rms_mm or {}).get(name))
        frac = _finite_float((data.laser_outlier_fraction or {}).get(name))
        rms_txt = f"RMS {rms:.3f} mm" if math.isfinite(rms) else "RMS n/a"
        frac_txt = f"outliers {100 * frac:.1f} %" if math.isfinite(frac) else "outliers n/a"
        label = f"{name}: {rms_txt}, {frac_txt}, {r.size} pts"
        if r.size == 0:
            ax.plot([], [], color=colour, lw=6, alpha=0.4, label=label + " (no points)")
            continue
        ax.hist(r, bins=edges, color=colour, alpha=0.35, histtype="stepfilled")
        ax.hist(r, bins=edges, color=colour, lw=1.8, histtype="step", label=label)
    ax.axvline(0.0, color="black", lw=1)
    ax.set_xlabel("signed distance to plane [mm]", fontsize=_LABEL_FS)
    ax.set_ylabel("points", fontsize=_LABEL_FS)
    ax.set_title(title, fontsize=_TITLE_FS)
    ax.set_ylim(0, ax.get_ylim()[1] * 1.4)  # headroom for the legend
    ax.legend(fontsize=_TICK_FS, loc="upper left", framealpha=0.8)
    if pooled.size == 0:
        ax.text(0.5, 0.5, "no residuals", transform=ax.transAxes, ha="center", va="center",
                fontsize=14, color="0.4")
    _style(ax)


# --- panel 4: turntable axis ----------------------------------------------------------------------


def _axis_frame(point: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane perpendicular to the axis.

    ``ey`` points from the camera away towards the axis (so the camera sits at
    the bottom of the top view) and ``ex = ey x d``, which makes ``(ex, ey)``
    right-handed when looking down the axis from above.  If the camera lies on
    the axis any perpendicular pair is returned.

    Parameters
    ----------
    point : (3,) array
        A point on the axis, camera frame, mm.
    direction : (3,) array
        Unit axis direction.

    Returns
    -------
    ex, ey : (3,) arrays
        Orthonormal, both perpendicular to ``direction``.
    """
    d = direction
    away = point - (point @ d) * d  # camera (origin) -> axis, perpendicular part
    if np.linalg.norm(away) < 1e-9:
        seed = np.eye(3)[int(np.argmin(np.abs(d)))]
        away = seed - (seed @ d) * d
    ey = away / np.linalg.norm(away)
    ex = np.cross(ey, d)
    return ex / np.linalg.norm(ex), ey


def _axis_panels(fig: Figure, top: Axes, side: Axes, data: ReportData) -> None:
    res = _finite_float(data.axis_residual_mm)
    res_txt = f"{res:.3f} mm" if math.isfinite(res) else "n/a"
    top_title = f"Turntable axis, top view (residual {res_txt})"
    side_title = "Turntable axis, side view"
    p0 = _vector(data.axis_point_mm, 3)
    d = _vector(data.axis_direction, 3)
    norm = float(np.linalg.norm(d)) if np.all(np.isfinite(d)) else 0.0
    if not np.all(np.isfinite(p0)) or norm < 1e-12:
        _no_data(top, top_title, "no axis fitted")
        _no_data(side, side_title, "no axis fitted")
        return
    d = d / norm
    ex, ey = _axis_frame(p0, d)

    def rows(a: object) -> tuple[np.ndarray, np.ndarray]:
        try:
            arr = np.asarray(a, dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.zeros((0, 3))
        if arr.ndim != 2 or arr.shape[1] != 3:
            arr = np.zeros((0, 3))
        return arr, np.all(np.isfinite(arr), axis=1)

    obs, obs_ok = rows(data.board_origins_mm)
    mod, mod_ok = rows(data.board_model_origins_mm)
    angles = _vector(data.angles_deg, len(obs))  # colours the observed origins
    # Coordinates: (x, y) in the table plane, h along the axis, relative to the axis point.
    basis = np.stack([ex, ey, d], axis=1)
    obs_c = (obs - p0) @ basis
    mod_c = (mod - p0) @ basis
    cam_c = (-p0) @ basis  # the camera centre (camera-frame origin)
    cam_dist = float(np.linalg.norm(cam_c))

    norm_a = Normalize(0.0, 360.0)
    ang_obs = np.mod(np.nan_to_num(angles[: len(obs)]), 360.0)
    cmap = "hsv"
    sc = None
    have_points = bool(obs_ok.any() or mod_ok.any())

    # Top view: looking down the axis, camera towards the bottom.
    if obs_ok.any():
        sc = top.scatter(obs_c[obs_ok, 0], obs_c[obs_ok, 1], c=ang_obs[obs_ok], cmap=cmap,
                         norm=norm_a, s=40, edgecolors="black", linewidths=0.5, zorder=3,
                         label="observed (PnP)")
    if mod_ok.any():
        top.scatter(mod_c[mod_ok, 0], mod_c[mod_ok, 1], s=90, facecolors="none",
                    edgecolors="0.2", linewidths=1.0, zorder=2, label="axis model")
    top.plot([0], [0], "k+", ms=18, mew=2.5, zorder=4, label="axis")
    extent = _extent(np.concatenate([obs_c[obs_ok, :2], mod_c[mod_ok, :2], np.zeros((1, 2))]))
    # The camera is towards -y by construction; the arrow sits outside the board circle.
    top.annotate("", xy=(0, -0.98 * extent), xytext=(0, -0.75 * extent),
                 arrowprops={"arrowstyle": "->", "color": "0.3", "lw": 2})
    top.text(0.03 * extent, -0.95 * extent, f"to camera ({cam_dist:.0f} mm)", fontsize=_TICK_FS,
             color="0.3", va="bottom")
    top.set_xlim(-extent, extent)
    top.set_ylim(-extent, extent)
    top.set_aspect("equal", adjustable="box")
    top.set_xlabel("table plane x [mm]", fontsize=_LABEL_FS)
    top.set_ylabel("table plane y (away from camera) [mm]", fontsize=_LABEL_FS)
    top.set_title(top_title, fontsize=_TITLE_FS)
    top.legend(fontsize=_TICK_FS, loc="upper center", ncols=3, framealpha=0.8)
    if not have_points:
        top.text(0.5, 0.75, "no board positions", transform=top.transAxes, ha="center",
                 fontsize=14, color="0.4")
    _style(top)

    # Side view: horizontal = towards the camera, vertical = height along the axis.
    if obs_ok.any():
        side.scatter(-obs_c[obs_ok, 1], obs_c[obs_ok, 2], c=ang_obs[obs_ok], cmap=cmap,
                     norm=norm_a, s=40, edgecolors="black", linewidths=0.5, zorder=3)
    if mod_ok.any():
        side.scatter(-mod_c[mod_ok, 1], mod_c[mod_ok, 2], s=90, facecolors="none",
                     edgecolors="0.2", linewidths=1.0, zorder=2)
    pts = np.concatenate([np.stack([-obs_c[obs_ok, 1], obs_c[obs_ok, 2]], axis=1),
                          np.stack([-mod_c[mod_ok, 1], mod_c[mod_ok, 2]], axis=1),
                          np.zeros((1, 2))])
    ext = _extent(pts)
    side.axvline(0.0, color="black", lw=2, label="axis")
    side.axhline(0.0, color="0.5", lw=1, ls=":", label="table top")
    if cam_dist > 0:  # camera direction, keeping its elevation
        v = np.array([-cam_c[1], cam_c[2]]) / cam_dist
        if np.linalg.norm(v) > 1e-9:
            v = v / np.linalg.norm(v)
            side.annotate("", xy=tuple(0.9 * ext * v), xytext=tuple(0.35 * ext * v),
                          arrowprops={"arrowstyle": "->", "color": "0.3", "lw": 2})
            side.text(*(0.6 * ext * v + np.array([0.0, 0.04 * ext])), "to camera",
                      fontsize=_TICK_FS, color="0.3", ha="center")
    side.set_xlim(-ext, ext)
    side.set_ylim(-ext, ext)
    side.set_aspect("equal", adjustable="box")
    side.set_xlabel("towards camera [mm]", fontsize=_LABEL_FS)
    side.set_ylabel("height along axis [mm]", fontsize=_LABEL_FS)
    side.set_title(side_title, fontsize=_TITLE_FS)
    side.legend(fontsize=_TICK_FS, loc="upper center", ncols=2, framealpha=0.8)
    _style(side)
    if sc is not None:
        cbar = fig.colorbar(sc, ax=[top, side], fraction=0.03, pad=0.01, location="bottom",
                            aspect=50)
        cbar.set_label("table angle [deg]", fontsize=_TICK_FS)
        cbar.set_ticks([0, 90, 180, 270, 360])
        cbar.ax.tick_params(labelsize=_TICK_FS)


def _extent(xy: np.ndarray) -> float:
    """Half-width of a square view centred on 0 holding all ``xy`` (N, 2) with a margin."""
    r = float(np.max(np.abs(xy))) if xy.size else 0.0
    return 1.45 * r if r > 1e-6 else 10.0  # corners stay free for legends


# --- panel 5: notes -----------------------------------------------------------------------------


def _summary_lines(data: ReportData) -> list[str]:
    """A few figures derived from ``data``, ahead of the caller's notes."""
    try:
        n_views = np.asarray(data.view_rms_px).size
    except (TypeError, ValueError):
        n_views = 0
    n_used = int(_used_flags(data, n_views).sum())
    rms = _finite_float(data.rms_px)
    lines = [f"reprojection RMS: {rms:.3f} px" if math.isfinite(rms) else
             "reprojection RMS: n/a",
             f"views used: {n_used} / {n_views}"]
    for name in data.laser_residuals_mm or {}:
        lr = _finite_float((data.laser_rms_mm or {}).get(name))
        lines.append(f"laser {name}: " + (f"{lr:.3f} mm RMS" if math.isfinite(lr) else "n/a"))
    ar = _finite_float(data.axis_residual_mm)
    lines.append("axis residual: " + (f"{ar:.3f} mm" if math.isfinite(ar) else "n/a"))
    return lines


def _notes_panel(ax: Axes, data: ReportData) -> None:
    ax.set_title("Summary and notes", fontsize=_TITLE_FS)
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_color("0.7")
    lines = _summary_lines(data)
    notes = [str(n) for n in (data.notes or [])]
    lines.append("")
    if notes:
        for note in notes:
            lines.extend(textwrap.wrap(note, width=_NOTE_WIDTH, subsequent_indent="  ") or [""])
    else:
        lines.append("(no notes)")
    if len(lines) > _MAX_NOTE_LINES:
        extra = len(lines) - _MAX_NOTE_LINES + 1
        lines = [*lines[: _MAX_NOTE_LINES - 1], f"... ({extra} more lines)"]
    ax.text(0.03, 0.97, "\n".join(lines), transform=ax.transAxes, ha="left", va="top",
            fontsize=_TICK_FS, family="monospace", linespacing=1.35)


# --- the figures with their uncertainty, as text -------------------------------------------------


def plus_minus(std: object, unit: str = "") -> str:
    """``" ± 0.81 px"`` for a standard deviation (two significant figures).

    Parameters
    ----------
    std : float or None
        The standard deviation; None or NaN (not measured) gives ``""``, inf
        (undetermined) ``" ± ? (not determined)"``.
    unit : str
        Appended after a space when given (``"px"``, ``"mm"``; ``"°"`` without one).
    """
    try:
        s = float(std)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return ""
    if math.isinf(s):
        return " ± ? (not determined)"
    if math.isnan(s):
        return ""
    sep = "" if unit in ("", "°") else " "
    return f" ± {s:.2g}{sep}{unit}"


def camera_uncertainty_text(camera: CameraModel, quality: Mapping[str, object]) -> tuple[str, str]:
    """The camera's intrinsics and distortion with their σ.

    Parameters
    ----------
    camera : CameraModel
        The camera.
    quality : mapping
        Quality figures with the camera's ``std_`` keys (``std_fx_px``, ...,
        ``std_k1``, ..., ``std_distortion_px``); missing ones are left out.

    Returns
    -------
    intrinsics : str
        E.g. ``"fx 1350.02 ± 0.26, fy 1350.01 ± 0.26, cx 646.41 ± 0.38, cy
        476.09 ± 0.3 px"``.
    distortion : str
        E.g. ``"k1 -0.0900 ± 0.00085, k2 ..., k3 ...; ± 0.13 px at the image
        corners"``; ``""`` when ``quality`` has no distortion σ.
    """
    q = quality
    k = camera.matrix
    figures = ", ".join(f"{n} {v:.2f}{plus_minus(q.get(f'std_{n}_px'))}" for n, v in
                        (("fx", k[0, 0]), ("fy", k[1, 1]), ("cx", k[0, 2]), ("cy", k[1, 2])))
    names = ("k1", "k2", "p1", "p2", "k3")
    if not any(f"std_{n}" in q for n in names):
        return figures + " px", ""
    lens = ", ".join(f"{n} {v:.4g}{plus_minus(q.get(f'std_{n}'))}" for n, v in
                     zip(names, camera.distortion, strict=True))
    corners = plus_minus(q.get("std_distortion_px"), "px")
    return figures + " px", lens + (f";{corners} at the image corners" if corners else "")


def uncertainty_lines(camera: CameraModel | None, quality: Mapping[str, object],
                      lasers: Sequence[str] = ()) -> list[str]:
    """The calibration's parameters with their σ, one line per part.

    Parameters
    ----------
    camera : CameraModel or None
        The camera (its figures are left out when None).
    quality : mapping
        The calibration's quality figures, with the ``std_`` keys of
        :mod:`scanner.io.calibration_file` (missing ones are left out).
    lasers : sequence of str
        Laser names whose plane σ to show.

    Returns
    -------
    list of str
        E.g. ``"camera: fx 1350.02 ± 0.26, fy 1350.01 ± 0.26, cx 646.41 ± 0.38,
        cy 476.09 ± 0.3 px"``, ``"distortion: k1 -0.0900 ± 0.00085, ...;
        ± 0.13 px at the image corners"``, ``"turntable axis: direction ±
        0.002°, centre ± 0.015 mm"``, ``"laser left plane: normal ± 0.02°,
        distance ± 0.003 mm"``.
    """
    q = dict(quality)
    lines = []
    if camera is not None:
        figures, lens = camera_uncertainty_text(camera, q)
        lines += [f"camera: {figures}"] + ([f"distortion: {lens}"] if lens else [])
    if "std_axis_direction_deg" in q:
        lines.append(f"turntable axis: direction{plus_minus(q['std_axis_direction_deg'], '°')}, "
                     f"centre{plus_minus(q.get('std_axis_point_mm'), 'mm')}")
    for name in lasers:
        key = f"std_laser_{name}_normal_deg"
        if key in q:
            lines.append(f"laser {name} plane: normal{plus_minus(q[key], '°')}, distance"
                         f"{plus_minus(q.get(f'std_laser_{name}_distance_mm'), 'mm')}")
    return lines
