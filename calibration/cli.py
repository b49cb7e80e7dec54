"""``triscan calibrate``: the calibration routines on the command line.

Camera, turntable axis and laser planes from a printed board (``triscan
calibrate``), the board to print (``triscan calibrate board``) and the
projector (``triscan calibrate projector``).  The ``triscan`` program finds
this command through the ``triscan.commands`` entry point, as it finds the
simulator, so :mod:`scanner` never imports the calibration routines.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from calibration.cli_jobs import run_job
from calibration.laser_cli import add_laser_options
from scanner.cli.common import (
    add_device_options,
    add_realism_options,
    angles,
    check_output,
    pair,
    positive_int,
    progress_bar,
    resolution,
)
from scanner.devices.open import open_rig
from scanner.devices.rig import HardwareOptions, SimulatorOptions
from scanner.errors import InputError

__all__ = ["add_parser", "cmd_calibrate"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``calibrate`` to the ``triscan`` subparsers (the ``triscan.commands`` entry point)."""
    cal = sub.add_parser(
        "calibrate", help="calibrate camera, turntable axis and laser planes",
        description="Calibrate the scanner with a printed board: hand-held views for the camera, "
                    "then the board standing on the turntable for the axis and the lasers.")
    cal.add_argument("target", nargs="*", metavar="board | projector [CAPTURE_DIR...] | laser DIR",
                     help="'board' writes the board to print (PDF/PNG); 'projector' "
                          "calibrates a projector from structured-light captures of the board "
                          "(folders of frames, or --sim); 'laser' fits a laser plane from "
                          "photographs of the board with the stripe on it")
    cal.add_argument("--page", default="a4", choices=("a4", "letter", "a3"),
                     help="'calibrate board': paper size of the PDF (default a4)")
    cal.add_argument("--sim", action="store_true",
                     help="calibrate the rendered simulator (unattended)")
    cal.add_argument("--projector-size", type=resolution, metavar="WxH",
                     help="projector resolution, for 'calibrate projector' (--sim: 1024x768)")
    cal.add_argument("--sequence", metavar="NAME|FILE.json",
                     help="'calibrate projector' from folders: what each frame shows, a preset "
                          "(opencv-graycode, slstudio-calibration, kamino410, ...) or a "
                          "pattern-sequence file (default: OpenCV's Gray code, white, black)")
    cal.add_argument("--frames", default="*", metavar="GLOB",
                     help="'calibrate projector' from folders: only the files matching this, "
                          "e.g. 'frameSeq_*.png' (default: every image)")
    cal.add_argument("--calibration", type=Path, metavar="FILE.json",
                     help="'calibrate projector': keep this calibration's camera and turntable "
                          "(and lasers) and add the projector")
    cal.add_argument("--board", metavar="SPEC",
                     help="the printed board: chessboard:COLSxROWS:SIZEmm (inner corners) or "
                          "charuco:COLSxROWS:SQUAREmm:MARKERmm[:DICT] (squares) "
                          "(default: chessboard:9x6:15mm)")
    cal.add_argument("--origin-height", type=float, metavar="MM",
                     help="height of the board's lowest corner row above the table when it "
                          "stands there, mm (required on hardware; --sim knows its board)")
    cal.add_argument("--out", type=Path, default=Path("calibration.json"), metavar="FILE.json",
                     help="calibration file to write (default: calibration.json)")
    cal.add_argument("--report", type=Path, metavar="FILE.png",
                     help="report picture (default: --out with .png)")
    cal.add_argument("--opencv", type=Path, metavar="FILE.yaml",
                     help="also export the camera intrinsics as OpenCV FileStorage YAML")
    cal.add_argument("--from", dest="from_dir", type=Path, metavar="DIR",
                     help="re-run on images saved with --save-images (no hardware)")
    cal.add_argument("--save-images", type=Path, metavar="DIR",
                     help="write every calibration frame and a manifest to DIR")
    cal.add_argument("--camera", type=Path, metavar="FILE.json",
                     help="take the camera intrinsics from this calibration file and skip the "
                          "hand-held views")
    cal.add_argument("--views", type=positive_int, default=16,
                     help="hand-held views for the camera intrinsics (default: 16)")
    cal.add_argument("--angles", type=angles, metavar="=START:STOP:STEP",
                     help="table angles of the turntable phase, degrees, e.g. --angles=-60:60:5 "
                          "(the default)")
    cal.add_argument("--lasers", metavar="NAME[:OUTPUT],...",
                     help="lasers to calibrate and their firmware outputs "
                          "(default: left,right = outputs 0 and 1)")
    add_device_options(cal)
    cal.add_argument("--display", type=int, metavar="N",
                     help="'calibrate projector' live: the projector's display (default: "
                          "the profile's)")
    cal.add_argument("--timeout", type=float, default=2.0,
                     help="seconds to wait for each reply from the board (default: 2)")
    cal.add_argument("--seed", type=int, default=0, help="simulator random seed")
    cal.add_argument("--resolution", type=resolution, default=(1280, 960), metavar="WxH",
                     help="simulator camera resolution (default: 1280x960)")
    cal.add_argument("--no-noise", action="store_true", help="simulator: noise-free camera")
    cal.add_argument("--firmware", choices=("virtual", "simavr"), default="virtual",
                     help="simulator: virtual firmware or the real one in simavr")
    add_realism_options(cal, material=False)
    cal.add_argument("--sim-light", type=float, default=1.0, metavar="F",
                     help="simulator: room light as a fraction of normal (0.02: dark room)")
    cal.add_argument("--sim-board-at", type=pair, metavar="Y,X",
                     help="simulator: where the board stands, face y and sideways x, mm "
                          "(default -22,6)")
    cal.add_argument("--sim-laser-turn", type=float, default=0.0, metavar="DEG",
                     help="simulator: misalign the lasers, turning their fans by DEG")
    cal.add_argument("--sim-board", metavar="SPEC",
                     help="simulator: the board actually printed, if not --board's")
    cal.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_laser_options(cal)
    cal.set_defaults(func=cmd_calibrate)



def cmd_calibrate_board(args: argparse.Namespace) -> int:
    """``triscan calibrate board [--board SPEC] [--out board.pdf] [--page a4]``."""
    from calibration.board import BoardSpec
    from calibration.printout import write_board

    if len(args.target) > 1:
        raise InputError("calibrate board takes no folders")
    out = Path("board.pdf") if args.out == Path("calibration.json") else args.out
    check_output(out)
    board = BoardSpec.parse(args.board or "chessboard:9x6:15mm")
    w, h = write_board(board, out, args.page)
    print(f"board {board} written to {out} ({w:.0f}x{h:.0f} mm with its margin): print it at "
          "100 %, check the 100 mm ruler, glue it flat", file=sys.stderr)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``triscan calibrate``: capture (or read saved images), solve, write file and report."""
    if args.target:
        if args.target[0] == "board":
            return cmd_calibrate_board(args)
        if args.target[0] == "laser":
            from calibration.laser_cli import cmd_calibrate_laser

            return cmd_calibrate_laser(args, args.target[1:])
        if args.target[0] != "projector":
            raise InputError(f"calibrate: unknown target {args.target[0]!r} ('board', "
                             "'projector' or 'laser'; without a target the laser scanner is "
                             "calibrated)")
        from calibration.projector_cli import cmd_calibrate_projector

        return cmd_calibrate_projector(args, args.target[1:])
    if args.projector_size or args.calibration:
        raise InputError("--projector-size and --calibration belong to 'calibrate projector'")
    from calibration.board import BoardSpec
    from calibration.report import camera_uncertainty_text, plus_minus, write_report
    from calibration.routine import observe_folder, parse_lasers, solve
    from scanner.io.calibration_file import Calibration

    out = check_output(args.out)
    report_path = args.report or out.with_suffix(".png")
    board = BoardSpec.parse(args.board or "chessboard:9x6:15mm")
    lasers = parse_lasers(args.lasers or "left,right")
    camera = Calibration.load(args.camera).camera if args.camera else None
    t0 = time.perf_counter()
    if args.from_dir is not None:
        if args.sim or args.port:
            raise InputError("--from reads saved images: it cannot be combined with --sim/--port")
        obs, settings = observe_folder(args.from_dir)
        overrides: dict[str, object] = {}
        if args.board:
            overrides["board"] = board
        if args.lasers:
            overrides["lasers"] = lasers
        if args.origin_height is not None:
            overrides["origin_height_mm"] = args.origin_height
        if overrides:
            import dataclasses

            obs, settings = observe_folder(args.from_dir,
                                           dataclasses.replace(settings, **overrides))
        print(f"read {len(obs.views)} hand-held views and {len(obs.table)} table views from "
              f"{args.from_dir}", file=sys.stderr)
        if not obs.table:
            return _camera_only(obs, settings, args, out, report_path, t0)
        outcome = solve(obs, settings, camera=camera)
    elif not args.sim:
        if args.origin_height is None:
            raise InputError("--origin-height MM is needed: measure the height of the "
                             "board's lowest corner row above the table")
        outcome = _calibrate_hardware(args, board, lasers, camera)
    elif args.port or args.video:
        raise InputError("--port and --video cannot be combined with --sim (the simulator "
                         "has its own board and camera)")
    else:
        outcome = _calibrate_sim(args, board, lasers, camera)
    cal = outcome.calibration
    cal.save(out)
    write_report(outcome.report, report_path)
    if args.opencv:
        cal.export_opencv(args.opencv)
    q = cal.quality
    figures, lens = camera_uncertainty_text(cal.camera, q)
    print(f"camera: {figures}, reprojection {_fmt(q.get('reprojection_rms_px'), 'px')}",
          file=sys.stderr)
    if lens:
        print(f"camera distortion: {lens}", file=sys.stderr)
    tt = outcome.turntable
    print(f"turntable: axis model {tt.residual_px:.3f} px RMS ({tt.residual_mm:.3f} mm) over "
          f"{len(tt.angles_deg)} angles; direction"
          f"{plus_minus(q.get('std_axis_direction_deg'), '°')}, centre"
          f"{plus_minus(q.get('std_axis_point_mm'), 'mm')}", file=sys.stderr)
    for las in cal.lasers:
        pf = outcome.planes[las.name]
        print(f"laser {las.name}: plane residual {pf.rms_mm:.3f} mm RMS over "
              f"{int(pf.inliers.sum())} points ({100 * pf.outlier_fraction:.1f} % outliers); "
              f"normal{plus_minus(q.get(f'std_laser_{las.name}_normal_deg'), '°')}, distance"
              f"{plus_minus(q.get(f'std_laser_{las.name}_distance_mm'), 'mm')}", file=sys.stderr)
    for note in outcome.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"calibration written to {out}; report {report_path}"
          + (f"; OpenCV intrinsics {args.opencv}" if args.opencv else "")
          + f"; {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def _calibrate_sim(args: argparse.Namespace, board, lasers, camera):
    """Calibrate the simulator (unattended), as a :class:`~calibration.jobs.CalibrationJob`."""
    from calibration.board import BoardSpec
    from calibration.jobs import CalibrationJob
    from calibration.routine import CalibrationSettings, ImageStore, default_angles

    rig = open_rig(SimulatorOptions(seed=args.seed, width=args.resolution[0],
                                    height=args.resolution[1], noise=not args.no_noise,
                                    firmware=args.firmware, light=args.sim_light,
                                    laser_turn_deg=args.sim_laser_turn, timeout_s=args.timeout,
                                    realism=args.sim_realism))
    try:
        printed = BoardSpec.parse(args.sim_board) if args.sim_board else None
        placer = rig.board_placer(board, views=args.views, board_at=args.sim_board_at,
                                  printed=printed)
        height = (args.origin_height if args.origin_height is not None
                  else placer.origin_height_mm)
        settings = CalibrationSettings(board, height, lasers,
                                       angles_deg=args.angles or default_angles(),
                                       views=args.views)
        print(f"{rig.describe()}; board {board} (lowest corner row {height:.2f} mm above "
              "the table)", file=sys.stderr)
        store = (ImageStore(args.save_images, settings, rig.camera.size)
                 if args.save_images else None)
        job = CalibrationJob(rig, settings, camera=camera, store=store, placer=placer)
        bar = progress_bar(job.total, disabled=args.no_progress, desc="calibrating",
                           unit="frame")
        return run_job(job, bar=bar)
    finally:
        rig.close()


def _calibrate_hardware(args: argparse.Namespace, board, lasers, camera):
    """Calibrate the real scanner as a :class:`~calibration.jobs.CalibrationJob`, prompting
    on the terminal for each board placement."""
    from calibration.jobs import CalibrationJob
    from calibration.routine import CalibrationSettings, ImageStore, PromptPlacer, default_angles

    settings = CalibrationSettings(board, args.origin_height, lasers,
                                   angles_deg=args.angles or default_angles(), views=args.views)
    placer = PromptPlacer(args.origin_height)
    with open_rig(HardwareOptions(profile=args.profile, port=args.port, video=args.video,
                                  timeout_s=args.timeout)) as hw:
        for note in hw.notes():
            print(f"note: {note}", file=sys.stderr)
        print(f"board on {hw.controller.port}, camera {hw.camera.name} "
              f"{hw.camera.size[0]}x{hw.camera.size[1]}; board {board}", file=sys.stderr)
        store = (ImageStore(args.save_images, settings, hw.camera.size)
                 if args.save_images else None)
        job = CalibrationJob(hw, settings, camera=camera, store=store)
        return run_job(job, prompt=placer)


def _camera_only(obs, settings, args: argparse.Namespace, out: Path, report_path: Path,
                 t0: float) -> int:
    """``calibrate --from DIR`` with hand-held views only: intrinsics, as OpenCV YAML."""
    import numpy as np

    from calibration.report import ReportData, camera_uncertainty_text, write_report
    from calibration.routine import solve_camera
    from scanner.io.calibration_file import export_opencv

    intr = solve_camera(obs, settings)
    yaml = args.opencv or out.with_suffix(".yaml")
    export_opencv(intr.camera, yaml, intr.rms_px)
    figures, lens = camera_uncertainty_text(intr.camera, intr.std_quality())
    warnings = [*intr.warnings] + ([intr.coverage_hint] if intr.coverage_hint else [])
    empty = np.zeros((0, 3))
    write_report(ReportData(
        image_size=tuple(obs.image_size), corners=[d.image_points for d in obs.views],
        view_rms_px=intr.view_rms_px, view_used=intr.used, rms_px=intr.rms_px,
        coverage_hint=intr.coverage_hint, laser_residuals_mm={}, laser_rms_mm={},
        laser_outlier_fraction={}, axis_point_mm=np.zeros(3), axis_direction=np.zeros(3),
        board_origins_mm=empty, board_model_origins_mm=empty, angles_deg=np.zeros(0),
        axis_residual_mm=float("nan"),
        notes=[f"camera: {figures}", f"distortion: {lens}", *intr.rejected, *warnings]),
        report_path)
    print(f"camera: {figures}, reprojection {intr.rms_px:.3f} px RMS over "
          f"{int(intr.used.sum())} of {len(obs.views)} views", file=sys.stderr)
    print(f"camera distortion: {lens}", file=sys.stderr)
    for note in warnings:
        print(f"note: {note}", file=sys.stderr)
    print(f"no turntable views, so no calibration file: camera intrinsics written to {yaml}; "
          f"report {report_path}; {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def _fmt(value: object, unit: str) -> str:
    return "n/a (camera from file)" if value is None else f"{float(value):.3f} {unit} RMS"
