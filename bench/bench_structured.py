"""Full-size accuracy benchmark of structured light on the simulator.

1. Projector calibration: the board in ``--views`` poses under the Gray-code
   patterns (1280x960 camera, 1024x768 projector, noise on); the camera from
   the white frames.  Errors against the true projector and pose, beside the
   bars of the structured-light issue.
2. Scans with the exact calibration: one Gray code + phase-shift sequence per
   table angle, ``--steps`` angles; error of every point from the true mesh;
   also Gray code alone, to show what the phase shift adds.
   With it, the phase noise: the decoded projector coordinate of every decoded
   camera pixel minus the truth (``renderer.projector_coordinates(angle)``,
   the pattern pixel that lights the pixel's surface point), in projector
   pixels, per axis: a robust sigma (1.4826 MAD), the RMS of the pixels within
   1 px (the noise from camera noise, MJPG and the projector's 0.7 px defocus)
   and the share beyond 1 px (wrong periods and edges).  With ``--compare``,
   the same phase-shift scans under other realisms, from the same process.
3. The whole chain: the laser routine's turntable calibration on the same rig,
   then the projector calibrated with that camera, then a scan with the
   resulting file.

Every rig has ``--realism``'s image formation (default ``webcam``: the 3.7 mm
f/2 webcam lens's depth of field and vignetting, MJPG 4:2:2 at quality 85,
6000 e- full well; the projector's defocus is 0.7 px under both; ``ideal``
is the method's floor).

Rigs and scans go through the public API (``scanner.open_rig``, ``scanner.ScanJob``
with :class:`scanner.StructuredSettings`), the calibrations through the
``calibration`` package's routines; the truth is the simulator's
(``exact_calibration()``, ``rig.rig.projector_truth()``, ``rig.obj``).  The
exact-calibration scans of 3. are those of 2. (same object, steps and seed: the
simulator renders the same frames), so they are run once.

Run: ``python bench/bench_structured.py [--objects vase,star,cube] [--steps 12] [--views 8]
[--realism webcam|ideal] [--compare ideal]``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import numpy as np

import scanner
from calibration.board import BoardSpec
from calibration.procam_routine import capture_procam, solve_procam
from calibration.routine import CalibrationSettings, capture, solve
from scanner.processing.structured import GrayCodeSpec
from sim.realism import REALISMS
from sim.truth import evaluate

BOARD = BoardSpec.parse("chessboard:9x6:15mm")


def _rot_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


@dataclass
class PhaseNoise:
    """A :class:`~scanner.pipeline.laser_scan.StepSink` that keeps no session: it measures
    each step's decoded projector coordinates against the simulator's truth.

    Attributes
    ----------
    renderer : sim.render.Renderer
        The rig's renderer (the truth).
    errors : dict of str to list of arrays
        ``"x"``, ``"y"``: decoded minus true projector coordinate, projector pixels.
    """

    renderer: object
    errors: dict[str, list[np.ndarray]] = field(default_factory=lambda: {"x": [], "y": []})
    done: set[int] = field(default_factory=set)
    keep_frames: bool = False

    def record(self, step: int, data: dict[str, np.ndarray], frames: dict) -> None:
        """Compare one step's maps with the truth at its angle."""
        truth = self.renderer.projector_coordinates(float(data["angle"]))
        for k, axis in enumerate(("x", "y")):
            dec = data[f"proj_{axis}"].astype(np.float64)
            ok = data["mask"] & np.isfinite(dec) & np.isfinite(truth[..., k])
            self.errors[axis].append(dec[ok] - truth[..., k][ok])

    def close(self) -> None:
        """Nothing to close (the scan job closes its session)."""

    def summary(self) -> str:
        """Robust sigma, RMS within 1 px and share beyond 1 px per axis (projector px)."""
        parts = []
        for axis, chunks in self.errors.items():
            e = np.concatenate(chunks) if chunks else np.zeros(0)
            if len(e) == 0:
                parts.append(f"{axis}: no pixels")
                continue
            inl = np.abs(e) <= 1.0
            sigma = 1.4826 * np.median(np.abs(e - np.median(e)))
            parts.append(f"{axis}: sigma {sigma:.3f} px, RMS within 1 px "
                         f"{np.sqrt(np.mean(e[inl] ** 2)):.3f} px, beyond 1 px "
                         f"{100 * (1 - inl.mean()):.2f} % of {len(e)}")
        return "; ".join(parts)


def calibrate(views: int, seed: int, realism: str, base=None):
    with scanner.open_rig(scanner.SimulatorOptions(seed=seed, projector=True,
                                                   realism=realism)) as rig:
        placer = rig.board_placer(BOARD, views=views, for_projector=True)
        t0 = time.perf_counter()
        obs = capture_procam(rig.camera, rig.projector, placer,
                             GrayCodeSpec(*rig.projector.size), BOARD, views)
        t_capture = time.perf_counter() - t0
        cal, result, _ = solve_procam(obs, BOARD, rig.projector.size, rig.camera.size,
                                      base=base)
        truth = rig.rig.projector_truth()
    return cal, result, truth, t_capture


_EXACT: dict[tuple, tuple] = {}  # (object, steps, seed, patterns, realism) -> an exact scan


def scan(obj: str, steps: int, seed: int, realism: str, cal=None, patterns: str = "phase"):
    key = (obj, steps, seed, patterns, realism)
    if cal is None and key in _EXACT:
        return _EXACT[key]
    options = scanner.SimulatorOptions(object=obj, seed=seed, projector=True, realism=realism)
    with scanner.open_rig(options) as rig:
        # The phase-noise sink stands in for a session: it gets every step's decoded maps.
        noise = PhaseNoise(rig.renderer)
        job = scanner.ScanJob(rig, cal or rig.exact_calibration(),
                              scanner.StructuredSettings(steps=steps, patterns=patterns),
                              session=noise)
        t0 = time.perf_counter()
        res = job.run()
        wall = time.perf_counter() - t0
        if res.error is not None:
            raise SystemExit(f"the {obj} scan stopped: {res.stopped_by}")
        acc = evaluate(rig.rig, rig.obj, res.cloud.points)
        render = rig.simulation_seconds
    out = acc, wall, render, res.seconds, noise
    if cal is None:
        _EXACT[key] = out
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", default="vase,star,cube")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--realism", choices=REALISMS, default="webcam")
    ap.add_argument("--compare", default="",
                    help="other realisms (comma separated) for the phase-shift scans, e.g. ideal")
    args = ap.parse_args()
    realism = args.realism
    others = [r for r in filter(None, args.compare.split(",")) if r != realism]
    print(f"simulator realism {realism}" + (f" (phase-shift scans also {', '.join(others)})"
                                             if others else ""))

    _, res, (model, pose), t_cap = calibrate(args.views, args.seed, realism)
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

    print(f"\n== scans with the exact calibration, {args.steps} steps, {realism} realism")
    for obj in args.objects.split(","):
        acc, wall, render, secs, noise = scan(obj, args.steps, args.seed, realism)
        gacc, _, _, _, gnoise = scan(obj, args.steps, args.seed, realism, patterns="gray")
        print(f"{obj:6s} phase: {acc.summary()}; {wall:.1f} s ({render:.1f} s rendering, "
              f"{secs['process']:.1f} s decoding and triangulation)")
        print(f"{obj:6s} phase noise (decoded - true projector coordinate): {noise.summary()}")
        print(f"{obj:6s} Gray code alone: RMS {gacc.rms_mm:.4f} mm, p95 {gacc.p95_mm:.4f} mm "
              f"({gacc.rms_mm / acc.rms_mm:.1f}x the phase-shift RMS) [bar 0.1 mm]; "
              f"coordinates {gnoise.summary()}")
        for other in others:
            oacc, _, _, _, onoise = scan(obj, args.steps, args.seed, other)
            print(f"{obj:6s} phase, {other} realism: RMS {oacc.rms_mm:.4f} mm, p95 "
                  f"{oacc.p95_mm:.4f} mm ({acc.rms_mm / oacc.rms_mm:.2f}x under {realism}); "
                  f"phase noise {onoise.summary()}")

    print("\n== the whole chain: turntable from the laser routine, projector, scan")
    options = scanner.SimulatorOptions(seed=args.seed + 1, projector=True, realism=realism)
    with scanner.open_rig(options) as rig:
        placer = rig.board_placer(BOARD)
        settings = CalibrationSettings(BOARD, placer.origin_height_mm)
        obs = capture(rig.controller, rig.camera, placer, settings)
    base = solve(obs, settings).calibration
    full, res2, (model2, pose2), _ = calibrate(args.views, args.seed + 2, realism, base=base)
    t2 = res2.camera_to_projector.translation
    print(f"projector fx {100 * abs(res2.projector.matrix[0, 0] / model2.matrix[0, 0] - 1):.4f} %,"
          f" translation {100 * np.linalg.norm(t2 - pose2.translation) / np.linalg.norm(t2):.4f}"
          " % with the laser routine's camera")
    for obj in args.objects.split(","):
        acc, *_ = scan(obj, args.steps, args.seed, realism, cal=full)
        exact, *_ = scan(obj, args.steps, args.seed, realism)
        print(f"{obj:6s} calibrated file: RMS {acc.rms_mm:.4f} mm, p95 {acc.p95_mm:.4f} mm; "
              f"exact {exact.rms_mm:.4f} mm ({acc.rms_mm / exact.rms_mm:.2f}x)")


if __name__ == "__main__":
    main()
