"""Full-size accuracy benchmark of structured light on the simulator.

1. Projector calibration: the board in ``--views`` poses under the Gray-code
   patterns (1280x960 camera, 1024x768 projector, noise on); the camera from
   the white frames.  Errors against the true projector and pose, beside the
   bars of the structured-light issue.
2. Scans with the exact calibration: one Gray code + phase-shift sequence per
   table angle, ``--steps`` angles; error of every point from the true mesh;
   also Gray code alone, to show what the phase shift adds.
3. The whole chain: the laser routine's turntable calibration on the same rig,
   then the projector calibrated with that camera, then a scan with the
   resulting file.

Rigs and scans go through the public API (``scanner.open_rig``, ``scanner.ScanJob``
with :class:`scanner.StructuredSettings`), the calibrations through the
``calibration`` package's routines; the truth is the simulator's
(``exact_calibration()``, ``rig.rig.projector_truth()``, ``rig.obj``).  The
exact-calibration scans of 3. are those of 2. (same object, steps and seed: the
simulator renders the same frames), so they are run once.

Run: ``python bench/bench_structured.py [--objects vase,star,cube] [--steps 12] [--views 8]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import scanner
from calibration.board import BoardSpec
from calibration.procam_routine import capture_procam, solve_procam
from calibration.routine import CalibrationSettings, capture, solve
from scanner.processing.structured import GrayCodeSpec
from sim.truth import evaluate

BOARD = BoardSpec.parse("chessboard:9x6:15mm")


def _rot_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


def calibrate(views: int, seed: int, base=None):
    with scanner.open_rig(scanner.SimulatorOptions(seed=seed, projector=True)) as rig:
        placer = rig.board_placer(BOARD, views=views, for_projector=True)
        t0 = time.perf_counter()
        obs = capture_procam(rig.camera, rig.projector, placer,
                             GrayCodeSpec(*rig.projector.size), BOARD, views)
        t_capture = time.perf_counter() - t0
        cal, result, _ = solve_procam(obs, BOARD, rig.projector.size, rig.camera.size,
                                      base=base)
        truth = rig.rig.projector_truth()
    return cal, result, truth, t_capture


_EXACT: dict[tuple, tuple] = {}  # (object, steps, seed, patterns) -> a scan with the truth


def scan(obj: str, steps: int, seed: int, cal=None, patterns: str = "phase"):
    key = (obj, steps, seed, patterns)
    if cal is None and key in _EXACT:
        return _EXACT[key]
    with scanner.open_rig(scanner.SimulatorOptions(object=obj, seed=seed, projector=True)) as rig:
        job = scanner.ScanJob(rig, cal or rig.exact_calibration(),
                              scanner.StructuredSettings(steps=steps, patterns=patterns))
        t0 = time.perf_counter()
        res = job.run()
        wall = time.perf_counter() - t0
        if res.error is not None:
            raise SystemExit(f"the {obj} scan stopped: {res.stopped_by}")
        acc = evaluate(rig.rig, rig.obj, res.cloud.points)
        render = rig.simulation_seconds
    out = acc, wall, render, res.seconds
    if cal is None:
        _EXACT[key] = out
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", default="vase,star,cube")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    _, res, (model, pose), t_cap = calibrate(args.views, args.seed)
    k, k0 = res.projector.matrix, model.matrix
    t, t0 = res.camera_to_projector.translation, pose.translation
    print(f"== projector calibration, {args.views} poses (camera from the white frames)")
    print(f"fx {100 * abs(k[0, 0] / k0[0, 0] - 1):.4f} %, fy "
          f"{100 * abs(k[1, 1] / k0[1, 1] - 1):.4f} % [bar 0.5 %]; principal point "
          f"({k[0, 2] - k0[0, 2]:+.2f}, {k[1, 2] - k0[1, 2]:+.2f}) px")
    print(f"translation {100 * np.linalg.norm(t - t0) / np.linalg.norm(t0):.4f} % of "
          f"{np.linalg.norm(t0):.1f} mm [bar 0.2 %]; rotation "
          f"{_rot_deg(res.camera_to_projector.rotation @ pose.rotation.T):.4f}°; reprojection "
          f"projector {res.rms_projector_px:.3f} px, camera {res.rms_camera_px:.3f} px; "
          f"capture {t_cap:.1f} s")

    print(f"\n== scans with the exact calibration, {args.steps} steps")
    for obj in args.objects.split(","):
        acc, wall, render, secs = scan(obj, args.steps, args.seed)
        gacc, _, _, _ = scan(obj, args.steps, args.seed, patterns="gray")
        print(f"{obj:6s} phase: {acc.summary()}; {wall:.1f} s ({render:.1f} s rendering, "
              f"{secs['process']:.1f} s decoding and triangulation)")
        print(f"{obj:6s} Gray code alone: RMS {gacc.rms_mm:.4f} mm, p95 {gacc.p95_mm:.4f} mm "
              f"({gacc.rms_mm / acc.rms_mm:.1f}x the phase-shift RMS) [bar 0.1 mm]")

    print("\n== the whole chain: turntable from the laser routine, projector, scan")
    with scanner.open_rig(scanner.SimulatorOptions(seed=args.seed + 1, projector=True)) as rig:
        placer = rig.board_placer(BOARD)
        settings = CalibrationSettings(BOARD, placer.origin_height_mm)
        obs = capture(rig.controller, rig.camera, placer, settings)
    base = solve(obs, settings).calibration
    full, res2, (model2, pose2), _ = calibrate(args.views, args.seed + 2, base=base)
    t2 = res2.camera_to_projector.translation
    print(f"projector fx {100 * abs(res2.projector.matrix[0, 0] / model2.matrix[0, 0] - 1):.4f} %,"
          f" translation {100 * np.linalg.norm(t2 - pose2.translation) / np.linalg.norm(t2):.4f}"
          " % with the laser routine's camera")
    for obj in args.objects.split(","):
        acc, _, _, _ = scan(obj, args.steps, args.seed, cal=full)
        exact, _, _, _ = scan(obj, args.steps, args.seed)
        print(f"{obj:6s} calibrated file: RMS {acc.rms_mm:.4f} mm, p95 {acc.p95_mm:.4f} mm; "
              f"exact {exact.rms_mm:.4f} mm ({acc.rms_mm / exact.rms_mm:.2f}x)")


if __name__ == "__main__":
    main()
