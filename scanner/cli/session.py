"""``triscan resume`` and ``triscan reconstruct``, and the session side of ``triscan scan``.

A session keeps the scan's own command-line arguments (``session.json``
``"args"``), so resuming is running the same scan again with the session open
for appending: the steps already on disk are skipped, the rest are captured,
and the cloud is built from every recorded step.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from scanner.errors import InputError

__all__ = ["add_parser", "scan_sink"]

_PATH_ARGS = ("out", "preview", "calibration", "profile", "session", "mesh")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``resume`` and ``reconstruct`` to the top-level subparsers."""
    res = sub.add_parser("resume", help="continue a scan session that was interrupted")
    res.add_argument("session", type=Path, metavar="DIR", help="the session directory")
    res.add_argument("--out", type=Path, metavar="FILE.ply",
                     help="point cloud to write (default: the scan's own --out)")
    res.add_argument("--no-progress", action="store_true", help="no progress bar")
    res.set_defaults(func=cmd_resume)

    rec = sub.add_parser("reconstruct", help="re-process a scan session without hardware")
    rec.add_argument("session", type=Path, metavar="DIR", help="the session directory")
    rec.add_argument("--calibration", type=Path, metavar="FILE",
                     help="another calibration (default: the one the scan used)")
    rec.add_argument("--out", type=Path, metavar="FILE.ply",
                     help="point cloud to write (default: DIR/reconstructed.ply)")
    rec.add_argument("--preview", type=Path, metavar="FILE.png",
                     help="preview picture (default: --out with .png)")
    rec.add_argument("--lasers", help="laser scans: the lasers to use, e.g. left")
    rec.add_argument("--min-z", type=float, metavar="MM",
                     help="drop points lower than this above the table")
    rec.add_argument("--max-radius", type=float, metavar="MM",
                     help="drop points farther than this from the axis")
    rec.add_argument("--max-height", type=float, metavar="MM",
                     help="drop points higher than this above the table")
    rec.add_argument("--min-contrast", type=float, metavar="LEVELS",
                     help="laser scans: the stripe's smallest peak (needs --keep-frames)")
    rec.add_argument("--max-width", type=float, metavar="PX",
                     help="laser scans: the widest stripe kept (needs --keep-frames)")
    rec.add_argument("--max-gap", type=float, metavar="MM",
                     help="structured scans: the ray gap gate")
    rec.add_argument("--max-error", type=float, metavar="PX",
                     help="structured scans: the reprojection gate")
    rec.add_argument("--stride", type=int, help="structured scans: every N-th pixel")
    from scanner.cli.models import add_model_options

    add_model_options(rec)
    rec.add_argument("--no-progress", action="store_true", help="no progress bar")
    rec.set_defaults(func=cmd_reconstruct)


def scan_args_to_json(args: argparse.Namespace) -> dict[str, Any]:
    """The scan's arguments as ``session.json`` keeps them."""
    keep = {}
    for key, value in vars(args).items():
        if key in ("func", "resume_writer"):
            continue
        keep[key] = value
    # Files the scan still writes or reads at its end: absolute, so that `triscan resume`
    # from another folder finds and writes the same ones.
    for key in ("preview", "mesh"):
        if keep.get(key) is not None:
            keep[key] = Path(keep[key]).resolve()
    if keep.get("merge_with"):
        keep["merge_with"] = [Path(p).resolve() for p in keep["merge_with"]]
    # Paths (also in lists, --merge-with) to strings, tuples to lists, and proof it is JSON.
    return json.loads(json.dumps(keep, default=lambda v: str(v) if isinstance(v, Path) else
                                 _not_json(v)))


def _not_json(value: object) -> object:
    raise TypeError(f"scan argument {value!r} cannot be kept in session.json")


def scan_sink(args: argparse.Namespace, mode: str, settings: object, calibration_path: Path,
              profile_path: Path | None):  # -> SessionWriter | None
    """The session a scan records into: a new one (``--session``), the one being resumed,
    or None."""
    from scanner.io.session import SessionWriter
    from scanner.pipeline.reprocess import settings_to_dict

    resumed = getattr(args, "resume_writer", None)
    if resumed is not None:
        return resumed
    if not getattr(args, "session", None):
        if getattr(args, "keep_frames", False):
            raise InputError("--keep-frames keeps the frames in a session: add --session DIR")
        return None
    info = {"mode": mode, "steps": settings.steps, "settings": settings_to_dict(settings),
            "source": "simulator" if args.sim else "hardware",
            "args": scan_args_to_json(args), "out": str(Path(args.out).resolve())}
    profile = profile_path.read_text() if profile_path and profile_path.exists() else None
    writer = SessionWriter(args.session, info, calibration_json=calibration_path.read_text(),
                           profile_json=profile, keep_frames=args.keep_frames)
    print(f"session {args.session}: every step is written there as it completes "
          f"(`triscan resume {args.session}` continues an interrupted scan)", file=sys.stderr)
    return writer


REPORT_MAX_TRIANGLES = 150_000
"""Most triangles of a mesh shown in the HTML report (a larger one is decimated for the page)."""


def write_session_report(session_dir: Path, html_path: Path, cloud, calibration,
                         preview: Path, *, title: str, mesh=None, shown=None) -> Path:
    """The session's HTML report: settings, calibration quality, points per step (of
    ``cloud``), and the 3D view of ``shown`` (default ``cloud``; the merged cloud of a
    multi-pose model, in the frame of its mesh) with the :class:`~scanner.models.mesh.Mesh`
    ``mesh`` if one was made."""
    import numpy as np

    from scanner.io.session import read_session
    from scanner.report.html import write_html_report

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
                             mesh=_report_mesh(mesh, notes), notes=notes)


def _report_mesh(mesh, notes: list[str]):
    if mesh is None:
        return None
    from scanner.models.mesh import simplify

    shown = simplify(mesh, REPORT_MAX_TRIANGLES)
    if len(shown) < len(mesh):
        notes.append(f"the 3D view shows the mesh decimated to {len(shown):,} of its "
                     f"{len(mesh):,} triangles; the mesh file has them all")
    return shown.vertices, shown.triangles, shown.vertex_colors


def cmd_resume(args: argparse.Namespace) -> int:
    """``triscan resume DIR``: the same scan again, appending to the session."""
    from scanner.cli.main import cmd_scan
    from scanner.io.session import SessionWriter

    writer = SessionWriter(args.session, resume=True)
    try:
        session = writer.session
        for problem in session.problems:
            print(f"note: {problem}", file=sys.stderr)
        stored = dict(session.info.get("args") or {})
        if not stored:
            raise InputError(f"session {args.session}: session.json has no scan arguments "
                             "to resume with")
        ns = argparse.Namespace(**stored)
        for key in _PATH_ARGS:
            if getattr(ns, key, None) is not None:
                setattr(ns, key, Path(getattr(ns, key)))
        ns.out = args.out or Path(session.info.get("out", args.session / "scan.ply"))
        ns.calibration = session.calibration_path
        if (args.session / "devices.json").exists():
            ns.profile = args.session / "devices.json"
        ns.session = None
        ns.no_progress = args.no_progress
        if getattr(ns, "sim_faults", ""):
            # The board's faults stood for the cable that was pulled: it is back now.
            # The camera's (latency, stamp lag) are what the camera is, and stay.
            kept = [f for f in ns.sim_faults.split(",")
                    if f.strip().split("=")[0] in ("latency", "stamp_lag")]
            ns.sim_faults = ",".join(kept)
        ns.resume_writer = writer
        left = session.steps - len(writer.done)
        print(f"session {args.session}: {len(writer.done)} of {session.steps} steps on disk, "
              f"{left} to scan", file=sys.stderr)
        return cmd_scan(ns)
    finally:
        writer.close()


def cmd_reconstruct(args: argparse.Namespace) -> int:
    """``triscan reconstruct DIR``: points from the recorded steps, with new settings."""
    from scanner.cli.main import _output, _progress_bar
    from scanner.cli.models import ModelSteps
    from scanner.io.calibration_file import Calibration
    from scanner.io.session import read_session
    from scanner.models.cloud import estimate_normals, render_preview, write_ply
    from scanner.pipeline.laser_scan import laser_names
    from scanner.pipeline.reprocess import session_cloud, settings_from_dict

    session = read_session(args.session)
    for problem in session.problems:
        print(f"note: {problem}", file=sys.stderr)
    out = _output(args.out or args.session / "reconstructed.ply", ".ply",
                  "the point cloud is written as PLY")
    preview = args.preview or out.with_suffix(".png")
    models = ModelSteps.from_args(args, out)
    calibration = Calibration.load(args.calibration or session.calibration_path)
    changes: dict[str, Any] = {}
    for opt, name in (("min_z", "min_z_mm"), ("max_radius", "max_radius_mm"),
                      ("max_height", "max_height_mm")):
        if getattr(args, opt) is not None:
            changes[name] = getattr(args, opt)
    line = {k: getattr(args, k) for k in ("min_contrast", "max_width")
            if getattr(args, k) is not None}
    if session.mode == "laser":
        if args.max_gap is not None or args.max_error is not None or args.stride is not None:
            raise InputError("--max-gap, --max-error and --stride are for structured sessions")
        if args.lasers:
            changes["lasers"] = laser_names(args.lasers, [las.name for las in
                                                          calibration.lasers])
        changes.update(line)
    else:
        if line or args.lasers:
            raise InputError("--lasers, --min-contrast and --max-width are for laser sessions")
        for opt, name in (("max_gap", "max_gap_mm"), ("max_error", "max_error_px"),
                          ("stride", "stride")):
            if getattr(args, opt) is not None:
                changes[name] = getattr(args, opt)
    settings = settings_from_dict(session.mode, session.info["settings"], **changes)
    if line and not session.info.get("keep_frames"):
        raise InputError(f"session {args.session} kept no frames, so the stripes cannot be "
                         "extracted again (scan with --keep-frames); the other settings can "
                         "change")
    t0 = time.perf_counter()
    bar = _progress_bar(len(session.records), disabled=args.no_progress, desc="reconstructing")
    try:
        cloud = session_cloud(session, calibration, settings, from_frames=bool(line),
                              progress=lambda d, n: bar.update(1))
    finally:
        bar.close()
    cloud = estimate_normals(cloud)
    write_ply(cloud, out)
    render_preview(cloud, preview)
    print(f"{len(cloud)} points from {len(session.records)} of {session.steps} steps written "
          f"to {out}; preview {preview}; {time.perf_counter() - t0:.1f} s", file=sys.stderr)

    def report(mesh=None, shown=None) -> Path:
        return write_session_report(args.session, out.with_suffix(".html"), cloud,
                                    calibration, preview,
                                    title=f"triscan reconstruct {args.session}", mesh=mesh,
                                    shown=shown)

    page = report()  # first, so that a failed merge or mesh still leaves the cloud's report
    mesh, model_cloud = models.run(cloud, out, lambda line: print(line, file=sys.stderr))
    if mesh is not None or model_cloud is not cloud:
        page = report(mesh, model_cloud)
    print(f"report {page}", file=sys.stderr)
    return 0
