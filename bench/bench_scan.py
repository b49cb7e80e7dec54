"""Full-size accuracy and speed benchmark of a simulated laser scan.

Default scene: 1280x960 camera, objects about 100 mm across about 300 mm from
the camera, noise on.  For each object it scans a full turn and prints, against
the simulator's ground truth:

* triscan's error (RMS, p95 distance from the true surface) and coverage;
* from the same frames, the error of Horus' method as Horus runs it by default
  (:func:`scanner.processing.laser.extract_line_baseline`: laser-off frame
  subtracted, threshold 50, 5x5 box blur, window +-8 px, centre of mass, SGF
  along the rows; no undistortion, Horus' ``use_distortion`` default) and the
  ratio Horus / triscan;
* two more rows from the same frames: Horus on the raw laser-on frame (its
  "remove background" off), and, to show what undistortion alone is worth,
  Horus' 2-D points triangulated with triscan's lens model (not a Horus mode);
* line-extraction throughput on the scan's own frames (one core), triscan's
  and Horus', and the scan's wall time split into rendering and triscan's own
  processing (the baselines' work during the scan is timed and left out).

Simulator realism (``--realism``; each run prints which one produced its figures):

``webcam`` (the default)
    :func:`sim.realism.apply_realism`: a 3.7 mm f/2 webcam lens focused at
    300 mm (depth of field, vignetting), 6000 e- full well and 5 e- read noise,
    MJPG 4:2:2 at quality 85, a 650 nm single-mode diode line laser forming
    fully developed speckle through the lens pupil, a semi-glossy table whose
    mirror image of the laser lights the object from below; lens distortion
    (k1 = -0.09), textured matte objects.  Speckle bounds the point error
    here (see ``bench/bench_realism.py`` for the Dorsch-Haeusler limit).
``ideal``
    The method's floor: shot and read noise, 0.6 px optical blur, gamma 2.2,
    lens distortion, textured objects; no laser speckle, no JPEG.  The README's
    figures up to 2026-12-16 were measured with it.

Run: ``python bench/bench_scan.py [--objects vase,star,cube] [--steps 720]
[--realism webcam|ideal]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import cv2
import numpy as np

import scanner
from scanner.processing.geometry import CameraModel
from scanner.processing.laser import extract_line, extract_line_baseline
from scanner.processing.triangulate import camera_to_object, triangulate_laser
from sim.realism import REALISMS
from sim.truth import evaluate, surface_distances


def bench_object(name: str, steps: int, seed: int, realism: str) -> dict[str, float]:
    rig = scanner.open_rig(scanner.SimulatorOptions(object=name, seed=seed, realism=realism))
    cal = rig.exact_calibration()
    settings = scanner.ScanSettings(steps=steps)
    pinhole = CameraModel(cal.camera.matrix, np.zeros(5), cal.camera.size)
    horus_pts: list[np.ndarray] = []
    raw_pts: list[np.ndarray] = []
    undist_pts: list[np.ndarray] = []
    kept_frames: list[tuple[np.ndarray, np.ndarray]] = []

    def keep(line, model, las, angle, sink):
        if len(line):
            pts = camera_to_object(triangulate_laser(line.pixels, model, las.plane),
                                   cal.table_to_camera, angle)
            # The same point-cloud bounds as triscan's scan (Horus has its own ROI).
            ok = (np.isfinite(pts).all(axis=1) & (pts[:, 2] >= settings.min_z_mm)
                  & (np.hypot(pts[:, 0], pts[:, 1]) <= settings.max_radius_mm))
            sink.append(pts[ok])

    hook_seconds = [0.0]  # the benchmark's own work inside the scan, not triscan's

    def hook(step, angle, off, ons):
        t = time.perf_counter()
        for las, on in ons:
            # Horus as it scans: background (laser-off frame) removed, no undistortion
            # (the pinhole model with the same intrinsics).
            horus = extract_line_baseline(on.image, off.image)
            keep(horus, pinhole, las, angle, horus_pts)
            keep(horus, cal.camera, las, angle, undist_pts)
            keep(extract_line_baseline(on.image), pinhole, las, angle, raw_pts)
            if len(kept_frames) < 16 and step % max(1, steps // 16) == 0:
                kept_frames.append((on.image, off.image))
        hook_seconds[0] += time.perf_counter() - t

    t0 = time.perf_counter()
    result = scanner.ScanJob(rig, cal, settings, frame_hook=hook).run()
    if not result.complete:
        raise SystemExit(f"bench_scan: the scan of {name} stopped: {result.stopped_by}")
    wall = time.perf_counter() - t0 - hook_seconds[0]
    render = rig.simulation_seconds
    acc = evaluate(rig.rig, rig.obj, result.cloud.points, samples=30000, seed=seed)
    rows = {label: _errors(rig, pts) for label, pts in (
        ("Horus (off subtracted, defaults)", horus_pts),
        ("Horus, raw frame (no off)", raw_pts),
        ("Horus points + triscan undistortion", undist_pts))}

    cv2.setNumThreads(1)
    fps, horus_fps = _fps([lambda on, off: extract_line(on, off, settings.line),
                           extract_line_baseline], kept_frames)
    cv2.setNumThreads(0)
    rig.close()

    print(f"\n== {name}: {steps} steps, 2 lasers, {rig.rig.camera.width}x"
          f"{rig.rig.camera.height}, noise on, {realism} realism ==")
    print(f"triscan : {acc.summary()}")
    for label, (pts, rms, p95) in rows.items():
        print(f"{label}: {len(pts)} points: RMS {rms:.4f} mm, p95 {p95:.4f} mm; ratio to "
              f"triscan RMS {rms / acc.rms_mm:.1f}x, p95 {p95 / acc.p95_mm:.1f}x")
    print(f"line extraction: {fps:.1f} frames/s on one core, Horus' {horus_fps:.1f} frames/s "
          f"(ratio {fps / horus_fps:.2f}; median of 3 x {len(kept_frames)} scan frames)")
    print(f"scan wall time {wall:.1f} s (less {hook_seconds[0]:.1f} s of the benchmark's "
          f"baseline work) = rendering {render:.1f} s + triscan {wall - render:.1f} s "
          f"(moves {result.seconds['move']:.1f} s, processing "
          f"{result.seconds['process'] - hook_seconds[0]:.1f} s); "
          f"{(wall - render) / steps * 1000:.1f} ms of triscan time per step")
    ok = acc.rms_mm <= 0.10 and acc.p95_mm <= 0.25 and acc.coverage >= 0.90
    print("targets (RMS <= 0.10, p95 <= 0.25, coverage >= 90 %):", "met" if ok else "NOT met")
    return {"rms": acc.rms_mm, "p95": acc.p95_mm, "coverage": acc.coverage, "ok": ok,
            "points": len(result.cloud.points), "rows": rows, "fps": fps, "horus_fps": horus_fps}


def _fps(fns, frames: list[tuple[np.ndarray, np.ndarray]]) -> list[float]:
    """Frames per second of each ``fn(on, off)``: median of 3 passes over ``frames``.

    The passes alternate between the functions, so a change in the machine's load
    affects each alike and their ratio stays fair.
    """
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(3):
        for k, fn in enumerate(fns):
            t = time.perf_counter()
            for on, off in frames:
                fn(on, off)
            times[k].append((time.perf_counter() - t) / len(frames))
    return [1.0 / statistics.median(t) for t in times]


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
    parser.add_argument("--realism", choices=REALISMS, default="webcam",
                        help="simulator image formation (default webcam)")
    args = parser.parse_args()
    results = {name: bench_object(name, args.steps, args.seed, args.realism)
               for name in args.objects.split(",")}
    print(f"\nsummary ({args.realism} realism, {args.steps} steps):")
    for name, r in results.items():
        print(f"  {name:10s} RMS {r['rms']:.4f} mm  p95 {r['p95']:.4f} mm  "
              f"coverage {100 * r['coverage']:.1f} %  {'met' if r['ok'] else 'NOT met'}")
    print("\n| object | points | RMS | p95 | coverage | Horus points | Horus RMS (ratio) "
          "| Horus p95 (ratio) | Horus raw frame RMS (ratio) | Horus + undistortion RMS (ratio) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        (hp, hr, h95), (_, rr, _), (_, ur, _) = r["rows"].values()
        print(f"| {name} | {r['points'] / 1e3:.0f}k | {r['rms']:.3f} mm | {r['p95']:.3f} mm | "
              f"{100 * r['coverage']:.1f} % | {len(hp) / 1e3:.0f}k | {hr:.3f} mm "
              f"({hr / r['rms']:.1f}x) | "
              f"{h95:.3f} mm ({h95 / r['p95']:.1f}x) | {rr:.2f} mm ({rr / r['rms']:.0f}x) | "
              f"{ur:.3f} mm ({ur / r['rms']:.1f}x) |")
    return 0 if all(r["ok"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
