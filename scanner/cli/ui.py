"""``triscan ui``: the live web interface, served from this process.

Opens the rig (the simulator with ``--sim`` and the simulator options of
``triscan scan`` and ``triscan calibrate``; else the device profile's
hardware), starts the web server on 127.0.0.1 and prints the page's URL with
its token.  Ctrl-C stops a running job at its next step (the session stays on
disk, resumable), switches the lasers off and closes the devices.
"""

from __future__ import annotations

import argparse
import socket
from pathlib import Path

from scanner.cli.common import add_realism_options, positive_int, resolution, say
from scanner.errors import InputError

__all__ = ["add_parser", "cmd_ui"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``ui`` to the top-level subparsers."""
    ui = sub.add_parser("ui", help="the live web interface (camera, calibration, scans)",
                        description="Serve the web interface of the scanner from this "
                                    "process and print its address (with its token).")
    ui.add_argument("--host", default="127.0.0.1",
                    help="address to listen on (default 127.0.0.1: this computer only; "
                         "0.0.0.0 for the network; the token is needed either way)")
    ui.add_argument("--port", type=int, default=8765,
                    help="TCP port of the web server (default 8765; 0: any free port)")
    ui.add_argument("--sessions", type=Path, default=Path("triscan-sessions"), metavar="DIR",
                    help="folder of the sessions and calibrations the UI makes and lists "
                         "(default ./triscan-sessions)")
    ui.add_argument("--calibration", type=Path, metavar="FILE",
                    help="calibration for scans (with --sim default: the simulator's exact "
                         "one; the wizard's result replaces it)")
    ui.add_argument("--token", help="use this token instead of a random one (scripts)")
    ui.add_argument("--sim", action="store_true", help="run on the rendered simulator")
    ui.add_argument("--object", default="vase", metavar="NAME|FILE",
                    help="simulator: built-in object or mesh in mm (default vase)")
    ui.add_argument("--sim-pose", default="", metavar="TURNS",
                    help="simulator: turn the object first (x90, x90,z30)")
    ui.add_argument("--seed", type=int, default=0, help="simulator random seed")
    ui.add_argument("--resolution", type=resolution, default=(1280, 960), metavar="WxH",
                    help="simulator camera resolution (default 1280x960)")
    ui.add_argument("--no-noise", action="store_true", help="simulator: noise-free camera")
    ui.add_argument("--firmware", choices=("virtual", "simavr"), default="virtual",
                    help="simulator: the Python virtual firmware or the C firmware in simavr")
    ui.add_argument("--sim-faults", default="", metavar="K=V,...",
                    help="simulator fault injection (as `triscan scan --sim-faults`)")
    add_realism_options(ui)
    ui.add_argument("--sim-light", type=float, default=1.0, metavar="F",
                    help="simulator: room light as a fraction of normal")
    ui.add_argument("--sim-laser-turn", type=float, default=0.0, metavar="DEG",
                    help="simulator: misalign the lasers by DEG")
    ui.add_argument("--projector", action="store_true",
                    help="simulator: add the 1024x768 projector beside the camera (structured "
                         "light, projector calibration); blank, it still lights the scene "
                         "with its black level, as a real one does, so laser scans differ "
                         "slightly from `triscan scan --sim`'s")
    ui.add_argument("--timeout", type=float, default=2.0,
                    help="seconds to wait for each reply from the board (default 2)")
    ui.add_argument("--serial", metavar="PORT",
                    help="hardware: the board's serial port (default: the profile's)")
    ui.add_argument("--video", metavar="DEVICE",
                    help="hardware: the camera node (default: the profile's)")
    ui.add_argument("--display", type=int, metavar="N",
                    help="hardware: the projector's display (default: the profile's)")
    ui.add_argument("--profile", type=Path, metavar="FILE",
                    help="device profile (default ~/.config/triscan/devices.json); "
                         "'save to device profile' writes it")
    ui.add_argument("--views", type=positive_int, default=8, help=argparse.SUPPRESS)
    ui.set_defaults(func=cmd_ui)


def _rig_options(args: argparse.Namespace):  # -> RigOptions
    from scanner.devices.profile import DeviceProfile, default_profile_path
    from scanner.devices.rig import HardwareOptions, SimulatorOptions, parse_sim_faults

    if args.projector and not args.sim:
        raise InputError("--projector adds the simulator's projector; on hardware the device "
                         "profile (or --display N) names the projector")
    if args.sim:
        if args.serial or args.video:
            raise InputError("--serial and --video cannot be combined with --sim")
        return SimulatorOptions(object=args.object, pose=args.sim_pose, seed=args.seed,
                                width=args.resolution[0], height=args.resolution[1],
                                noise=not args.no_noise, firmware=args.firmware,
                                projector=args.projector, light=args.sim_light,
                                laser_turn_deg=args.sim_laser_turn,
                                faults=parse_sim_faults(args.sim_faults),
                                timeout_s=args.timeout, realism=args.sim_realism,
                                material=args.sim_material)
    path = args.profile or default_profile_path()
    projector = args.display is not None or (
        path.is_file() and DeviceProfile.load(path).projector is not None)
    return HardwareOptions(profile=args.profile, port=args.serial, video=args.video,
                           display=args.display, projector=projector,
                           timeout_s=args.timeout)


def cmd_ui(args: argparse.Namespace) -> int:
    """``triscan ui``: serve until Ctrl-C."""
    import logging

    import uvicorn

    from scanner.devices.open import open_rig
    from scanner.devices.profile import default_profile_path
    from scanner.io.calibration_file import Calibration
    from scanner.web.app import guarded
    from scanner.web.bench import Bench
    from scanner.web.plugins import load_wizard
    from scanner.web.security import is_loopback, new_token

    if not 0 <= args.port <= 65535:
        raise InputError(f"--port {args.port}: a TCP port is 0 to 65535")
    if args.sessions.exists() and not args.sessions.is_dir():
        raise InputError(f"--sessions {args.sessions}: not a folder")
    token = args.token or new_token()
    if len(token) < 16:
        raise InputError("--token: at least 16 characters")
    calibration = Calibration.load(args.calibration) if args.calibration else None
    # Bind first: a port in use is a one-line error before any device is opened.
    family = socket.AF_INET6 if ":" in args.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host, args.port))
    except OSError as exc:
        sock.close()
        raise InputError(f"--host {args.host} --port {args.port}: cannot listen there: "
                         f"{exc.strerror}") from None
    sock.listen(64)
    sock.set_inheritable(True)
    port = sock.getsockname()[1]
    rig = open_rig(_rig_options(args))
    try:
        cal_path = args.calibration
        if calibration is None:
            exact = rig.exact_calibration()
            if exact is not None:
                args.sessions.mkdir(parents=True, exist_ok=True)
                cal_path = args.sessions / "simulator.calibration.json"
                exact.save(cal_path)
                calibration = exact
        bench = Bench(rig, calibration, calibration_path=cal_path,
                      sessions_dir=args.sessions,
                      profile_path=args.profile or default_profile_path(),
                      wizard=load_wizard())
    except BaseException:
        rig.close()
        sock.close()
        raise
    shown = args.host if ":" not in args.host else f"[{args.host}]"
    if args.host in ("0.0.0.0", "::"):
        shown = "127.0.0.1"
        say(f"triscan ui: listening on every network interface (port {port}): anyone who "
            "has the address below, token included, can drive the scanner")
    elif not is_loopback(args.host):
        say(f"triscan ui: listening on {args.host}: the token keeps others out")
    say(rig.describe())
    if calibration is None:
        say("no calibration yet: calibrate from the page first")
    print(f"http://{shown}:{port}/?token={token}", flush=True)
    logging.getLogger("uvicorn.error").setLevel(logging.WARNING)
    config = uvicorn.Config(guarded(bench, token), log_level="warning", access_log=False,
                            ws="auto", timeout_graceful_shutdown=5,
                            ws_max_size=64 * 1024)
    server = uvicorn.Server(config)
    try:
        # uvicorn shuts down gracefully on Ctrl-C (the app's shutdown stops the job at its
        # next step and closes the rig), then raises KeyboardInterrupt again: exit 130.
        server.run(sockets=[sock])
    finally:
        bench.close()  # idempotent: the app's shutdown closed it already
        sock.close()
        say("triscan ui: stopped; lasers off, devices closed")
    return 0
