"""``triscan devices``: list what is plugged in, show a camera, save the device profile,
measure latencies.

Split from :mod:`scanner.cli.main` to keep each file about one thing; the parser is
built by :func:`add_parser` and the commands raise :class:`~scanner.errors.TriscanError`
for the CLI's one-line error handling.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from scanner.cli.common import resolution
from scanner.errors import InputError

__all__ = ["add_parser"]


def _control(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return name.strip(), value.strip()


def _value(text: str) -> int | str:
    try:
        return int(text, 0)
    except ValueError:
        return text  # a menu label ("manual"); the camera resolves it


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``devices`` and its actions to the top-level subparsers."""
    devs = sub.add_parser("devices", help="list cameras, serial ports and displays; "
                                          "show a camera; save the device profile; "
                                          "measure latencies")
    devs.add_argument("--all", action="store_true",
                      help="also list motherboard serial ports with nothing behind them")
    devs.set_defaults(func=cmd_devices)
    acts = devs.add_subparsers(dest="action", metavar="ACTION")

    show = acts.add_parser("show", help="a camera's formats, frame sizes and controls")
    show.add_argument("device", metavar="DEVICE", help="camera node, e.g. /dev/video0")
    show.set_defaults(func=cmd_devices_show)

    st = acts.add_parser("set", help="check devices and save them in the device profile")
    st.add_argument("--profile", type=Path, metavar="FILE",
                    help="device profile (default ~/.config/triscan/devices.json)")
    st.add_argument("--port", metavar="PORT", help="serial port of the board (/dev/ttyACM0)")
    st.add_argument("--baud", type=int, default=115200, help="board baud rate (default 115200)")
    st.add_argument("--video", metavar="DEVICE", help="camera node (/dev/video0)")
    st.add_argument("--format", dest="pixel_format", metavar="FOURCC",
                    help="MJPG, YUYV, ... or auto (default: the profile's, else auto)")
    st.add_argument("--size", type=resolution, metavar="WxH", help="frame size (default: the "
                    "profile's, else the largest)")
    st.add_argument("--buffers", type=int, help="driver buffers, 2 to 32 (default 2)")
    st.add_argument("--control", type=_control, action="append", default=[], metavar="K=V",
                    help="camera control for laser/pattern frames, e.g. exposure=150 "
                         "(repeatable; names from `triscan devices show`)")
    st.add_argument("--texture-control", type=_control, action="append", default=[],
                    metavar="K=V", help="camera control for the colour frame (repeatable)")
    st.add_argument("--display", type=int, metavar="N", help="the projector's display")
    st.set_defaults(func=cmd_devices_set)

    lat = acts.add_parser("latency", help="measure the camera's frame-time lag (laser) and the "
                                          "projector's latency; store them in the profile")
    lat.add_argument("--profile", type=Path, metavar="FILE",
                     help="device profile (default ~/.config/triscan/devices.json)")
    lat.add_argument("--port", metavar="PORT", help="serial port (default: the profile's)")
    lat.add_argument("--video", metavar="DEVICE", help="camera (default: the profile's)")
    lat.add_argument("--laser", type=int, default=0, metavar="N",
                     help="laser output that lights the table (default 0)")
    lat.add_argument("--projector", action="store_true",
                     help="also measure the projector (flashes black and white)")
    lat.add_argument("--no-laser", action="store_true",
                     help="a projector-only rig: skip the laser measurement")
    lat.add_argument("--display", type=int, metavar="N", help="the projector's display")
    lat.add_argument("--sim", action="store_true", help="measure the simulator")
    lat.add_argument("--sim-faults", default="", metavar="K=V,...",
                     help="simulator faults, e.g. stamp_lag=0.15 (see `triscan scan --help`)")
    lat.set_defaults(func=cmd_devices_latency)


def cmd_devices(args: argparse.Namespace) -> int:
    """``triscan devices``: what is plugged in, honestly (an empty list says so)."""
    from scanner.devices.discovery import list_cameras, list_displays, list_serial_ports

    cameras = list_cameras()
    print("cameras (V4L2):")
    for c in cameras:
        print(f"  {c.path}  {c.card}  [{c.driver}, {c.bus}]")
    if not cameras:
        print("  none found (no /dev/video* capture device; is the webcam plugged in?)")
    ports = list_serial_ports(include_legacy=args.all)
    print("serial ports:")
    for p in ports:
        kind = f"  <- {p.kind}" if p.kind else ""
        usb = f" [USB {p.usb_id}]" if p.usb_id else ""
        print(f"  {p.device}  {p.description}{usb}{kind}")
    if not ports:
        print("  none found (no USB serial board; --all lists motherboard ports)")
    displays, why = list_displays()
    print("displays (a projector is one):")
    for d in displays:
        print(f"  --display {d.index}  {d.width}x{d.height}")
    if why:
        print(f"  {'only ' if displays else ''}{why}")
    return 0


def cmd_devices_show(args: argparse.Namespace) -> int:
    """``triscan devices show DEVICE``."""
    from scanner.devices.v4l2 import DECODABLE, V4L2Camera

    about, formats, controls = V4L2Camera.probe(args.device)
    print(f"{args.device}: {about['card']} [{about['driver']}, {about['bus']}], "
          f"now {about['current']}")
    print("formats:")
    for f in formats:
        use = "" if f.fourcc in DECODABLE else "  (triscan cannot decode it)"
        sizes = " ".join(f"{w}x{h}" for w, h in f.sizes)
        print(f"  {f.fourcc}  {f.description}{use}\n      {sizes}")
    print("controls:")
    for c in controls.values():
        print(f"  {c.describe()}")
    if not controls:
        print("  none")
    return 0


def cmd_devices_set(args: argparse.Namespace) -> int:
    """``triscan devices set``: check each named device, then save the profile."""
    from scanner.devices.controller import Controller
    from scanner.devices.hardware import load_profile
    from scanner.devices.profile import CameraProfile, ProjectorProfile, SerialProfile
    from scanner.devices.v4l2 import V4L2Camera

    if args.profile is not None and not args.profile.exists():
        from scanner.devices.profile import DeviceProfile

        profile, path = DeviceProfile(), args.profile  # a new profile file
    else:
        profile, path = load_profile(args.profile)
    if not (args.port or args.video or args.display is not None or args.control
            or args.texture_control or args.pixel_format or args.size or args.buffers):
        raise InputError("devices set: name something to save (--port, --video, --control, "
                         "--display, ...)")
    if args.port:
        with Controller(args.port, baudrate=args.baud, timeout=2.0) as board:
            info = board.identify()
        print(f"board on {args.port}: {info.name} {info.version}, protocol {info.protocol}")
        profile = dataclasses.replace(profile, serial=SerialProfile(args.port, args.baud))
    cp = profile.camera
    camera_args = (args.video, args.pixel_format, args.size, args.buffers, args.control,
                   args.texture_control)
    if any(camera_args):
        node = args.video or (cp.path if cp else None)
        if not node:
            raise InputError("devices set: camera settings need --video DEVICE (no camera in "
                             f"the profile {path})")
        keep = cp if cp is not None and cp.path == node else None
        fmt = args.pixel_format or (keep.pixel_format if keep else "auto")
        size = args.size or (keep.size if keep else None)
        buffers = args.buffers or (keep.buffers if keep else 2)
        controls = dict(keep.controls) if keep else {}
        texture = dict(keep.texture_controls) if keep else {}
        with V4L2Camera(node, pixel_format=fmt, size=size, buffers=buffers) as cam:
            # Read back what the camera kept, so the profile holds its own integer values.
            controls.update(cam.set_controls({k: _value(v) for k, v in args.control}))
            if args.texture_control:
                texture.update(cam.set_controls({k: _value(v) for k, v in args.texture_control}))
            cam.set_controls(controls)
            print(f"camera {node}: {cam.card}, {cam.pixel_format} {cam.size[0]}x{cam.size[1]}, "
                  f"{cam.buffers} buffers")
            profile = dataclasses.replace(profile, camera=CameraProfile(
                node, cam.card, cam.pixel_format, cam.size, buffers, controls, texture,
                keep.latency_s if keep else None))
    if args.display is not None:
        from scanner.devices.projector_pygame import PygameProjector

        with PygameProjector(display=args.display) as proj:
            print(f"projector: display {args.display}, {proj.size[0]}x{proj.size[1]}")
        old = profile.projector
        lat = old.latency_s if old and old.display == args.display else None
        profile = dataclasses.replace(profile, projector=ProjectorProfile(args.display, lat))
    profile.save(path)
    print(f"device profile written to {path}")
    return 0


def cmd_devices_latency(args: argparse.Namespace) -> int:
    """``triscan devices latency``: measure, print, store in the profile."""
    from scanner.devices.hardware import load_profile
    from scanner.devices.latency import measure_camera_lag
    from scanner.devices.open import open_rig
    from scanner.devices.profile import CameraProfile, ProjectorProfile
    from scanner.devices.projector_pygame import measure_latency
    from scanner.devices.rig import HardwareOptions

    if args.sim:
        return _latency_sim(args)
    profile, path = load_profile(args.profile)
    with open_rig(HardwareOptions(profile=args.profile, port=args.port, video=args.video,
                                  display=args.display, board=not args.no_laser,
                                  projector=args.projector)) as hw:
        for note in hw.notes():
            print(f"note: {note}", file=sys.stderr)
        cam = hw.camera
        if hw.has_board:
            m = measure_camera_lag(hw.controller, cam, args.laser)
            print(f"camera {cam.name}: {m.summary()}")
            cam.timestamp_lag_s = m.lag_s
            cp = profile.camera if profile.camera and profile.camera.path == cam.name else \
                CameraProfile(cam.name, cam.card, cam.pixel_format, cam.size)
            profile = dataclasses.replace(profile, camera=dataclasses.replace(cp,
                                                                             latency_s=m.lag_s))
        if hw.projector is not None:
            lat = measure_latency(hw.projector, cam)
            print(f"projector {hw.projector.name}: patterns on screen {lat * 1e3:.0f} ms after "
                  "they are sent")
            if hw.projector.display is not None:  # a screen: the profile remembers which
                profile = dataclasses.replace(
                    profile, projector=ProjectorProfile(hw.projector.display, lat))
    profile.save(path)
    print(f"device profile written to {path}")
    return 0


def _latency_sim(args: argparse.Namespace) -> int:
    """``devices latency --sim``: the same measurement on the simulator (faults to try it)."""
    from scanner.devices.latency import measure_camera_lag
    from scanner.devices.open import open_rig
    from scanner.devices.profile import CameraProfile, DeviceProfile
    from scanner.devices.rig import SimulatorOptions, parse_sim_faults

    options = SimulatorOptions(width=640, height=480, noise=False,
                               faults=parse_sim_faults(args.sim_faults))
    with open_rig(options) as rig:
        m = measure_camera_lag(rig.controller, rig.camera, args.laser)
        size = tuple(rig.camera.size)
    print(f"camera sim: {m.summary()}")
    if args.profile is not None:
        profile = DeviceProfile.load(args.profile) if args.profile.exists() else DeviceProfile()
        cam = CameraProfile("sim", "triscan simulator", "auto", size,
                            latency_s=m.lag_s)
        dataclasses.replace(profile, camera=cam).save(args.profile)
        print(f"device profile written to {args.profile}")
    else:
        print("(simulator: no profile written; give --profile FILE to keep it)", file=sys.stderr)
    return 0
