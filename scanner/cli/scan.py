"""``triscan scan``: a laser or structured-light scan on the simulator or the real scanner.

The command turns its options into a :class:`~scanner.pipeline.plan.ScanPlan`
(settings, rig, models, outputs), opens the rig, runs a
:class:`~scanner.pipeline.scan_job.ScanJob` with a progress bar listening, and
writes the files with :func:`~scanner.pipeline.scan_job.finish_scan`: the same
calls a script or the web UI makes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

from scanner.cli.common import (
    EXIT_ERROR,
    EXIT_INTERRUPTED,
    add_device_options,
    add_realism_options,
    check_output,
    positive_int,
    progress_bar,
    resolution,
    say,
)
from scanner.cli.model_options import add_model_options, model_settings
from scanner.errors import InputError, StorageError

if TYPE_CHECKING:
    from scanner.devices.rig import RigOptions
    from scanner.io.calibration_file import Calibration
    from scanner.pipeline.models import ModelSteps
    from scanner.pipeline.plan import Outputs
    from scanner.pipeline.scan_job import ScanFiles, ScanJob

__all__ = ["add_parser", "cmd_scan", "run_job"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``scan`` to the top-level subparsers."""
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
    scan.add_argument("--steps", type=positive_int,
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
    add_device_options(scan)
    scan.add_argument("--resolution", type=resolution, default=(1280, 960), metavar="WxH",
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
    scan.add_argument("--translucent", action="store_true",
                      help="laser scans of a translucent object (milky plastic, wax, skin): "
                           "correct the stripe centres for the light scattered under the "
                           "surface (on an opaque object it costs accuracy)")
    add_realism_options(scan)
    scan.add_argument("--sim-light", type=float, default=1.0, metavar="F",
                      help="simulator: room light (ambient and the lamp, which also lights the "
                           "laser-off frames) as a fraction of normal (0.05: a dark room)")
    scan.add_argument("--sim-timing", default=None, metavar="MODEL",
                      help="simulator: run on a simulated clock with device timing (webcam30: "
                           "30 frames/s, 100 ms latency, a Ciclop table); the scan's device "
                           "time is then printed")
    scan.add_argument("--pacing", choices=("auto", "stream", "wait"), default="auto",
                      help="stream: lasers, patterns and moves timed to the camera's frames; "
                           "wait: each frame waited for; auto (default): stream when the "
                           "camera streams")
    add_model_options(scan)
    scan.add_argument("--no-progress", action="store_true", help="no progress bar")
    scan.set_defaults(func=cmd_scan)


def _rig_options(args: argparse.Namespace) -> RigOptions:
    """The rig ``--sim`` and the device options describe."""
    from scanner.devices.rig import HardwareOptions, SimulatorOptions, parse_sim_faults

    structured = args.mode == "structured"
    if not args.sim:
        if args.sim_pose:
            raise InputError("--sim-pose turns the simulator's object; on a real scanner, "
                             "turn the object by hand")
        if args.sim_timing:
            raise InputError("--sim-timing is for the simulator (--sim); real devices take "
                             "the time they take")
        if args.calibration is None:
            raise InputError("--calibration FILE is needed for a real scanner (make one with "
                             "`triscan calibrate`)")
        return HardwareOptions(profile=args.profile, port=args.port, video=args.video,
                               display=args.display, projector=structured,
                               timeout_s=args.timeout)
    if args.port or args.video:
        raise InputError("--port and --video cannot be combined with --sim (the simulator has "
                         "its own board and camera)")
    lag = None
    if args.profile is not None:
        from scanner.devices.profile import DeviceProfile

        cp = DeviceProfile.load(args.profile).camera
        if cp is not None and cp.path == "sim" and cp.latency_s is not None:
            lag = cp.latency_s  # measured by `devices latency --sim`
    return SimulatorOptions(object=args.object, pose=args.sim_pose, seed=args.seed,
                            width=args.resolution[0], height=args.resolution[1],
                            noise=not args.no_noise, firmware=args.firmware,
                            projector=structured, faults=parse_sim_faults(args.sim_faults),
                            camera_lag_s=lag, timeout_s=args.timeout,
                            realism=args.sim_realism, material=args.sim_material,
                            light=args.sim_light, timing=args.sim_timing)


def cmd_scan(args: argparse.Namespace) -> int:
    """``triscan scan``: the simulator (``--sim``) or the devices of the profile."""
    # Heavy imports here, so that --help and argument errors are instant.
    from scanner.devices.open import open_rig
    from scanner.io.calibration_file import Calibration
    from scanner.pipeline.laser_scan import ScanSettings, laser_names
    from scanner.pipeline.models import ModelSteps
    from scanner.pipeline.plan import Outputs
    from scanner.pipeline.scan_job import ScanJob
    from scanner.pipeline.structured_scan import StructuredSettings
    from scanner.processing.laser import LineParams

    out = check_output(args.out, ".ply", "the point cloud is written as PLY")
    outputs = Outputs(out, args.preview)
    if args.keep_frames and not args.session:
        raise InputError("--keep-frames keeps the frames in a session: add --session DIR")
    # Before any scanning: a typo in a model option must not cost a whole scan.
    models = model_settings(args)
    steps = ModelSteps(models, out)
    options = _rig_options(args)
    with open_rig(options) as rig:
        say(rig.describe())  # its notes come as the job's warnings
        if args.calibration is None:
            cal_path = out.with_suffix(".calibration.json")
            exact = rig.exact_calibration()
            if exact is None:  # _rig_options asks real rigs for --calibration first
                raise InputError(f"{rig.describe()} has no exact calibration: give "
                                 "--calibration FILE")
            exact.save(cal_path)
            say(f"simulator's exact calibration written to {cal_path}")
        else:
            cal_path = args.calibration
        calibration = Calibration.load(cal_path)
        if args.mode == "structured":
            settings = StructuredSettings(steps=args.steps or 12, pacing=args.pacing)
        else:
            laser, texture = rig.camera_controls()
            settings = ScanSettings(
                steps=args.steps or 200,
                lasers=laser_names(args.lasers, [las.name for las in calibration.lasers]),
                laser_controls=laser, texture_controls=texture, pacing=args.pacing,
                line=LineParams(subsurface=args.translucent))
        job = ScanJob(rig, calibration, settings, session=args.session,
                      keep_frames=args.keep_frames, models=models, outputs=outputs)
        if args.session:
            say(f"session {args.session}: every step is written there as it completes "
                f"(`triscan resume {args.session}` continues an interrupted scan)")
        return run_job(job, calibration, outputs, steps, no_progress=args.no_progress)


def run_job(job: ScanJob, calibration: Calibration, outputs: Outputs, models: ModelSteps, *,
            no_progress: bool, title: str | None = None) -> int:
    """Run a scan job with a progress bar, write its files and say what happened; the exit
    status (``triscan scan`` and ``triscan resume``)."""
    from scanner.pipeline.scan_job import finish_scan

    total = job.plan.settings.steps
    bar = progress_bar(total, disabled=no_progress, initial=job.steps_before)
    job.subscribe(bar)
    # A simulator's clock (simulated seconds with --sim-timing); hardware is not opened here.
    clock = job.rig.camera.clock if job.rig.simulation_seconds is not None else None
    t0, device0 = time.perf_counter(), (0.0 if clock is None else clock.now())
    try:
        result = job.run()
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    render_s = job.rig.simulation_seconds
    timing = f"{elapsed:.1f} s" + ("" if render_s is None else
                                   f" (rendering {render_s:.1f} s, triscan "
                                   f"{elapsed - render_s:.1f} s)")
    if clock is not None and clock.simulated:
        timing += f"; device time {clock.now() - device0:.1f} s on the simulated clock"

    def written(files: ScanFiles) -> None:
        say(f"{len(files.points)} points from {result.steps_done} of {result.steps_total} "
            f"steps written to {files.cloud}; preview {files.preview}; {timing}")

    session = job.session_dir
    finish_scan(result, calibration, outputs, models=models, session_dir=session, say=say,
                title=title, written=written)
    if result.stopped_by:
        again = f"; `triscan resume {session}` continues it" if session is not None else ""
        if isinstance(result.error, StorageError):
            say(f"triscan: error: {result.stopped_by}" + (
                f" (`triscan resume {session}` continues once there is room)"
                if session is not None else ""))
        else:
            say(f"triscan: error: scan stopped: {result.stopped_by}{again}")
        return EXIT_INTERRUPTED if result.by_user else EXIT_ERROR
    return 0
