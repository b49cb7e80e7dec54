"""The HTML report of a scan session: settings, calibration quality, points per step, the
preview and an interactive 3D view of the cloud (and mesh)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scanner.io.calibration_file import Calibration
from scanner.io.session import read_session
from scanner.report.html import write_html_report

if TYPE_CHECKING:
    from scanner.models.cloud import PointCloud
    from scanner.models.mesh import Mesh

__all__ = ["REPORT_MAX_TRIANGLES", "report_mesh", "write_session_report"]


REPORT_MAX_TRIANGLES = 150_000
"""Most triangles of a mesh shown in the HTML report (a larger one is decimated for the page)."""


def write_session_report(session_dir: Path, html_path: Path, cloud: PointCloud,
                         calibration: Calibration, preview: Path, *, title: str,
                         mesh: Mesh | None = None, shown: PointCloud | None = None) -> Path:
    """The session's HTML report: settings, calibration quality, points per step (of
    ``cloud``), and the 3D view of ``shown`` (default ``cloud``; the merged cloud of a
    multi-pose model, in the frame of its mesh) with the :class:`~scanner.models.mesh.Mesh`
    ``mesh`` if one was made.

    Parameters
    ----------
    session_dir : Path
        The session.
    html_path : Path
        The page to write.
    cloud : PointCloud
        The scan's points (mm; ``step`` counts the points per step).
    calibration : Calibration
        For the quality figures.
    preview : Path
        The preview PNG to show (left out when it does not exist).
    title : str
    mesh : Mesh or None
        Shown in the 3D view, decimated to :data:`REPORT_MAX_TRIANGLES`.
    shown : PointCloud or None
        The cloud for the 3D view when it is not ``cloud``.

    Returns
    -------
    Path
        ``html_path``.
    """
    session = read_session(session_dir)
    counts = np.bincount(cloud.step, minlength=session.steps) if len(cloud) else \
        np.zeros(session.steps, int)
    notes = list(session.problems)
    if shown is not None and shown is not cloud:
        notes.append(f"the 3D view shows this scan joined with the other poses "
                     f"({len(shown):,} points, in the first pose's frame)")
    missing = [k for k in range(session.steps) if k not in session.records]
    if missing:
        notes.append(f"{len(missing)} of {session.steps} steps not recorded (first: step "
                     f"{missing[0]}); `triscan resume {session_dir}` scans them")
    settings = {"mode": session.mode, "steps": session.steps, "created":
                session.info.get("created"), "source": session.info.get("source"),
                **session.info["settings"]}
    return write_html_report(html_path, title=title, settings=settings,
                             calibration_quality=dict(calibration.quality) or None,
                             step_counts=[int(c) for c in counts[:session.steps]],
                             preview_png=preview if preview.exists() else None,
                             cloud=cloud if shown is None else shown,
                             mesh=report_mesh(mesh, notes), notes=notes)


def report_mesh(mesh: Mesh | None, notes: list[str]) -> tuple[Any, Any, Any] | None:
    """The mesh as the report's 3D view takes it (vertices, triangles, colours), decimated to
    :data:`REPORT_MAX_TRIANGLES` when larger (``notes`` then says so); None for no mesh."""
    if mesh is None:
        return None
    from scanner.models.mesh import simplify

    shown = simplify(mesh, REPORT_MAX_TRIANGLES)
    if len(shown) < len(mesh):
        notes.append(f"the 3D view shows the mesh decimated to {len(shown):,} of its "
                     f"{len(mesh):,} triangles; the mesh file has them all")
    return shown.vertices, shown.triangles, shown.vertex_colors


