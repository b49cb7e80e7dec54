"""The ``triscan`` command line.

Every user mistake and device failure ends in one line on stderr,
``triscan: error: ...``, and a non-zero exit status; never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from scanner.errors import InputError, TriscanError

if TYPE_CHECKING:
    from scanner.cli.models import ModelSteps

log = logging.getLogger("triscan")

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def _output(out: Path, suffix: str | None = None, why: str = "") -> Path:
    """Check an ``--out`` path before any work: its folder exists, its suffix is right."""
    if suffix is not None and out.suffix.lower() != suffix:
        raise InputError(f"--out {out}: {why}; use a {suffix} name")
    if not out.parent.exists():
        raise InputError(f"--out {out}: folder {out.parent} does not exist")
    return out


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"resolution {text} out of range")
    return w, h


def number_type(kind: type, ok: Callable[[float], bool], rule: str) -> Callable[[str], float]:
    """An argparse ``type`` reading an int or float and checking it: ``rule`` says what
    ``ok`` wants (``"must be at least 1"``), and the error adds the value given."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            what = "a whole number" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"{rule}, got {text}")
        return value

    return parse


_positive_int = number_type(int, lambda v: v >= 1, "must be at least 1")


def _angles(text: str) -> tuple[float, ...]:
    try:
        start, stop, step = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP:STEP in degrees, got {text!r}"
                                         ) from None
    if step <= 0 or stop <= start or (stop - start) / step > 720:
        raise argparse.ArgumentTypeError(f"angles {text}: need START < STOP and 0 < STEP")
    import numpy as np

    return tuple(float(a) for a in np.arange(start, stop + step * 1e-6, step))


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers A,B, got {text!r}") from None
    return a, b


def _device_options(parser: argparse.ArgumentParser) -> None:
    """``--port``, ``--video``, ``--profile``: the real devices, defaulting to the profile's."""
    parser.add_argument("--port", metavar="PORT",
                        help="serial port or URL of the scanner board (default: the device "
                             "profile's; e.g. /dev/ttyACM0)")
    parser.add_argument("--video", metavar="DEVICE",
                        help="camera node (default: the device profile's; e.g. /dev/video0)")
    parser.add_argument("--profile", type=Path, metavar="FILE",
                        help="device profile (default ~/.config/triscan/devices.json; "
                             "`triscan devices set` writes it)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="triscan",
        description="Drive a laser-turntable 3D scanner (or its simulator) and write point clouds.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-vv for serial traffic)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    scan = sub.add_parser("scan", help="scan an object on the turntable")
    scan.add_argument("--sim", action="store_true",
                      help="use the rendered simulator instead of hardware")
    scan.add_argument("--object", default="vase", metavar="NAME|FILE",
                      help="simulator: built-in object or STL/OBJ/PLY in mm (default: vase)")
    scan.add_argument("--mode", choices=("laser", "structured"), default="laser",
                      help="laser stripes, or projector patterns (Gray code; --sim simulates a "
                           "1024x768 projector beside the camera)")
    scan.add_argument("--display", type=int, metavar="N",
                      help="--mode structured on hardware: the display the projector is "
                           "(default: the profile's, else 1; 0 is the primary screen)")
    scan.add_argument("--steps", type=_positive_int,
                      help="table positions over a full turn (default: 200 laser, 12 "
                           "structured)")
    scan.add_argument("--lasers", default="left,right",
                      help="lasers to use, comma-separated (default: left,right)")
    scan.add_argument("--seed", type=int, default=0, help="simulator random seed")
    scan.add_argument("--calibration", type=Path, metavar="FILE",
                      help="calibration file (with --sim and no file given, the simulator's "
                           "exact calibration is written next to --out and used)")
    scan.add_argument("--out", type=Path, default=Path("scan.ply"), metavar="FILE.ply",
                      help="point cloud to write (default: scan.ply)")
    scan.add_argument("--preview", type=Path, metavar="FILE.png",
                      help="preview picture (default: --out with .png)")
    _device_options(scan)
    scan.add_argument("--resolution", type=_resolution, default=(1280, 960), metavar="WxH",
                      help="simulator camera resolution (default: 1280x960)")
    scan.add_argument("--no-noise", action="store_true", help="simulator: noise-free camera")
    scan.add_argument("--firmware", choices=("virtual", "simavr"), default="virtual",
                      help="simulator: the Python virtual firmware, or the real C firmware "
                           "running in simavr (needs ./install.sh's AVR tools)")
    scan.add_argument("--sim-faults", default="", metavar="K=V,...",
                      help="simulator fault injection: drop=P (lost replies), garbage=P "
                           "(corrupt bytes), stall_after=N (board hangs), latency=S (camera), "
                           "stamp_lag=S (camera stamps frames S late)")
    scan.add_argument("--timeout", type=float, default=2.0,
                      help="seconds to wait for each reply from the board (default: 2)")
    scan.add_argument("--session", type=Path, metavar="DIR",
                      help="write every step to this session directory as it completes "
                           "(`triscan resume DIR` continues an interrupted scan, "
                           "`triscan reconstruct DIR` re-processes it)")
    scan.add_argument("--keep-frames", action="store_true",
                      help="with --session: also keep the raw frames (PNG), so reconstruct "
                           "can extract the stripes again with other settings")
    scan.add_argument("--sim-pose", default="", metavar="TURNS",
                      help="simulator: turn the object before it is placed, e.g. x90 (on its "
                           "side) or x90,z30: a second pose for --merge-with")
    from scanner.cli.models import add_model_options

    add_model_options(scan)
    scan.add_argument("--no-progress", action="store_true", help="no progress bar")
    scan.set_defaults(func=cmd_scan)

    cal = sub.add_parser(
        "calibrate", help="calibrate camera, turntable axis and laser planes",
        description="Calibrate the scanner with a printed board: hand-held views for the camera, "
                    "then the board standing on the turntable for the axis and the lasers.")
    cal.add_argument("target", nargs="*", metavar="board | projector [CAPTURE_DIR...]",
                     help="'board' writes the board to print (PDF/PNG); 'projector' "
                          "calibrates a projector from Gray-code captures of the board "
                          "(folders of frames, or --sim)")
    cal.add_argument("--page", default="a4", choices=("a4", "letter", "a3"),
                     help="'calibrate board': paper size of the PDF (default a4)")
    cal.add_argument("--sim", action="store_true",
                     help="calibrate the rendered simulator (unattended)")
    cal.add_argument("--projector-size", type=_resolution, metavar="WxH",
                     help="projector resolution, for 'calibrate projector' (--sim: 1024x768)")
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
    cal.add_argument("--views", type=_positive_int, default=16,
                     help="hand-held views for the camera intrinsics (default: 16)")
    cal.add_argument("--angles", type=_angles, metavar="=START:STOP:STEP",
                     help="table angles of the turntable phase, degrees, e.g. --angles=-60:60:5 "
                          "(the default)")
    cal.add_argument("--lasers", metavar="NAME[:OUTPUT],...",
                     help="lasers to calibrate and their firmware outputs "
                          "(default: left,right = outputs 0 and 1)")
    _device_options(cal)
    cal.add_argument("--display", type=int, metavar="N",
                     help="'calibrate projector' live: the projector's display (default: "
                          "the profile's)")
    cal.add_argument("--timeout", type=float, default=2.0,
                     help="seconds to wait for each reply from the board (default: 2)")
    cal.add_argument("--seed", type=int, default=0, help="simulator random seed")
    cal.add_argument("--resolution", type=_resolution, default=(1280, 960), metavar="WxH",
                     help="simulator camera resolution (default: 1280x960)")
    cal.add_argument("--no-noise", action="store_true", help="simulator: noise-free camera")
    cal.add_argument("--firmware", choices=("virtual", "simavr"), default="virtual",
                     help="simulator: virtual firmware or the real one in simavr")
    cal.add_argument("--sim-light", type=float, default=1.0, metavar="F",
                     help="simulator: room light as a fraction of normal (0.02: dark room)")
    cal.add_argument("--sim-board-at", type=_pair, metavar="Y,X",
                     help="simulator: where the board stands, face y and sideways x, mm "
                          "(default -22,6)")
    cal.add_argument("--sim-laser-turn", type=float, default=0.0, metavar="DEG",
                     help="simulator: misalign the lasers, turning their fans by DEG")
    cal.add_argument("--sim-board", metavar="SPEC",
                     help="simulator: the board actually printed, if not --board's")
    cal.add_argument("--no-progress", action="store_true", help="no progress bar")
    cal.set_defaults(func=cmd_calibrate)

    dec = sub.add_parser("decode", help="decode a Gray-code capture folder into projector maps")
    dec.add_argument("folder", type=Path, metavar="CAPTURE_DIR",
                     help="frames in OpenCV GrayCodePattern order, then white, then black")
    dec.add_argument("--projector-size", type=_resolution, required=True, metavar="WxH",
                     help="projector resolution, e.g. 1024x768")
    dec.add_argument("--centred", action="store_true",
                     help="the patterns used centred codes (not OpenCV's)")
    dec.add_argument("--out", type=Path, default=Path("maps.npz"), metavar="FILE.npz",
                     help="maps to write (proj_x, proj_y, mask); a PNG beside it "
                          "(default: maps.npz)")
    dec.set_defaults(func=cmd_decode)

    from scanner.cli.devices import add_parser as add_devices

    add_devices(sub, _resolution)
    from scanner.cli.session import add_parser as add_session_commands

    add_session_commands(sub)
    from scanner.cli.models import add_parser as add_model_commands

    add_model_commands(sub)

    doc = sub.add_parser("doctor", help="check the set-up: permissions, udev, camera, board, "
                                        "firmware")
    doc.add_argument("--profile", type=Path, metavar="FILE",
                     help="device profile (default ~/.config/triscan/devices.json)")
    doc.set_defaults(func=cmd_doctor)

    fw = sub.add_parser("firmware", help="build or flash the board's firmware")
    fw_sub = fw.add_subparsers(dest="action", required=True, metavar="ACTION")
    build = fw_sub.add_parser("build", help="compile firmware/ (make -C firmware)")
    build.add_argument("--board", choices=("cnc_shield", "zum"), default="cnc_shield",
                       help="pin map (firmware/BOARD.md; default cnc_shield)")
    build.set_defaults(func=cmd_firmware_build)
    flash = fw_sub.add_parser("flash", help="build and flash the firmware with avrdude")
    flash.add_argument("--port", required=True, help="serial port of the Arduino Uno")
    flash.add_argument("--board", choices=("cnc_shield", "zum"), default="cnc_shield",
                       help="pin map (firmware/BOARD.md; default cnc_shield)")
    flash.set_defaults(func=cmd_firmware_flash)
    return parser


def cmd_scan(args: argparse.Namespace) -> int:
    """``triscan scan``: the simulator (``--sim``) or the devices of the profile."""
    # Heavy imports here, so that --help and argument errors are instant.
    from scanner.cli.models import ModelSteps
    from scanner.devices.controller import Controller
    from scanner.devices.plugins import load_backend, register_serial_url_handlers
    from scanner.io.calibration_file import Calibration

    out = _output(args.out, ".ply", "the point cloud is written as PLY")
    preview = args.preview or out.with_suffix(".png")
    # Before any scanning: a typo in a model option must not cost a whole scan.
    models = ModelSteps.from_args(args, out)
    register_serial_url_handlers()
    structured = args.mode == "structured"
    if not args.sim:
        from scanner.devices.hardware import open_hardware, print_notes

        if getattr(args, "sim_pose", ""):
            raise InputError("--sim-pose turns the simulator's object; on a real scanner, "
                             "turn the object by hand")
        if args.calibration is None:
            raise InputError("--calibration FILE is needed for a real scanner (make one with "
                             "`triscan calibrate`)")
        calibration = Calibration.load(args.calibration)
        with open_hardware(args.profile, port=args.port, video=args.video,
                           display=args.display, projector=structured,
                           timeout_s=args.timeout) as hw:
            print_notes(hw)
            cp = hw.profile.camera
            controls = (cp.controls, cp.texture_controls) if cp and cp.path == hw.camera.name \
                else ({}, {})
            return _scan_and_write(args, hw.controller, hw.camera, hw.projector, calibration,
                                   out, preview, controls, Path(args.calibration),
                                   hw.profile_path, models)
    if args.port or args.video:
        raise InputError("--port and --video cannot be combined with --sim (the simulator has "
                         "its own board and camera)")
    rig = load_backend("sim")(
        object=args.object, pose=getattr(args, "sim_pose", ""), seed=args.seed,
        width=args.resolution[0],
        height=args.resolution[1], noise=not args.no_noise, firmware=args.firmware,
        **({"projector": True} if structured else {}), **_sim_faults(args.sim_faults),
    )
    try:
        print(rig.describe(), file=sys.stderr)
        if args.profile is not None:
            from scanner.devices.profile import DeviceProfile

            cp = DeviceProfile.load(args.profile).camera
            if cp is not None and cp.path == "sim" and cp.latency_s is not None:
                rig.camera.timestamp_lag_s = cp.latency_s  # measured by devices latency --sim
        cal_path: Path = args.calibration or out.with_suffix(".calibration.json")
        if args.calibration is None:
            truth = rig.ground_truth
            if structured:
                import dataclasses

                from scanner.io.calibration_file import ProjectorCalibration

                model, cam_to_proj = rig.rig.projector_truth()
                truth = dataclasses.replace(
                    truth, projector=ProjectorCalibration(model, cam_to_proj, 0.0))
            truth.save(cal_path)
            print(f"simulator's exact calibration written to {cal_path}", file=sys.stderr)
        calibration = Calibration.load(cal_path)
        with Controller(rig.port, timeout=args.timeout) as controller:
            info = controller.identify()
            log.info("firmware %s %s, protocol %s", info.name, info.version, info.protocol)
            return _scan_and_write(args, controller, rig.camera, rig.projector, calibration,
                                   out, preview, ({}, {}), cal_path, args.profile, models)
    finally:
        rig.close()


def _scan_and_write(args: argparse.Namespace, controller, camera, projector, calibration,
                    out: Path, preview: Path, controls: tuple[dict, dict],
                    calibration_path: Path, profile_path: Path | None,
                    models: ModelSteps) -> int:
    """Run the laser or structured scan and write the cloud (partial if it stopped), then
    the merged cloud and mesh that were asked for (only of a complete scan).

    With a session (new or resumed) every completed step is on disk before the
    next begins, and the cloud written is built from all of the session's steps.
    """
    from scanner.cli.session import scan_sink
    from scanner.pipeline.laser_scan import ScanSettings, laser_names, run_scan

    if args.mode == "structured":
        from scanner.pipeline.structured_scan import StructuredSettings, run_structured_scan

        settings = StructuredSettings(steps=args.steps or 12)
        sink = scan_sink(args, "structured", settings, calibration_path, profile_path)

        def scan(progress):
            return run_structured_scan(controller, camera, projector, calibration,
                                       settings, progress=progress, sink=sink)
    else:
        settings = ScanSettings(
            steps=args.steps or 200,
            lasers=laser_names(args.lasers, [las.name for las in calibration.lasers]),
            laser_controls=dict(controls[0]), texture_controls=dict(controls[1]),
        )
        sink = scan_sink(args, "laser", settings, calibration_path, profile_path)

        def scan(progress):
            return run_scan(controller, camera, calibration, settings, progress=progress,
                            sink=sink)

    earlier = len(sink.done) if sink is not None else 0
    bar = _progress_bar(settings.steps, disabled=args.no_progress, initial=earlier)
    t0 = time.perf_counter()
    try:
        result = scan(lambda done, n: bar.update(1))
    finally:
        bar.close()
        if sink is not None:
            sink.close()
    elapsed = time.perf_counter() - t0
    from scanner.models.cloud import (  # Open3D: slow import
        estimate_normals,
        render_preview,
        write_ply,
    )

    points = result.cloud
    if earlier:  # resumed: the steps recorded before this run count too
        from scanner.io.session import read_session
        from scanner.pipeline.reprocess import session_cloud

        points = session_cloud(read_session(sink.folder), calibration, settings)
    cloud = estimate_normals(points)
    target = out if result.complete else out.with_suffix(".partial.ply")
    write_ply(cloud, target)
    render_preview(cloud, preview)

    def report(mesh=None, shown=None) -> None:
        if sink is not None:
            from scanner.cli.session import write_session_report

            write_session_report(sink.folder, sink.folder / "report.html", cloud, calibration,
                                 preview, title=f"triscan scan {sink.folder}", mesh=mesh,
                                 shown=shown)

    report()  # now, so that a failed merge or mesh still leaves the cloud's report
    render_s = getattr(camera, "render_seconds", None)
    timing = f"{elapsed:.1f} s" + ("" if render_s is None else
                                   f" (rendering {render_s:.1f} s, triscan "
                                   f"{elapsed - render_s:.1f} s)")
    print(f"{len(cloud)} points from {result.steps_done} of {result.steps_total} steps written "
          f"to {target}; preview {preview}; {timing}", file=sys.stderr)

    def say(line: str) -> None:
        print(line, file=sys.stderr)

    if result.complete:
        mesh, model_cloud = models.run(cloud, out, say)
        if mesh is not None or model_cloud is not cloud:
            report(mesh, model_cloud)
    elif models.merge_paths or models.mesh_path:
        say("note: no merge or mesh of an incomplete scan (" + (
            f"`triscan resume {sink.folder}` finishes the scan and then makes them)"
            if sink is not None else "scan again, with --session to be able to resume)"))
    if result.stopped_by:
        again = f"; `triscan resume {sink.folder}` continues it" if sink is not None else ""
        print(f"triscan: error: scan stopped: {result.stopped_by}{again}", file=sys.stderr)
        return EXIT_INTERRUPTED if "interrupted" in result.stopped_by else EXIT_ERROR
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    """``triscan doctor``: exit 0 when nothing needs fixing, 1 otherwise."""
    from scanner.devices.doctor import run_checks

    findings = run_checks(args.profile)
    for f in findings:
        print(f"{'ok ' if f.ok else 'FIX'}  {f.check}: {f.message}")
        if f.fix:
            print(f"     -> {f.fix}")
    bad = sum(not f.ok for f in findings)
    print(f"{bad} problem{'s' if bad != 1 else ''} found" if bad else "all checks passed")
    return EXIT_ERROR if bad else 0


def cmd_decode(args: argparse.Namespace) -> int:
    """``triscan decode CAPTURE_DIR --projector-size WxH``."""
    from scanner.processing.structured import decode_folder

    out = _output(args.out, ".npz", "the maps are written as .npz")
    t0 = time.perf_counter()
    result = decode_folder(args.folder, args.projector_size, centred=args.centred, out=out)
    print(f"{args.folder}: {result.summary()}; maps written to {out} and "
          f"{out.with_suffix('.png')}; {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def cmd_calibrate_board(args: argparse.Namespace) -> int:
    """``triscan calibrate board [--board SPEC] [--out board.pdf] [--page a4]``."""
    from calibration.board import BoardSpec
    from calibration.printout import write_board

    if len(args.target) > 1:
        raise InputError("calibrate board takes no folders")
    out = Path("board.pdf") if args.out == Path("calibration.json") else args.out
    _output(out)
    board = BoardSpec.parse(args.board or "chessboard:9x6:15mm")
    w, h = write_board(board, out, args.page)
    print(f"board {board} written to {out} ({w:.0f}x{h:.0f} mm with its margin): print it at "
          "100 %, check the 100 mm ruler, glue it flat", file=sys.stderr)
    return 0


def cmd_calibrate_projector(args: argparse.Namespace, folders: list[str]) -> int:
    """``triscan calibrate projector CAPTURE_DIR... | --sim``."""
    import numpy as np

    from calibration.board import BoardSpec
    from calibration.procam_routine import capture_procam, observe_folders, solve_procam
    from scanner.devices.plugins import load_backend
    from scanner.io.calibration_file import Calibration
    from scanner.processing.structured import GrayCodeSpec

    out = _output(args.out)
    board = BoardSpec.parse(args.board or "chessboard:9x6:15mm")
    base = Calibration.load(args.calibration) if args.calibration else None
    t0 = time.perf_counter()
    if args.sim:
        if folders:
            raise InputError("calibrate projector: give capture folders or --sim, not both")
        rig = load_backend("sim")(seed=args.seed, width=args.resolution[0],
                                  height=args.resolution[1], noise=not args.no_noise,
                                  projector=True)
        try:
            if args.projector_size and tuple(args.projector_size) != tuple(rig.projector.size):
                raise InputError(f"--projector-size: the simulated projector is "
                                 f"{rig.projector.size[0]}x{rig.projector.size[1]}")
            spec = GrayCodeSpec(*rig.projector.size)
            placer = rig.board_placer(board, views=args.views, for_projector=True)
            print(f"{rig.describe()}; board {board}, {args.views} poses", file=sys.stderr)
            bar = _progress_bar(args.views, disabled=args.no_progress, desc="calibrating",
                                unit="pose")
            try:
                views = capture_procam(rig.camera, rig.projector, placer, spec, board,
                                       args.views, store=args.save_images,
                                       progress=lambda d, n: bar.update(1))
            finally:
                bar.close()
            image_size = rig.camera.size
        finally:
            rig.close()
    elif not folders:
        # Live on the real rig: the projector on its display, the profile's camera.
        from calibration.routine import PromptPlacer
        from scanner.devices.hardware import open_hardware, print_notes

        with open_hardware(args.profile, video=args.video, display=args.display, board=False,
                           projector=True) as hw:
            print_notes(hw)
            if args.projector_size and tuple(args.projector_size) != hw.projector.size:
                raise InputError(f"--projector-size: {hw.projector.name} is "
                                 f"{hw.projector.size[0]}x{hw.projector.size[1]}")
            spec = GrayCodeSpec(*hw.projector.size)
            print(f"camera {hw.camera.name}, projector {hw.projector.name}; board {board}, "
                  f"{args.views} poses", file=sys.stderr)
            views = capture_procam(hw.camera, hw.projector, PromptPlacer(0.0), spec, board,
                                   args.views, store=args.save_images)
            image_size = hw.camera.size
    else:
        if args.projector_size is None:
            raise InputError("calibrate projector: --projector-size WxH is needed")
        spec = GrayCodeSpec(*args.projector_size)
        views = observe_folders(folders, spec, board)
        import cv2

        first = sorted(p for p in Path(folders[0]).iterdir() if p.suffix.lower() == ".png")
        img = cv2.imread(str(first[0]), cv2.IMREAD_UNCHANGED) if first else None
        if img is None:
            raise InputError(f"capture folder {folders[0]}: cannot read its first image")
        image_size = (img.shape[1], img.shape[0])
    for v in views:
        got = 0 if v.projection is None else int(v.projection.ok.sum())
        print(f"{v.name}: {v.decoded_fraction * 100:.1f} % of pixels decoded; "
              + (f"{got} of {len(v.detection.ids)} corners with projector coordinates"
                 if v.detection.ok else f"board not found: {v.detection.reason}"),
              file=sys.stderr)
    cal, result, notes = solve_procam(views, board, (spec.width, spec.height), image_size,
                                      base=base)
    cal.save(out)
    k = result.projector.matrix
    t = result.camera_to_projector.translation
    print(f"projector: fx {k[0, 0]:.2f} fy {k[1, 1]:.2f} cx {k[0, 2]:.2f} cy {k[1, 2]:.2f} px; "
          f"reprojection {result.rms_projector_px:.3f} px (camera {result.rms_camera_px:.3f} px)"
          f"; baseline {np.linalg.norm(t):.2f} mm", file=sys.stderr)
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"calibration written to {out}; {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``triscan calibrate``: capture (or read saved images), solve, write file and report."""
    if args.target:
        if args.target[0] == "board":
            return cmd_calibrate_board(args)
        if args.target[0] != "projector":
            raise InputError(f"calibrate: unknown target {args.target[0]!r} ('board' or "
                             "'projector'; without a target the laser scanner is calibrated)")
        return cmd_calibrate_projector(args, args.target[1:])
    if args.projector_size or args.calibration:
        raise InputError("--projector-size and --calibration belong to 'calibrate projector'")
    from calibration.board import BoardSpec
    from calibration.report import write_report
    from calibration.routine import (
        observe_folder,
        parse_lasers,
        solve,
    )
    from scanner.devices.plugins import register_serial_url_handlers
    from scanner.io.calibration_file import Calibration

    out = _output(args.out)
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
    else:
        register_serial_url_handlers()
        if not args.sim:
            if args.origin_height is None:
                raise InputError("--origin-height MM is needed: measure the height of the "
                                 "board's lowest corner row above the table")
            obs, settings = _calibrate_hardware(args, board, lasers, camera)
        elif args.port or args.video:
            raise InputError("--port and --video cannot be combined with --sim (the simulator "
                             "has its own board and camera)")
        else:
            obs, settings = _calibrate_sim(args, board, lasers, camera)
    if not obs.table:
        return _camera_only(obs, settings, args, out, report_path, t0)
    outcome = solve(obs, settings, camera=camera)
    cal = outcome.calibration
    cal.save(out)
    write_report(outcome.report, report_path)
    if args.opencv:
        cal.export_opencv(args.opencv)
    k = cal.camera.matrix
    print(f"camera: fx {k[0, 0]:.2f} fy {k[1, 1]:.2f} cx {k[0, 2]:.2f} cy {k[1, 2]:.2f} px, "
          f"reprojection {_fmt(cal.quality.get('reprojection_rms_px'), 'px')}", file=sys.stderr)
    print(f"turntable: axis model {outcome.turntable.residual_px:.3f} px RMS "
          f"({outcome.turntable.residual_mm:.3f} mm) over {len(outcome.turntable.angles_deg)} "
          "angles", file=sys.stderr)
    for las in cal.lasers:
        pf = outcome.planes[las.name]
        print(f"laser {las.name}: plane residual {pf.rms_mm:.3f} mm RMS over "
              f"{int(pf.inliers.sum())} points ({100 * pf.outlier_fraction:.1f} % outliers)",
              file=sys.stderr)
    for note in outcome.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"calibration written to {out}; report {report_path}"
          + (f"; OpenCV intrinsics {args.opencv}" if args.opencv else "")
          + f"; {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def _calibrate_sim(args: argparse.Namespace, board, lasers, camera):
    """Capture the calibration views on the simulator (unattended)."""
    from calibration.board import BoardSpec
    from calibration.routine import CalibrationSettings, ImageStore, capture, default_angles
    from scanner.devices.controller import Controller
    from scanner.devices.plugins import load_backend

    rig = load_backend("sim")(seed=args.seed, width=args.resolution[0],
                              height=args.resolution[1], noise=not args.no_noise,
                              firmware=args.firmware, light=args.sim_light,
                              laser_turn_deg=args.sim_laser_turn)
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
        total = (0 if camera else settings.views) + len(settings.angles_deg)
        bar = _progress_bar(total, disabled=args.no_progress, desc="calibrating",
                            unit="frame")
        with Controller(rig.port, timeout=args.timeout) as controller:
            try:
                obs = capture(controller, rig.camera, placer, settings,
                              intrinsics=camera is None, store=store,
                              progress=lambda phase, done, n: bar.update(1))
            finally:
                bar.close()
    finally:
        rig.close()
    return obs, settings


def _calibrate_hardware(args: argparse.Namespace, board, lasers, camera):
    """Capture the calibration views on the real scanner, prompting for each placement."""
    from calibration.routine import (
        CalibrationSettings,
        ImageStore,
        PromptPlacer,
        capture,
        default_angles,
    )
    from scanner.devices.hardware import open_hardware, print_notes

    settings = CalibrationSettings(board, args.origin_height, lasers,
                                   angles_deg=args.angles or default_angles(), views=args.views)
    placer = PromptPlacer(args.origin_height)
    with open_hardware(args.profile, port=args.port, video=args.video,
                       timeout_s=args.timeout) as hw:
        print_notes(hw)
        print(f"board on {hw.controller.port}, camera {hw.camera.name} "
              f"{hw.camera.size[0]}x{hw.camera.size[1]}; board {board}", file=sys.stderr)
        store = (ImageStore(args.save_images, settings, hw.camera.size)
                 if args.save_images else None)
        obs = capture(hw.controller, hw.camera, placer, settings, intrinsics=camera is None,
                      store=store)
    return obs, settings


def _camera_only(obs, settings, args: argparse.Namespace, out: Path, report_path: Path,
                 t0: float) -> int:
    """``calibrate --from DIR`` with hand-held views only: intrinsics, as OpenCV YAML."""
    import numpy as np

    from calibration.report import ReportData, write_report
    from calibration.routine import solve_camera
    from scanner.io.calibration_file import export_opencv

    intr = solve_camera(obs, settings)
    yaml = args.opencv or out.with_suffix(".yaml")
    export_opencv(intr.camera, yaml, intr.rms_px)
    empty = np.zeros((0, 3))
    write_report(ReportData(
        image_size=tuple(obs.image_size), corners=[d.image_points for d in obs.views],
        view_rms_px=intr.view_rms_px, view_used=intr.used, rms_px=intr.rms_px,
        coverage_hint=intr.coverage_hint, laser_residuals_mm={}, laser_rms_mm={},
        laser_outlier_fraction={}, axis_point_mm=np.zeros(3), axis_direction=np.zeros(3),
        board_origins_mm=empty, board_model_origins_mm=empty, angles_deg=np.zeros(0),
        axis_residual_mm=float("nan"), notes=list(intr.rejected)), report_path)
    k = intr.camera.matrix
    print(f"camera: fx {k[0, 0]:.2f} fy {k[1, 1]:.2f} cx {k[0, 2]:.2f} cy {k[1, 2]:.2f} px, "
          f"reprojection {intr.rms_px:.3f} px RMS over {int(intr.used.sum())} of "
          f"{len(obs.views)} views", file=sys.stderr)
    if intr.coverage_hint:
        print(f"note: {intr.coverage_hint}", file=sys.stderr)
    print(f"no turntable views, so no calibration file: camera intrinsics written to {yaml}; "
          f"report {report_path}; {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def _fmt(value: object, unit: str) -> str:
    return "n/a (camera from file)" if value is None else f"{float(value):.3f} {unit} RMS"


def _firmware_make(board: str, *targets: str) -> None:
    """Run ``make -C firmware BOARD=board targets...``; InputError with make's last line."""
    import shutil
    import subprocess

    folder = Path(__file__).resolve().parents[2] / "firmware"
    if not (folder / "Makefile").is_file():
        raise InputError(f"no firmware sources at {folder} (run triscan from a source checkout)")
    for tool, package in (("make", "make"), ("avr-gcc", "gcc-avr avr-libc")):
        if shutil.which(tool) is None:
            raise InputError(f"{tool} is not installed: apt install {package}")
    proc = subprocess.run(["make", "-C", str(folder), f"BOARD={board}", *targets],
                          capture_output=True, text=True)
    sys.stderr.write(proc.stdout)
    if proc.returncode != 0:
        lines = (proc.stderr.strip() or proc.stdout.strip() or "failed").splitlines()
        raise InputError(f"make {' '.join(targets) or 'all'} in {folder} failed: {lines[-1]}")


def cmd_firmware_build(args: argparse.Namespace) -> int:
    """``triscan firmware build``."""
    _firmware_make(args.board, "all")
    return 0


def cmd_firmware_flash(args: argparse.Namespace) -> int:
    """``triscan firmware flash --port PORT``: build, then avrdude over the bootloader."""
    import shutil

    if shutil.which("avrdude") is None:
        raise InputError("avrdude is not installed: apt install avrdude")
    if not Path(args.port).exists():
        raise InputError(f"serial port {args.port} does not exist (is the board plugged in?)")
    _firmware_make(args.board, "all", "flash", f"PORT={args.port}")
    return 0


_FAULTS = {"drop": ("drop_reply", float), "garbage": ("garbage", float),
           "stall_after": ("stall_after", int), "latency": ("latency_s", float),
           "stamp_lag": ("stamp_lag_s", float)}


def _sim_faults(text: str) -> dict[str, float | int]:
    """Parse ``--sim-faults drop=0.1,stall_after=20`` into simulator keyword arguments."""
    out: dict[str, float | int] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, _, value = item.partition("=")
        if key not in _FAULTS:
            raise InputError(f"--sim-faults: unknown fault {key!r} (known: {', '.join(_FAULTS)})")
        name, kind = _FAULTS[key]
        try:
            out[name] = kind(value)
        except ValueError:
            raise InputError(
                f"--sim-faults: {key} needs a {kind.__name__}, got {value!r}"
            ) from None
    return out


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(total: int, *, disabled: bool, desc: str = "scanning", unit: str = "step",
                  initial: int = 0):
    if disabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, dynamic_ncols=True, initial=initial)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``triscan`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except TriscanError as exc:
        print(f"triscan: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("triscan: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
