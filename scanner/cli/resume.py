"""``triscan resume DIR``: an interrupted session scanned to the end.

A session keeps the scan's settings, rig, models and outputs (a
:class:`~scanner.pipeline.plan.ScanPlan`), so resuming is
:func:`~scanner.pipeline.scan_job.resume_session`: the steps already on disk
are skipped, the rest are captured, and the cloud is built from every
recorded step.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from scanner.cli.common import check_output, say

__all__ = ["add_parser", "cmd_resume"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``resume`` to the top-level subparsers."""
    res = sub.add_parser("resume", help="continue a scan session that was interrupted")
    res.add_argument("session", type=Path, metavar="DIR", help="the session directory")
    res.add_argument("--out", type=Path, metavar="FILE.ply",
                     help="point cloud to write (default: the scan's own --out)")
    res.add_argument("--no-progress", action="store_true", help="no progress bar")
    res.set_defaults(func=cmd_resume)


def cmd_resume(args: argparse.Namespace) -> int:
    """``triscan resume DIR``: the same scan again, appending to the session."""
    from scanner.cli.scan import run_job
    from scanner.io.session import read_session
    from scanner.pipeline.models import ModelSteps
    from scanner.pipeline.plan import Outputs, ScanPlan
    from scanner.pipeline.scan_job import resume_session

    # The plan alone (session.json), to check the outputs and read the other poses before
    # any device is opened; resume_session reads the steps.
    session = read_session(args.session, steps=False)
    plan = ScanPlan.from_session(session)
    outputs = plan.outputs or Outputs(args.session / "scan.ply")
    if args.out is not None:
        outputs = Outputs(check_output(args.out, ".ply", "the point cloud is written as PLY"))
    models = ModelSteps(plan.models, outputs.cloud)
    job = resume_session(args.session, outputs=outputs)
    for problem in job.session.session.problems:
        say(f"note: {problem}")
    say(job.rig.describe())
    left = session.steps - job.steps_before
    say(f"session {args.session}: {job.steps_before} of {session.steps} steps on disk, "
        f"{left} to scan")
    return run_job(job, job.calibration, outputs, models, no_progress=args.no_progress)
