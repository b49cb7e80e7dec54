"""``triscan calibrate projector``: the projector of a projector-camera rig, from
captures of a board under structured light (folders, the simulator or the live rig)."""

from __future__ import annotations

import argparse
import sys
import time

from calibration.cli_jobs import pose_line, run_job
from scanner.cli.common import check_output, progress_bar
from scanner.devices.open import open_rig
from scanner.devices.rig import HardwareOptions, SimulatorOptions
from scanner.errors import InputError

__all__ = ["cmd_calibrate_projector"]


def cmd_calibrate_projector(args: argparse.Namespace, folders: list[str]) -> int:
    """``triscan calibrate projector CAPTURE_DIR... | --sim``."""
    import numpy as np

    from calibration.board import BoardSpec
    from calibration.jobs import ProjectorCalibrationJob
    from calibration.procam_routine import observe_folders, solve_procam
    from scanner.io.calibration_file import Calibration
    from scanner.processing.structured import GrayCodeSpec

    out = check_output(args.out)
    board = BoardSpec.parse(args.board or "chessboard:9x6:15mm")
    base = Calibration.load(args.calibration) if args.calibration else None
    t0 = time.perf_counter()
    if args.sim:
        if folders:
            raise InputError("calibrate projector: give capture folders or --sim, not both")
        rig = open_rig(SimulatorOptions(seed=args.seed, width=args.resolution[0],
                                        height=args.resolution[1], noise=not args.no_noise,
                                        projector=True))
        try:
            if args.projector_size and tuple(args.projector_size) != tuple(rig.projector.size):
                raise InputError(f"--projector-size: the simulated projector is "
                                 f"{rig.projector.size[0]}x{rig.projector.size[1]}")
            spec = GrayCodeSpec(*rig.projector.size)
            placer = rig.board_placer(board, views=args.views, for_projector=True)
            print(f"{rig.describe()}; board {board}, {args.views} poses", file=sys.stderr)
            bar = progress_bar(args.views, disabled=args.no_progress, desc="calibrating",
                                unit="pose")
            job = ProjectorCalibrationJob(rig, board, views=args.views, spec=spec, base=base,
                                          store=args.save_images, placer=placer)
            outcome = run_job(job, bar=bar)
        finally:
            rig.close()
        cal, result, notes = outcome.calibration, outcome.result, outcome.notes
    elif not folders:
        # Live on the real rig: the projector on its display, the profile's camera.
        from calibration.routine import PromptPlacer

        with open_rig(HardwareOptions(profile=args.profile, video=args.video,
                                      display=args.display, board=False,
                                      projector=True)) as hw:
            for note in hw.notes():
                print(f"note: {note}", file=sys.stderr)
            if args.projector_size and tuple(args.projector_size) != hw.projector.size:
                raise InputError(f"--projector-size: {hw.projector.name} is "
                                 f"{hw.projector.size[0]}x{hw.projector.size[1]}")
            spec = GrayCodeSpec(*hw.projector.size)
            print(f"camera {hw.camera.name}, projector {hw.projector.name}; board {board}, "
                  f"{args.views} poses", file=sys.stderr)
            job = ProjectorCalibrationJob(hw, board, views=args.views, spec=spec, base=base,
                                          store=args.save_images)
            outcome = run_job(job, prompt=PromptPlacer(0.0))
        cal, result, notes = outcome.calibration, outcome.result, outcome.notes
    else:
        from scanner.processing.structured.sequence import PRESETS, load_sequence

        if args.sequence is not None:
            if args.projector_size is not None and args.sequence not in PRESETS:
                raise InputError("--projector-size goes with a preset; a sequence file gives "
                                 "its projector size")
            spec = load_sequence(args.sequence, args.projector_size)
            size = spec.projector
        elif args.projector_size is None:
            raise InputError("calibrate projector: --projector-size WxH is needed (or "
                             "--sequence NAME|FILE)")
        else:
            spec = GrayCodeSpec(*args.projector_size)
            size = (spec.width, spec.height)
        views = observe_folders(folders, spec, board, pattern=args.frames)
        image_size = views[0].image_size
        for v in views:
            print(pose_line(v), file=sys.stderr)
        cal, result, notes = solve_procam(views, board, tuple(size), image_size, base=base)
    cal.save(out)
    k = result.projector.matrix
    t = result.camera_to_projector.translation
    if "std_fx_px" in cal.quality:  # the camera was calibrated here too
        kc, q = cal.camera.matrix, cal.quality
        print(f"camera: fx {kc[0, 0]:.2f} ± {q['std_fx_px']:.2f}, fy {kc[1, 1]:.2f} ± "
              f"{q['std_fy_px']:.2f}, cx {kc[0, 2]:.2f} ± {q['std_cx_px']:.2f}, cy "
              f"{kc[1, 2]:.2f} ± {q['std_cy_px']:.2f} px; reprojection "
              f"{q['reprojection_rms_px']:.3f} px", file=sys.stderr)
    sd = result.parameter_std
    print(f"projector: fx {k[0, 0]:.2f} ± {sd.get('fx', np.nan):.2f}, "
          f"fy {k[1, 1]:.2f} ± {sd.get('fy', np.nan):.2f}, cx {k[0, 2]:.2f} ± "
          f"{sd.get('cx', np.nan):.2f}, cy {k[1, 2]:.2f} ± {sd.get('cy', np.nan):.2f} px "
          f"(distortion ± {sd.get('distortion_px', np.nan):.2f} px at the corners); "
          f"reprojection {result.rms_projector_px:.3f} px (camera {result.rms_camera_px:.3f} px, "
          f"stereo {cal.quality['stereo_rms_px']:.3f} px); baseline {np.linalg.norm(t):.2f} "
          f"{'mm' if cal.units == 'mm' else cal.units}", file=sys.stderr)
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"calibration written to {out}; {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0
