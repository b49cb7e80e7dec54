"""Batch re-processing on Dask: speed-up with workers, the engine's overhead, worker memory.

Makes ``--sessions`` simulated laser sessions (``triscan scan --sim``, 640x480,
``--steps`` steps, other seeds, kept in ``--cache``), then, ``--repeat`` times:

* **alone**: :func:`scanner.reconstruct_files` of every session, one after the
  other in this process (the work itself, as ``triscan reconstruct`` does it
  without its start-up);
* **1 worker** and **2 workers**: :class:`scanner.BatchJob` on a fresh local
  cluster (``--force``: nothing skipped), cluster start-up included, and the
  start-up alone (a cluster started and closed).

Printed: medians; the speed-up of 2 workers over 1 (with and without the cluster's
start-up and the workers' first imports, timed on a cluster of their own); the
engine's overhead per session, ``(1-worker batch - start-up - imports - alone) /
sessions``; each worker process's peak resident memory.  With ``--mesh`` every
session is meshed too.

    python bench/bench_batch.py --sessions 8 --steps 60 --repeat 3 --mesh stl
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from scanner.pipeline.batch import STEM, BatchJob, BatchOptions
from scanner.pipeline.plan import Outputs
from scanner.pipeline.scan_job import reconstruct_files


def make_sessions(cache: Path, n: int, steps: int, resolution: str) -> list[Path]:
    """``n`` simulated sessions in ``cache`` (made once, reused by later runs)."""
    out = []
    for i in range(n):
        folder = cache / f"s{i:02d}-{steps}-{resolution}"
        if not (folder / "steps.log").is_file():
            subprocess.run([sys.executable, "-m", "scanner", "scan", "--sim", "--resolution",
                            resolution, "--steps", str(steps), "--seed", str(100 + i),
                            "--no-progress", "--session", str(folder), "--out",
                            str(cache / f"s{i:02d}.ply")], check=True, capture_output=True)
        out.append(folder)
    return out


def alone(sessions: list[Path], work: Path, mesh: str | None) -> float:
    """Seconds for every session reconstructed in this process, one after the other."""
    from scanner.pipeline.models import ModelSettings, ModelSteps

    t0 = time.perf_counter()
    for s in sessions:
        dest = work / s.name
        dest.mkdir(parents=True, exist_ok=True)
        out = dest / f"{STEM}.ply"
        models = ModelSteps(ModelSettings(mesh=None if mesh is None else
                                          dest / f"{STEM}.{mesh}"), out)
        reconstruct_files(s, Outputs(out, out.with_suffix(".png")), models=models)
    return time.perf_counter() - t0


def _warm() -> float:
    """On a worker: seconds to import what a reconstruction needs (its first session pays
    them)."""
    t0 = time.perf_counter()
    import cv2  # noqa: F401
    import open3d  # noqa: F401

    import scanner.pipeline.scan_job
    import scanner.processing.laser_kernels  # noqa: F401
    return time.perf_counter() - t0


def startup(workers: int) -> tuple[float, float]:
    """Seconds to start and close a local cluster as the batch does (TLS keys included),
    and the median seconds its workers take to import the reconstruction's modules."""
    from scanner.pipeline.batch import _Connection

    t0 = time.perf_counter()
    with _Connection(None, None, workers, workers) as client:
        client.scheduler_info()
        start = time.perf_counter() - t0
        warm = statistics.median(client.run(_warm).values())
    return start, warm


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--resolution", default="640x480")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--mesh", choices=("stl", "obj", "ply"), help="also mesh every session")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) /
                    "triscan-bench-batch", help="where the sessions are kept")
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sessions = make_sessions(args.cache, args.sessions, args.steps, args.resolution)
    print(f"{len(sessions)} sessions of {args.steps} steps at {args.resolution} "
          f"({time.perf_counter() - t0:.0f} s to make or find)")
    times: dict[str, list[float]] = {"alone": [], "start 1": [], "warm 1": [], "start 2": [],
                                     "warm 2": [], "1 worker": [], "2 workers": []}
    peaks: dict[int, list[float]] = {1: [], 2: []}
    points = 0
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            times["alone"].append(alone(sessions, Path(tmp) / f"alone{r}", args.mesh))
            for w in (1, 2):
                start, warm = startup(w)
                times[f"start {w}"].append(start)
                times[f"warm {w}"].append(warm)
                options = BatchOptions(mesh=args.mesh, out_dir=Path(tmp) / f"b{w}-{r}",
                                       force=True)
                result = BatchJob(sessions, options, workers=w).run()
                assert not result.failures, result.table()
                times["1 worker" if w == 1 else "2 workers"].append(result.seconds)
                per_worker: dict[str, float] = {}
                for o in result.outcomes:
                    per_worker[o.worker] = max(per_worker.get(o.worker, 0.0), o.peak_rss_mb)
                peaks[w].extend(per_worker.values())
                points = sum(o.points for o in result.outcomes)
            print(f"  run {r + 1}: " + ", ".join(f"{k} {v[-1]:.1f} s" for k, v in times.items()))
    med = {k: statistics.median(v) for k, v in times.items()}
    n = len(sessions)
    print(f"\nmedians of {args.repeat} runs ({points:,} points per batch"
          + (f", meshes {args.mesh}" if args.mesh else "") + "):")
    print(f"  alone, in this process  {med['alone']:7.1f} s  ({med['alone'] / n:.2f} s/session)")
    for w in (1, 2):
        key = "1 worker" if w == 1 else "2 workers"
        print(f"  batch, {key:9s}        {med[key]:7.1f} s  (cluster start-up "
              f"{med[f'start {w}']:.1f} s, then each worker's imports {med[f'warm {w}']:.1f} s)")
    work = {w: med[k] - med[f"start {w}"] - med[f"warm {w}"]
            for w, k in ((1, "1 worker"), (2, "2 workers"))}
    print(f"speed-up, 2 workers over 1: {med['1 worker'] / med['2 workers']:.2f}x; "
          f"without start-up and imports {work[1] / work[2]:.2f}x ({os.cpu_count()} cores)")
    print(f"batch on 1 worker over alone: {med['1 worker'] / med['alone']:.2f}x")
    overhead = (work[1] - med["alone"]) / n
    print(f"engine overhead per session (1 worker - start-up - imports - alone) / {n}: "
          f"{overhead * 1000:.0f} ms")
    for w in (1, 2):
        if peaks[w]:
            print(f"peak memory per worker, {w} worker{'s' if w > 1 else ''}: median "
                  f"{statistics.median(peaks[w]):.0f} MiB, max {max(peaks[w]):.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
