"""``triscan doctor``: the set-up problems that usually stop a first scan, each with its fix.

Every check returns a :class:`Finding`: what was checked, whether it is fine,
and, when it is not, one sentence saying how to fix it.  Checks never hang:
opening a port and asking the firmware who it is both have deadlines.
"""

from __future__ import annotations

import errno
import grp
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from scanner.devices import CameraInfo, SerialPortInfo, list_cameras, list_serial_ports
from scanner.errors import TriscanError

__all__ = ["Finding", "check_camera", "check_groups", "check_serial", "run_checks"]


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


def check_groups(groups: Sequence[str] = ("video", "dialout"), *, uid: int | None = None,
                 member_gids: Sequence[int] | None = None) -> list[Finding]:
    """Whether this user may open cameras (``video``) and serial ports (``dialout``)."""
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
    """Whether a V4L2 capture device is present and can be opened."""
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


def _open_exclusive(device: str) -> str:
    """``""`` when the port opens exclusively, else why not."""
    import serial

    try:
        port = serial.Serial(device, 115200, timeout=0.5, exclusive=True)
    except serial.SerialException as exc:
        err = getattr(exc, "errno", None)
        if err in (errno.EBUSY, errno.EAGAIN) or "busy" in str(exc).lower() \
                or "lock" in str(exc).lower():
            return "busy"
        if err == errno.EACCES or "permission" in str(exc).lower():
            return "permission"
        return str(exc).splitlines()[0]
    port.close()
    return ""


def check_serial(ports: Sequence[SerialPortInfo] | None = None, *,
                 identify: Callable[[str], str] | None = None,
                 open_port: Callable[[str], str] = _open_exclusive) -> list[Finding]:
    """Whether a scanner board is plugged in, free, and runs triscan's firmware.

    Parameters
    ----------
    ports : sequence of SerialPortInfo or None
        Default: the USB serial ports found.
    identify : callable or None
        ``identify(port) -> "name version protocol N"``, raising on failure
        (default: :class:`scanner.controller.Controller` with a 2 s deadline).
    open_port : callable
        ``open_port(port) -> ""`` or why it cannot be opened (``"busy"``,
        ``"permission"``, or the error).
    """
    found = list_serial_ports() if ports is None else list(ports)
    if not found:
        return [Finding("serial", False, "no USB serial board found",
                        "plug in the scanner's board (Arduino) and run 'triscan devices'")]
    if identify is None:
        identify = _identify
    out = []
    for p in found:
        name = f"serial {p.device}"
        why = open_port(p.device)
        if why == "busy":
            out.append(Finding(name, False, "held by another program",
                               "close the program using it (serial monitor, Horus, "
                               "ModemManager: 'sudo systemctl stop ModemManager')"))
            continue
        if why == "permission":
            out.append(Finding(name, False, "permission denied",
                               "add yourself to group dialout (see above)"))
            continue
        if why:
            out.append(Finding(name, False, why, "unplug and replug the board"))
            continue
        try:
            who = identify(p.device)
        except (TriscanError, OSError) as exc:  # a failure is a finding, not a crash
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            out.append(Finding(name, False, f"no triscan firmware answers ({msg})",
                               f"flash it: 'triscan firmware flash --port {p.device}'"))
            continue
        out.append(Finding(name, True, f"{p.kind or p.description}: {who}"))
    return out


def _identify(device: str) -> str:
    from scanner.controller import Controller

    with Controller(device, timeout=2.0, retries=0) as controller:
        info = controller.identify()
    return f"{info.name} {info.version}, protocol {info.protocol}"


def run_checks() -> list[Finding]:
    """Every check, in the order a user fixes things."""
    return check_groups() + check_camera() + check_serial()
