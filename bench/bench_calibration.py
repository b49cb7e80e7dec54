"""Full-size accuracy benchmark of the calibration routine on the simulator.

For each board and seed it runs the whole routine (16 hand-held views, 25
table angles, 1280x960, noise on) and prints the errors against the
simulator's true camera, laser planes and turntable axis, beside the bars of
the calibration issue.  From the same frames it also computes a plain
baseline of the kind Horus uses (the axis from one corner's circle; each laser
plane by least squares on stripe points back-projected onto each view's own
PnP board plane, no robust fit, no background test) and prints the ratio.
Finally it scans an object with the calibrated file and with the exact one
and prints both errors, their ratio, and how well the left and right laser
clouds agree.

Rigs and scans go through the public API (``scanner.open_rig``, ``scanner.ScanJob``),
the routine through the ``calibration`` package's :func:`~calibration.routine.capture`
and :func:`~calibration.routine.solve`; the truth is the simulator's
(``rig.ground_truth``, ``rig.rig``, ``rig.obj``).

Run: ``python bench/bench_calibration.py [--boards chessboard:9x6:15mm,charuco:11x8:15mm:11mm]
[--seeds 1,2] [--object vase] [--steps 200]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import scanner
from calibration.board import BoardSpec
from calibration.laser_plane import board_points
from calibration.routine import CalibrationSettings, Observations, capture, solve
from calibration.turntable import solve_board_pose
from scanner.processing.geometry import Plane
from sim.truth import evaluate, laser_agreement

BARS = {"fx_pct": 0.2, "cx_px": 1.0, "plane_deg": 0.05, "plane_mm": 0.05, "axis_deg": 0.05,
        "axis_mm": 0.1}


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(a @ b), 0.0, 1.0))))


def _plane_errors(plane: Plane, truth: Plane) -> tuple[float, float]:
    sign = np.sign(plane.normal @ truth.normal)
    return _angle(plane.normal, truth.normal), abs(sign * plane.distance - truth.distance)


def _baseline(obs: Observations, settings: CalibrationSettings, camera, truth) -> dict:
    """Horus-style: one corner's circle for the axis; per-view planes, plain least squares."""
    seen = [v for v in obs.table if v.detection.ok]
    poses = [solve_board_pose(camera, v.detection.image_points, v.detection.object_points)
             for v in seen]
    # Corner 0 of each view (board origin) traces a circle about the axis.
    pts = np.array([p.translation for p in poses])
    centre = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - centre)
    axis = vt[2]
    # Circle centre in that plane (algebraic fit).
    u = np.cross(axis, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    xy = np.stack([(pts - centre) @ u, (pts - centre) @ v], axis=1)
    a = np.column_stack([2 * xy, np.ones(len(xy))])
    sol = np.linalg.lstsq(a, (xy ** 2).sum(axis=1), rcond=None)[0]
    c3 = centre + sol[0] * u + sol[1] * v
    true_axis = truth.table_to_camera.rotation[:, 2]
    true_origin = truth.table_to_camera.translation
    # Distance between the fitted axis line and the true axis at the true origin's height.
    w = true_origin - c3
    off = w - axis * (w @ axis)
    out = {"axis_deg": _angle(axis, true_axis), "axis_mm": float(np.linalg.norm(off))}
    x0, y0, x1, y1 = settings.board.extent_mm()
    for name, _ in settings.lasers:
        parts = []
        for view, pose in zip(seen, poses, strict=True):
            # No even-background test: every stripe row.
            pix = view.raw_stripes[name]
            p, _ = board_points(pix, camera, pose, (x0, y0, x1, y1))
            parts.append(p)
        p = np.concatenate(parts)
        c = p.mean(axis=0)
        _, _, vt = np.linalg.svd(p - c)
        deg, mm = _plane_errors(Plane.from_point_normal(c, vt[2]), truth.laser(name).plane)
        out[f"{name}_deg"], out[f"{name}_mm"] = deg, mm
    return out


def bench_board(spec_text: str, seed: int, obj: str, steps: int) -> dict[str, float]:
    spec = BoardSpec.parse(spec_text)
    with scanner.open_rig(scanner.SimulatorOptions(seed=seed)) as rig:
        truth = rig.ground_truth
        placer = rig.board_placer(spec, views=16)
        settings = CalibrationSettings(spec, placer.origin_height_mm)
        t0 = time.perf_counter()
        obs = capture(rig.controller, rig.camera, placer, settings)
        t_capture = time.perf_counter() - t0
        render = rig.simulation_seconds
    t1 = time.perf_counter()
    out = solve(obs, settings)
    t_solve = time.perf_counter() - t1
    cal = out.calibration
    k, k0 = cal.camera.matrix, truth.camera.matrix
    r = {
        "fx_pct": 100 * abs(k[0, 0] / k0[0, 0] - 1), "fy_pct": 100 * abs(k[1, 1] / k0[1, 1] - 1),
        "cx_px": abs(k[0, 2] - k0[0, 2]), "cy_px": abs(k[1, 2] - k0[1, 2]),
        "reproj_px": out.intrinsics.rms_px,
        "axis_deg": _angle(cal.table_to_camera.rotation[:, 2],
                           truth.table_to_camera.rotation[:, 2]),
    }
    origin = truth.table_to_camera.inverse().apply(cal.table_to_camera.translation[None])[0]
    r["axis_mm"] = float(np.hypot(origin[0], origin[1]))
    r["origin_z_mm"] = abs(float(origin[2]))
    for las in cal.lasers:
        r[f"{las.name}_deg"], r[f"{las.name}_mm"] = _plane_errors(las.plane,
                                                                  truth.laser(las.name).plane)
        r[f"{las.name}_rms_mm"] = las.residual_mm
    base = _baseline(obs, settings, cal.camera, truth)
    r.update({f"base_{key}": val for key, val in base.items()})
    r["capture_s"], r["render_s"], r["solve_s"] = t_capture, render, t_solve

    # A scan with the calibrated file against one with the exact calibration.
    for name, c in (("truth", truth), ("cal", cal)):
        with scanner.open_rig(scanner.SimulatorOptions(object=obj, seed=seed + 100)) as scan_rig:
            res = scanner.ScanJob(scan_rig, c, scanner.ScanSettings(steps=steps)).run()
            if res.error is not None:
                raise SystemExit(f"the {obj} scan stopped: {res.stopped_by}")
            acc = evaluate(scan_rig.rig, scan_rig.obj, res.cloud.points, samples=20000,
                           seed=seed)
        agree, _ = laser_agreement(res.cloud)
        r[f"scan_{name}_rms"], r[f"scan_{name}_p95"] = acc.rms_mm, acc.p95_mm
        r[f"scan_{name}_cov"], r[f"scan_{name}_lr"] = acc.coverage, agree
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--boards", default="chessboard:9x6:15mm,charuco:11x8:15mm:11mm")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--object", default="vase")
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    for board in args.boards.split(","):
        rows = [bench_board(board, s, args.object, args.steps) for s in seeds]
        med = {key: statistics.median(r[key] for r in rows) for key in rows[0]}
        worst = {key: max(r[key] for r in rows) for key in rows[0]}
        print(f"\n== {board}: {len(seeds)} seeds, median (worst)")
        print(f"camera   fx {med['fx_pct']:.4f} % ({worst['fx_pct']:.4f}), fy "
              f"{med['fy_pct']:.4f} % ({worst['fy_pct']:.4f})  [bar {BARS['fx_pct']} %]; "
              f"cx {med['cx_px']:.3f} px ({worst['cx_px']:.3f}), cy {med['cy_px']:.3f} px "
              f"({worst['cy_px']:.3f})  [bar {BARS['cx_px']} px]; reprojection "
              f"{med['reproj_px']:.3f} px")
        print(f"axis     direction {med['axis_deg']:.4f}° ({worst['axis_deg']:.4f})  "
              f"[bar {BARS['axis_deg']}°]   baseline {med['base_axis_deg']:.4f}° "
              f"(ratio {med['base_axis_deg'] / max(med['axis_deg'], 1e-9):.1f}x)")
        print(f"axis     position {med['axis_mm']:.4f} mm ({worst['axis_mm']:.4f})  "
              f"[bar {BARS['axis_mm']} mm]   baseline {med['base_axis_mm']:.4f} mm (ratio "
              f"{med['base_axis_mm'] / max(med['axis_mm'], 1e-9):.1f}x); table-top height "
              f"{med['origin_z_mm']:.4f} mm")
        for name in ("left", "right"):
            print(f"laser {name:5s} normal {med[f'{name}_deg']:.4f}° ({worst[f'{name}_deg']:.4f})"
                  f" offset {med[f'{name}_mm']:.4f} mm ({worst[f'{name}_mm']:.4f})  [bars "
                  f"{BARS['plane_deg']}°, {BARS['plane_mm']} mm]; residual "
                  f"{med[f'{name}_rms_mm']:.4f} mm; baseline {med[f'base_{name}_deg']:.4f}° "
                  f"{med[f'base_{name}_mm']:.4f} mm (ratio "
                  f"{med[f'base_{name}_mm'] / max(med[f'{name}_mm'], 1e-9):.1f}x offset)")
        print(f"scan     {args.object} {args.steps} steps: calibrated RMS "
              f"{med['scan_cal_rms']:.4f} mm p95 {med['scan_cal_p95']:.4f} coverage "
              f"{100 * med['scan_cal_cov']:.1f} %; exact calibration RMS "
              f"{med['scan_truth_rms']:.4f} mm; ratio "
              f"{med['scan_cal_rms'] / med['scan_truth_rms']:.2f} (worst "
              f"{max(r['scan_cal_rms'] / r['scan_truth_rms'] for r in rows):.2f}) [bar 1.5]; "
              f"left/right agreement {med['scan_cal_lr']:.4f} mm ({worst['scan_cal_lr']:.4f}) "
              "[bar 0.1 mm]")
        print(f"time     capture {med['capture_s']:.1f} s (rendering {med['render_s']:.1f} s), "
              f"solve {med['solve_s']:.2f} s")


if __name__ == "__main__":
    main()
