"""``triscan doctor``: the set-up problems that usually stop a first scan, each with its fix.

Every check returns :class:`Finding` objects: what was checked, whether it is
fine, and, when it is not, one sentence saying how to fix it.  Checks never
hang and never raise for a device that misbehaves (that is a finding):
opening a port, asking the firmware who it is and waiting for a camera frame
all have deadlines.

The checks are the ones users of laser turntables (Horus, FabScanPi) trip on
most: group membership, ModemManager grabbing the Arduino after plug-in, a
camera that delivers another format than the profile asks, a wrong baud rate
and a board running another firmware.
"""

from __future__ import annotations

import fnmatch
import grp
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from scanner.devices.discovery import CameraInfo, SerialPortInfo, list_cameras, list_serial_ports
from scanner.devices.firmware import udev_rule
from scanner.devices.hardware import DEFAULT_CAMERA_LAG_S, load_profile
from scanner.devices.profile import DeviceProfile
from scanner.devices.serial_lines import open_port as _open_port_at
from scanner.errors import (
    CameraBusy,
    CameraControlMissing,
    CameraFormatUnavailable,
    CameraFrameTimeout,
    CameraNotFound,
    CameraPermission,
    DeviceTimeout,
    FirmwareError,
    NotACaptureDevice,
    NoTriscanFirmware,
    PortBusy,
    PortError,
    PortPermission,
    ProtocolError,
    TriscanError,
    WrongBaud,
)

__all__ = ["CAMERA_TIMEOUT_S", "FIRMWARE_BAUD", "RULES_FILE", "SERIAL_TIMEOUT_S",
           "UDEV_RULES_DIRS", "Finding", "check_camera", "check_groups", "check_profile_camera",
           "check_serial", "check_udev", "rule_covers", "run_checks"]

#: The firmware's baud rate (firmware/PROTOCOL.md, section 1).
FIRMWARE_BAUD = 115200
#: Deadline of the firmware's replies while identifying it, seconds.
SERIAL_TIMEOUT_S = 2.0
#: Deadline of the first frame from the profile's camera, seconds.
CAMERA_TIMEOUT_S = 3.0
#: Where udev reads rules, highest precedence first (a file in /etc hides one of the same
#: name further down).
UDEV_RULES_DIRS = ("/etc/udev/rules.d", "/run/udev/rules.d", "/lib/udev/rules.d",
                   "/usr/lib/udev/rules.d")
#: The udev rules shipped with triscan (package data: a checkout's firmware/, or the wheel's).
RULES_FILE = udev_rule()


@dataclass(frozen=True)
class Finding:
    """The result of one check.

    Attributes
    ----------
    check : str
        What was checked (``"camera"``, ``"serial /dev/ttyACM0"``).
    ok : bool
        Nothing to fix.
    message : str
        What was found.
    fix : str
        One sentence to fix it (empty when ``ok``).
    """

    check: str
    ok: bool
    message: str
    fix: str = ""


# ---------------------------------------------------------------------- groups, camera


def check_groups(groups: Sequence[str] = ("video", "dialout"), *, uid: int | None = None,
                 member_gids: Sequence[int] | None = None) -> list[Finding]:
    """Whether this user may open cameras (``video``) and serial ports (``dialout``).

    Parameters
    ----------
    groups : sequence of str
        Group names to check.
    uid : int or None
        User id (default: this process's); root needs no group.
    member_gids : sequence of int or None
        Group ids the user is in (default: this process's).

    Returns
    -------
    list of Finding
        One per group.
    """
    uid = os.getuid() if uid is None else uid
    gids = set(os.getgroups() if member_gids is None else member_gids)
    out = []
    for name in groups:
        try:
            gid = grp.getgrnam(name).gr_gid
        except KeyError:
            out.append(Finding(f"group {name}", True, f"no group {name} on this system"))
            continue
        if uid == 0 or gid in gids:
            out.append(Finding(f"group {name}", True,
                               "root" if uid == 0 else f"this user is in {name}"))
        else:
            out.append(Finding(f"group {name}", False, f"this user is not in group {name}",
                               f"run 'sudo usermod -aG {name} $USER', then log out and back in"))
    return out


def check_camera(cameras: Sequence[CameraInfo] | None = None) -> list[Finding]:
    """Whether a V4L2 capture device is present and can be opened.

    Parameters
    ----------
    cameras : sequence of CameraInfo or None
        Default: the capture nodes found.

    Returns
    -------
    list of Finding
        One per camera, or one saying there is none.
    """
    cams = list_cameras() if cameras is None else list(cameras)
    if cams:
        return [Finding("camera", True, f"{c.path}: {c.card} ({c.driver})") for c in cams]
    nodes = [p for p in sorted(os.listdir("/dev")) if p.startswith("video")] \
        if os.path.isdir("/dev") else []
    if nodes:
        return [Finding("camera", False, f"/dev/{nodes[0]} exists but cannot be opened or "
                        "is not a capture device",
                        "check its permissions (group video) and that no other program "
                        "holds it")]
    return [Finding("camera", False, "no camera found (no /dev/video* capture device)",
                    "plug the webcam into a USB port directly (not a hub) and run "
                    "'triscan devices'")]


# ---------------------------------------------------------------------- udev

# One udev key: KEY or KEY{attr}, an operator, a double-quoted value.
_UDEV_KEY = re.compile(r'([A-Z_]+)(?:\{([^}]*)\})?\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"')


def _udev_lines(text: str) -> list[str]:
    """The rules of a rules file: comments and blank lines dropped, ``\\`` continuations joined."""
    out, pending = [], ""
    for raw in text.splitlines():
        line = pending + raw.strip()
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        pending = ""
        if line and not line.startswith("#"):
            out.append(line)
    return out


def _udev_value_matches(pattern: str, value: str) -> bool:
    # udev match values are shell globs with '|' for alternatives; sysfs ids are lower case.
    return any(fnmatch.fnmatchcase(value, alt.strip()) for alt in pattern.lower().split("|"))


def rule_covers(rule: str, vid: int, pid: int | None) -> bool:
    """Whether one udev rule keeps ModemManager off the USB device ``vid:pid``.

    Parameters
    ----------
    rule : str
        One rule (a line of a ``.rules`` file, continuations joined).
    vid, pid : int, int or None
        USB vendor and product id.

    Returns
    -------
    bool
        The rule matches the vendor id (``ATTRS{idVendor}==``), matches the
        product id if it names one, and sets ``ENV{ID_MM_DEVICE_IGNORE}="1"``.
    """
    keys = _UDEV_KEY.findall(rule)
    vendors = [v for k, a, op, v in keys if k in ("ATTR", "ATTRS") and a == "idVendor"
               and op == "=="]
    products = [v for k, a, op, v in keys if k in ("ATTR", "ATTRS") and a == "idProduct"
                and op == "=="]
    ignores = any(k == "ENV" and a == "ID_MM_DEVICE_IGNORE" and op in ("=", ":=") and v == "1"
                  for k, a, op, v in keys)
    if not (ignores and vendors):
        return False
    if not all(_udev_value_matches(v, f"{vid:04x}") for v in vendors):
        return False
    return all(pid is not None and _udev_value_matches(p, f"{pid:04x}") for p in products)


def _rules_files(dirs: Sequence[str | Path]) -> list[Path]:
    """The ``.rules`` files udev reads, by name; a name in an earlier dir hides later ones."""
    chosen: dict[str, Path] = {}
    for d in dirs:
        try:
            names = os.listdir(d)
        except OSError:
            continue  # absent or unreadable: udev has nothing from there either
        for name in names:
            if name.endswith(".rules"):
                chosen.setdefault(name, Path(d) / name)
    return [chosen[n] for n in sorted(chosen)]


def _install_rules_fix() -> str:
    src = RULES_FILE if RULES_FILE.exists() else Path("firmware/99-triscan.rules")
    return (f"install the rule shipped with triscan: 'sudo cp {src} /etc/udev/rules.d/ && "
            "sudo udevadm control --reload && sudo udevadm trigger', then replug the board")


def check_udev(ports: Sequence[SerialPortInfo] | None = None, *,
               rules_dirs: Sequence[str | Path] = UDEV_RULES_DIRS) -> list[Finding]:
    """Whether a udev rule keeps ModemManager off each scanner board plugged in.

    ModemManager probes every new serial port for a modem: for about 10 s
    after plug-in it holds the Arduino and sends it AT commands, so the first
    commands time out.  ``ENV{ID_MM_DEVICE_IGNORE}="1"`` tells it to leave
    the device alone.

    Parameters
    ----------
    ports : sequence of SerialPortInfo or None
        Default: the USB serial ports found.  Only known scanner boards
        (``kind`` set) are checked.
    rules_dirs : sequence of str or Path
        Rules directories, highest precedence first.

    Returns
    -------
    list of Finding
        One per known board; none when no board is plugged in (there is
        nothing to check, and the serial check says the board is missing).
    """
    found = list_serial_ports() if ports is None else list(ports)
    boards = [(p, p.vid) for p in found if p.kind and p.vid is not None]
    if not boards:
        return []
    rules: list[tuple[Path, str]] = []
    for path in _rules_files(rules_dirs):
        try:
            rules += [(path, r) for r in _udev_lines(path.read_text(errors="replace"))]
        except OSError:
            continue  # unreadable to this user; udev may still use it, but we cannot tell
    out = []
    for p, vid in boards:
        hit = next((path for path, r in rules if rule_covers(r, vid, p.pid)), None)
        name = f"udev {p.device}"
        if hit is not None:
            out.append(Finding(name, True, f"{hit} keeps ModemManager off the {p.kind} "
                                           f"({p.usb_id})"))
        else:
            out.append(Finding(name, False, f"no udev rule keeps ModemManager off the {p.kind} "
                                            f"({p.usb_id}): it may hold the port for ~10 s "
                                            "after plug-in, so the first commands time out",
                               _install_rules_fix()))
    return out


# ---------------------------------------------------------------------- profile camera


class _Camera(Protocol):
    """What :func:`check_profile_camera` uses of a camera (``V4L2Camera`` has it all)."""

    card: str
    pixel_format: str
    size: tuple[int, int]

    def capture(self, *, timeout: float = ...) -> Any: ...

    def set_controls(self, values: Mapping[str, int | bool | str]) -> dict[str, int]: ...

    def close(self) -> None: ...


#: ``opener(path, pixel_format=, size=, buffers=, controls=) -> camera``, raising a
#: :class:`~scanner.errors.CameraError` subclass that says what went wrong.
CameraOpener = Callable[..., _Camera]


def _v4l2_opener(path: str, **kwargs: Any) -> _Camera:
    from scanner.devices.v4l2 import V4L2Camera  # linuxpy and cv2: only when a camera is checked

    return V4L2Camera(path, **kwargs)


def _load(profile_path: str | Path | None) -> tuple[DeviceProfile | None, Path | None,
                                                       Finding | None]:
    """The profile, its path, and a finding when it cannot be read (never raises)."""
    try:
        profile, path = load_profile(profile_path)
    except TriscanError as exc:
        where = profile_path or "the device profile"
        return None, None, Finding("device profile", False, str(exc),
                                   f"fix or delete {where}, then save the devices again with "
                                   "'triscan devices set'")
    return profile, path, None


def _format_fix(node: str, exc: CameraFormatUnavailable) -> str:
    """How to pick a format and size the camera offers, concrete where the error says one."""
    from scanner.devices.v4l2 import DECODABLE  # what triscan can turn into pixels

    fmt, size = "F", "WxH"
    offered = exc.offered or {}
    if exc.pixel_format in offered and exc.pixel_format in DECODABLE:
        # The format is there, at other sizes than the one asked for.
        fmt = exc.pixel_format
        size = next((f"{w}x{h}" for w, h in offered[fmt] if (w, h) != exc.size), size)
    elif offered:
        fmt = next((c for c in DECODABLE if c in offered), fmt)
    return (f"pick one it offers: 'triscan devices show {node}', then "
            f"'triscan devices set --video {node} --format {fmt} --size {size}'")


def _shorten_lists(msg: str, keep: int = 8) -> str:
    """``(it offers A, B, ... 80 more)``: a camera may list dozens of formats or controls."""

    def cut(m: re.Match[str]) -> str:
        items = m.group(1).split(", ")
        if len(items) <= keep:
            return m.group(0)
        return f"({', '.join(items[:keep])}, ... {len(items) - keep} more)"

    return re.sub(r"\(([^()]*)\)", cut, msg)


def _camera_problem(node: str, exc: Exception) -> Finding:
    """A CameraError (or OSError) of the profile's camera as a finding, its fix chosen by type."""
    msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    name = f"profile camera {node}"
    if isinstance(exc, CameraNotFound | FileNotFoundError):
        fix = ("run 'triscan devices' to find the camera, then "
               "'triscan devices set --video /dev/videoN'")
    elif isinstance(exc, CameraBusy):
        fix = f"close the program using it ('fuser -v {node}' shows which)"
    elif isinstance(exc, CameraPermission | PermissionError):
        fix = "run 'sudo usermod -aG video $USER', then log out and back in"
    elif isinstance(exc, CameraFormatUnavailable):
        fix = _format_fix(node, exc)
    elif isinstance(exc, CameraControlMissing):
        fix = (f"'triscan devices show {node}' lists the controls and their ranges; set valid "
               f"ones with 'triscan devices set --video {node} --control NAME=VALUE'")
    elif isinstance(exc, CameraFrameTimeout):
        fix = ("plug the camera into a USB port directly (not a hub) and close other programs "
               "streaming from it; if it still sends nothing, pick a smaller size with "
               f"'triscan devices set --video {node} --size WxH'")
    elif isinstance(exc, NotACaptureDevice):
        fix = ("run 'triscan devices' to find the capture node, then "
               "'triscan devices set --video /dev/videoN'")
    else:  # CameraGone, or an error this check does not know
        fix = "unplug and replug the camera, then run 'triscan doctor' again"
    return Finding(name, False, _shorten_lists(msg), fix)


def check_profile_camera(profile_path: str | Path | None = None, *,
                         profile: DeviceProfile | None = None,
                         opener: CameraOpener | None = None,
                         timeout_s: float = CAMERA_TIMEOUT_S) -> list[Finding]:
    """Whether the device profile's camera opens as the profile asks and delivers a frame.

    Parameters
    ----------
    profile_path : str, Path or None
        Device profile (default ``~/.config/triscan/devices.json``).
    profile : DeviceProfile or None
        The profile already read from ``profile_path`` (read here if None).
    opener : callable or None
        ``opener(path, pixel_format=, size=, buffers=, controls=) -> camera``
        raising :class:`~scanner.errors.CameraError` (default:
        :class:`~scanner.devices.v4l2.V4L2Camera`).
    timeout_s : float
        Deadline of the first frame, seconds.

    Returns
    -------
    list of Finding
        No profile, or one without a camera: one ok finding saying how to make
        one.  Else: whether it opened and delivered a frame (or why not),
        whether it is still the camera the profile was made with, and whether
        its frame-time lag was measured.
    """
    path: Path | None = Path(profile_path) if profile_path is not None else None
    if profile is None:
        profile, path, problem = _load(profile_path)
        if profile is None:  # _load gives a profile or a problem
            return [problem] if problem is not None else []
    cp = profile.camera
    if cp is None:
        if path is not None and path.exists():
            return [Finding("device profile", True, f"{path} names no camera ('triscan devices "
                                                    "set --video /dev/videoN' adds one)")]
        return [Finding("device profile", True, "no device profile yet ('triscan devices set "
                                                "--video /dev/videoN --port PORT' writes one)")]
    node = cp.path
    name = f"profile camera {node}"
    out: list[Finding] = []
    cam: _Camera | None = None
    try:
        cam = (opener or _v4l2_opener)(node, pixel_format=cp.pixel_format, size=cp.size,
                                       buffers=cp.buffers, controls=dict(cp.controls))
        card = getattr(cam, "card", "")
        if cp.card and card != cp.card:
            # Same node, other camera (re-plugged in another order): the calibration is of
            # the profile's camera, so say so even if this one works.
            out.append(Finding(f"{name} identity", False,
                               f"{node} is now {card!r}, the profile was made with {cp.card!r}",
                               "point the profile at the right node ('triscan devices set "
                               "--video NODE') or, if the camera changed, recalibrate "
                               "('triscan calibrate')"))
        start = time.monotonic()
        frame = cam.capture(timeout=timeout_s)
        waited = time.monotonic() - start
        if cp.texture_controls:  # the colour frame's settings must be accepted too
            cam.set_controls(dict(cp.texture_controls))
        h, w = frame.image.shape[:2]
        out.insert(0, Finding(name, True, f"{card or node}: {cam.pixel_format} {w}x{h}, "
                                          f"first frame in {waited:.2f} s"))
    except (TriscanError, OSError) as exc:  # a failure is a finding, not a crash
        out.insert(0, _camera_problem(node, exc))
    finally:
        if cam is not None:
            try:
                cam.close()
            except (TriscanError, OSError):
                pass  # a camera that vanished is closed
    if cp.latency_s is None:
        out.append(Finding(f"{name} lag", False,
                           f"frame-time lag not measured (scans assume "
                           f"{DEFAULT_CAMERA_LAG_S:.2f} s; if the camera lags more, frames "
                           "from before a laser switch or table move pass for after it)",
                           "run 'triscan devices latency' with the board and camera connected"))
    else:
        out.append(Finding(f"{name} lag", True, f"frame-time lag {cp.latency_s:.3f} s "
                                                "(measured)"))
    return out


# ---------------------------------------------------------------------- serial


def _open_exclusive(device: str) -> None:
    """Open the port for this process alone and close it again.

    Raises
    ------
    PortBusy, PortPermission, PortNotFound, PortError
        Why it cannot be opened (one line naming the port).
    """
    _open_port_at(device, FIRMWARE_BAUD, 0.5).close()


def _identify(device: str, baudrate: int = FIRMWARE_BAUD, *,
              timeout_s: float | None = None) -> str:
    """``"name version, protocol N"`` of the firmware on ``device``, raising DeviceError.

    The controller tells a board that never gives a protocol-1 reply apart by
    what it said: another firmware (:class:`~scanner.errors.NoTriscanFirmware`),
    bytes that form no line (:class:`~scanner.errors.WrongBaud`) or nothing
    (:class:`~scanner.errors.DeviceTimeout`).
    """
    from scanner.devices.controller import Controller

    timeout_s = SERIAL_TIMEOUT_S if timeout_s is None else timeout_s
    with Controller(device, baudrate=baudrate, timeout=timeout_s, retries=0) as controller:
        info = controller.info
    return f"{info.name} {info.version}, protocol {info.protocol}"


#: :attr:`NoTriscanFirmware.firmware` -> what to call it in a finding.
_FIRMWARE_ABOUT = {"GRBL": "GRBL (the Horus/Ciclop firmware is GRBL)",
                   "Marlin": "Marlin (3D-printer firmware)",
                   "FabScanPi": "FabScanPi firmware",
                   "Horus": "Horus firmware"}

_BUSY_FIX = ("close the program using it (serial monitor, Horus, "
             "ModemManager: 'sudo systemctl stop ModemManager')")
_DIALOUT_FIX = "add yourself to group dialout (see above)"


def _serial_problem(name: str, device: str, exc: Exception, note: str = "") -> Finding:
    """A failure to identify the firmware as a finding, its fix chosen by the error's type."""
    flash = f"flash the triscan firmware: 'triscan firmware flash --port {device}'"
    detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if isinstance(exc, DeviceTimeout):
        return Finding(name, False, f"no reply to {exc.command} in {exc.waited_s:.2g} s: no "
                                    f"triscan firmware (or it is still booting){note}", flash)
    if isinstance(exc, NoTriscanFirmware):
        who = _FIRMWARE_ABOUT.get(exc.firmware, exc.firmware) if exc.firmware else ""
        what = f"another firmware answers, {who}" if who else "wrong firmware"
        return Finding(name, False, f"{what}: {detail}{note}", flash)
    if isinstance(exc, WrongBaud):
        return Finding(name, False, f"{detail}{note}",
                       f"flash the triscan firmware, which talks at {FIRMWARE_BAUD} baud: "
                       f"'triscan firmware flash --port {device}'")
    if isinstance(exc, ProtocolError | FirmwareError):  # triscan's, of another version
        return Finding(name, False, f"wrong firmware: {detail}{note}", flash)
    if isinstance(exc, PortBusy):
        return Finding(name, False, "held by another program", _BUSY_FIX)
    if isinstance(exc, PortPermission):
        return Finding(name, False, "permission denied", _DIALOUT_FIX)
    return Finding(name, False, f"{detail}{note}", "unplug and replug the board, then run "
                                                    "'triscan doctor' again")


def _same_port(a: str, b: str) -> bool:
    # /dev/serial/by-id/... names in a profile are links to /dev/ttyACM*.
    return a == b or ("://" not in a + b and os.path.realpath(a) == os.path.realpath(b))


def check_serial(ports: Sequence[SerialPortInfo] | None = None, *,
                 profile: DeviceProfile | None = None,
                 identify: Callable[[str, int], str] | None = None,
                 open_port: Callable[[str], None] = _open_exclusive) -> list[Finding]:
    """Whether a scanner board is plugged in, free, and runs triscan's firmware.

    Parameters
    ----------
    ports : sequence of SerialPortInfo or None
        Default: the USB serial ports found.
    profile : DeviceProfile or None
        The device profile: its port is identified at its baud rate (and
        again at the firmware's 115200 if that fails, to tell a wrong baud
        from a wrong firmware); a profile port that is not plugged in is a
        finding; a URL port (``sim://``) is checked too.
    identify : callable or None
        ``identify(port, baudrate) -> "name version, protocol N"``, raising
        :class:`~scanner.errors.DeviceError` on failure (default: a
        :class:`~scanner.devices.controller.Controller` with a 2 s deadline).
    open_port : callable
        ``open_port(port)``: opens the port exclusively and closes it again,
        raising :class:`~scanner.errors.PortBusy`, :class:`~scanner.errors.PortPermission`
        or another :class:`~scanner.errors.PortError` when it cannot; not used for URLs.

    Returns
    -------
    list of Finding
        One per port (and one for a profile port that is missing).
    """
    found = list_serial_ports() if ports is None else list(ports)
    identify = identify or _identify
    sp = profile.serial if profile is not None else None
    out = []
    if sp is not None and not any(_same_port(sp.port, p.device) for p in found):
        if "://" in sp.port:
            found.append(SerialPortInfo(sp.port, "the device profile's port", None, None, ""))
        elif found:
            best = next((p for p in found if p.kind), found[0])
            out.append(Finding(f"serial {sp.port}", False,
                               f"the device profile names {sp.port}, which is not plugged in "
                               f"(found {', '.join(p.device for p in found)})",
                               f"save the board's port: 'triscan devices set --port "
                               f"{best.device}'"))
    if not found:
        named = f" (the device profile names {sp.port})" if sp is not None else ""
        return [Finding("serial", False, f"no USB serial board found{named}",
                        "plug in the scanner's board (Arduino) and run 'triscan devices'")]
    for p in found:
        name = f"serial {p.device}"
        try:
            if "://" not in p.device:
                open_port(p.device)
        except PortBusy:
            out.append(Finding(name, False, "held by another program", _BUSY_FIX))
            continue
        except PortPermission:
            out.append(Finding(name, False, "permission denied", _DIALOUT_FIX))
            continue
        except PortError as exc:  # absent since it was listed, or an error of its own
            out.append(Finding(name, False, str(exc).splitlines()[0] or type(exc).__name__,
                               "unplug and replug the board"))
            continue
        mine = sp is not None and _same_port(sp.port, p.device)
        out.append(_check_board(p, sp.port if mine and sp else p.device,
                                sp.baudrate if mine and sp else FIRMWARE_BAUD, identify))
    return out


def _check_board(p: SerialPortInfo, named: str, baud: int,
                 identify: Callable[[str, int], str]) -> Finding:
    """Identify the firmware at ``baud``; on failure, at 115200 to tell a wrong baud rate."""
    name = f"serial {p.device}"
    label = p.kind or p.description
    try:
        who = identify(p.device, baud)
    except (TriscanError, OSError) as exc:  # a failure is a finding, not a crash
        first: Exception = exc
    else:
        at = f" at {baud} baud" if baud != FIRMWARE_BAUD else ""
        return Finding(name, True, f"{label}: {who}{at}" if label else f"{who}{at}")
    if baud == FIRMWARE_BAUD or isinstance(first, PortError):
        return _serial_problem(name, p.device, first)
    try:
        who = identify(p.device, FIRMWARE_BAUD)
    except (TriscanError, OSError) as exc:
        return _serial_problem(name, p.device, exc,
                               f" (at {FIRMWARE_BAUD} baud, and at the profile's {baud})")
    return Finding(name, False, f"the device profile's {baud} baud is wrong: {who} answers at "
                                f"{FIRMWARE_BAUD}",
                   f"triscan devices set --port {named} --baud {FIRMWARE_BAUD}")


def run_checks(profile_path: str | Path | None = None) -> list[Finding]:
    """Every check, in the order a user fixes things.

    Groups, the udev rule, cameras, the device profile's camera, serial boards.

    Parameters
    ----------
    profile_path : str, Path or None
        Device profile (default ``~/.config/triscan/devices.json``, which need
        not exist).

    Returns
    -------
    list of Finding
    """
    ports = list_serial_ports()
    profile, path, problem = _load(profile_path)
    cam = [problem] if problem is not None else \
        check_profile_camera(path, profile=profile)
    return (check_groups() + check_udev(ports) + check_camera() + cam
            + check_serial(ports, profile=profile))
