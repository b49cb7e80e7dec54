"""Full-size accuracy and speed benchmark of a simulated laser scan.

Default scene: 1280x960 camera, objects about 100 mm across about 300 mm from
the camera, noise on.  For each object it scans a full turn and prints, against
the simulator's ground truth:

* triscan's error (RMS, p95 distance from the true surface) and coverage;
* from the same frames, the error of a plain baseline (threshold + centre of
  mass on the raw laser-on image, no undistortion: what Horus does) and the
  ratio baseline / triscan;
* line-extraction throughput on the scan's own frames (one core), and the
  scan's wall time split into rendering and triscan's own processing.

Run: ``python bench/bench_scan.py [--objects vase,star,cube] [--steps 720]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import cv2
import numpy as np

from scanner.devices.controller import Controller
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from scanner.processing.geometry import CameraModel
from scanner.processing.laser import extract_line, extract_line_baseline
from scanner.processing.triangulate import camera_to_object, triangulate_laser
from sim.backend import create_rig
from sim.truth import evaluate, surface_distances


def bench_object(name: str, steps: int, seed: int) -> dict[str, float]:
    rig = create_rig(object=name, seed=seed)
    cal = rig.ground_truth
    settings = ScanSettings(steps=steps)
    pinhole = CameraModel(cal.camera.matrix, np.zeros(5), cal.camera.size)
    baseline_pts: list[np.ndarray] = []
    diff_baseline_pts: list[np.ndarray] = []
    kept_frames: list[tuple[np.ndarray, np.ndarray]] = []

    def hook(step, angle, off, ons):
        for las, on in ons:
            # The plain baseline on the raw frame, and (to show where the gain comes from)
            # the same on the laser-on minus laser-off difference.
            for image, sink in ((on.image, baseline_pts),
                                (cv2.subtract(on.image, off.image), diff_baseline_pts)):
                line = extract_line_baseline(image)
                if len(line):
                    # No undistortion: the pinhole model with the same intrinsics.
                    pts = camera_to_object(triangulate_laser(line.pixels, pinhole, las.plane),
                                           cal.table_to_camera, angle)
                    ok = (np.isfinite(pts).all(axis=1) & (pts[:, 2] >= settings.min_z_mm)
                          & (np.hypot(pts[:, 0], pts[:, 1]) <= settings.max_radius_mm))
                    sink.append(pts[ok])
            if len(kept_frames) < 16 and step % max(1, steps // 16) == 0:
                kept_frames.append((on.image, off.image))

    t0 = time.perf_counter()
    with Controller(rig.port) as ctl:
        result = run_scan(ctl, rig.camera, cal, settings, frame_hook=hook)
    wall = time.perf_counter() - t0
    render = rig.camera.render_seconds
    acc = evaluate(rig.rig, rig.obj, result.cloud.points, samples=30000, seed=seed)
    base, base_rms, base_p95 = _errors(rig, baseline_pts)
    dbase, dbase_rms, dbase_p95 = _errors(rig, diff_baseline_pts)

    cv2.setNumThreads(1)
    times = []
    for _ in range(3):
        t = time.perf_counter()
        for on, off in kept_frames:
            extract_line(on, off, settings.line)
        times.append((time.perf_counter() - t) / len(kept_frames))
    cv2.setNumThreads(0)
    fps = 1.0 / statistics.median(times)
    rig.close()

    print(f"\n== {name}: {steps} steps, 2 lasers, {rig.rig.camera.width}x"
          f"{rig.rig.camera.height}, noise on ==")
    print(f"triscan : {acc.summary()}")
    print(f"baseline: {len(base)} points: RMS {base_rms:.4f} mm, p95 {base_p95:.4f} mm "
          "(threshold + centre of mass, no undistortion)")
    print(f"ratio baseline/triscan: RMS {base_rms / acc.rms_mm:.1f}x, p95 "
          f"{base_p95 / acc.p95_mm:.1f}x")
    print(f"baseline on on-off difference: {len(dbase)} points: RMS {dbase_rms:.4f} mm, p95 "
          f"{dbase_p95:.4f} mm; ratio to triscan RMS {dbase_rms / acc.rms_mm:.1f}x, "
          f"p95 {dbase_p95 / acc.p95_mm:.1f}x")
    print(f"line extraction: {fps:.1f} frames/s on one core (median of 3 x "
          f"{len(kept_frames)} scan frames)")
    print(f"scan wall time {wall:.1f} s = rendering {render:.1f} s + triscan {wall - render:.1f} s "
          f"(moves {result.seconds['move']:.1f} s, processing {result.seconds['process']:.1f} s); "
          f"{(wall - render) / steps * 1000:.1f} ms of triscan time per step")
    ok = acc.rms_mm <= 0.10 and acc.p95_mm <= 0.25 and acc.coverage >= 0.90
    print("targets (RMS <= 0.10, p95 <= 0.25, coverage >= 90 %):", "met" if ok else "NOT met")
    return {"rms": acc.rms_mm, "p95": acc.p95_mm, "coverage": acc.coverage, "ok": ok}


def _errors(rig, parts: list[np.ndarray]) -> tuple[np.ndarray, float, float]:
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    err = surface_distances(rig.obj, pts)
    if len(err) == 0:
        return pts, float("inf"), float("inf")
    return pts, float(np.sqrt(np.mean(err ** 2))), float(np.percentile(err, 95))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default="vase,star,cube")
    parser.add_argument("--steps", type=int, default=720)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    results = {name: bench_object(name, args.steps, args.seed)
               for name in args.objects.split(",")}
    print("\nsummary:")
    for name, r in results.items():
        print(f"  {name:10s} RMS {r['rms']:.4f} mm  p95 {r['p95']:.4f} mm  "
              f"coverage {100 * r['coverage']:.1f} %  {'met' if r['ok'] else 'NOT met'}")
    return 0 if all(r["ok"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
