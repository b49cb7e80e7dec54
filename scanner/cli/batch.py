"""``triscan batch reconstruct SESSION_DIR...``: many sessions re-processed on Dask, a local
cluster by default or a running scheduler (:mod:`scanner.pipeline.batch`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scanner.cli.common import EXIT_ERROR, number_type, progress_bar, say
from scanner.cli.model_options import add_mesh_options, mesh_options
from scanner.cli.reconstruct import add_reconstruct_options, reconstruct_options
from scanner.errors import InputError

__all__ = ["add_parser", "cmd_batch_reconstruct"]

_workers = number_type(int, lambda v: 1 <= v <= 4096, "must be a whole number from 1")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``batch`` (with ``batch reconstruct``) to the top-level subparsers."""
    batch = sub.add_parser("batch", help="re-process many sessions at once, on this machine "
                                         "or a Dask cluster")
    what = batch.add_subparsers(dest="batch_command", required=True, metavar="WHAT")
    rec = what.add_parser("reconstruct", help="triscan reconstruct of every session given",
                          description="Reconstruct every session as `triscan reconstruct` "
                                      "would, one Dask task per session.  Outputs: "
                                      "reconstructed.ply, .png, .html (and the mesh) in each "
                                      "session folder, or OUT/NAME/ with --out-dir; a "
                                      "session done before with the same settings is skipped.")
    rec.add_argument("sessions", type=Path, nargs="+", metavar="SESSION_DIR",
                     help="the session folders (on a cluster: paths every worker sees)")
    add_reconstruct_options(rec)
    rec.add_argument("--mesh", nargs="?", const="stl", choices=("stl", "obj", "ply"),
                     help="also a mesh of each session (default format stl)")
    add_mesh_options(rec, "mesh-")
    rec.add_argument("--out-dir", type=Path, metavar="DIR",
                     help="write each session's outputs to DIR/NAME/ (default: into the "
                          "session folder)")
    where = rec.add_mutually_exclusive_group()
    where.add_argument("--workers", type=_workers, metavar="N",
                       help="worker processes of the local Dask cluster (default: one per "
                            "core)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="a running Dask scheduler, e.g. tcp://host:8786 (see `dask "
                            "scheduler`, `dask worker`)")
    rec.add_argument("--summary", type=Path, metavar="FILE.csv",
                     help="the summary table as CSV (default: batch-summary.csv in --out-dir, "
                          "else in the current folder)")
    rec.add_argument("--force", action="store_true",
                     help="process the sessions done before with these settings again")
    rec.add_argument("--no-progress", action="store_true", help="no progress bar")
    rec.set_defaults(func=cmd_batch_reconstruct)


def cmd_batch_reconstruct(args: argparse.Namespace) -> int:
    """``triscan batch reconstruct``: run the batch, print the table, write the CSV."""
    from scanner.pipeline.batch import BatchJob, BatchOptions

    if args.calibration is not None and not args.calibration.is_file():
        raise InputError(f"--calibration {args.calibration} does not exist")
    if args.out_dir is not None:
        if args.out_dir.exists() and not args.out_dir.is_dir():
            raise InputError(f"--out-dir {args.out_dir} is not a folder")
        args.out_dir = args.out_dir.resolve()
        args.out_dir.mkdir(parents=True, exist_ok=True)
    summary = args.summary or (args.out_dir or Path.cwd()) / "batch-summary.csv"
    if summary.suffix.lower() != ".csv":
        raise InputError(f"--summary {summary}: the summary is written as CSV (.csv)")
    if not summary.parent.is_dir():
        raise InputError(f"--summary {summary}: folder {summary.parent} does not exist")
    options = BatchOptions(reconstruct=reconstruct_options(args),
                           calibration=None if args.calibration is None
                           else args.calibration.resolve(),
                           mesh=args.mesh, mesh_options=mesh_options(args, "mesh-"),
                           out_dir=args.out_dir, force=args.force)
    job = BatchJob([s.resolve() for s in args.sessions], options, workers=args.workers,
                   scheduler=args.scheduler, summary=summary)
    bar = progress_bar(len(args.sessions), disabled=args.no_progress, desc="sessions",
                       unit="session")
    job.subscribe(bar)
    try:
        result = job.run()
    finally:
        bar.close()
    print(result.table(), file=sys.stdout)
    say(f"summary {result.summary}")
    failed = result.failures
    if failed:
        say(f"triscan: error: {len(failed)} of {len(result.outcomes)} sessions failed: "
            + ", ".join(o.name for o in failed))
        return EXIT_ERROR
    return 0
