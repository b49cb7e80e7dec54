"""Discovery of the devices a scanner is built from: cameras, serial boards, displays.

Cameras are found as ``/dev/video*`` nodes and identified with the kernel's
own ``VIDIOC_QUERYCAP`` ioctl (driver, card, bus), keeping only nodes that
capture video (a webcam also has metadata nodes).  Serial ports come from
pyserial, with USB vendor and product ids, flagging the boards a laser
turntable is usually built on (Arduino, CH340 clones, FTDI).  Displays (a
projector is a second screen) come from SDL.
"""

from __future__ import annotations

import fcntl
import glob
import os
import struct
from dataclasses import dataclass

__all__ = ["CameraInfo", "DisplayInfo", "SerialPortInfo", "list_cameras", "list_displays",
           "list_serial_ports"]

# struct v4l2_capability: driver[16], card[32], bus_info[32], version, capabilities,
# device_caps, reserved[3] (linux/videodev2.h).
_QUERYCAP = struct.Struct("16s32s32sIII3I")
VIDIOC_QUERYCAP = (2 << 30) | (_QUERYCAP.size << 16) | (ord("V") << 8) | 0  # _IOR('V', 0, ...)
V4L2_CAP_VIDEO_CAPTURE = 0x00000001
V4L2_CAP_DEVICE_CAPS = 0x80000000

#: USB (vendor, product) ids of boards a scanner is built on, and what to call them.
KNOWN_BOARDS: dict[tuple[int, int | None], str] = {
    (0x2341, None): "Arduino",
    (0x2A03, None): "Arduino",
    (0x1A86, 0x7523): "CH340 (Arduino clone)",
    (0x1A86, 0x5523): "CH341 (Arduino clone)",
    (0x0403, 0x6001): "FTDI (Arduino clone, ZUM BT)",
    (0x10C4, 0xEA60): "CP210x (Arduino clone)",
}


@dataclass(frozen=True)
class CameraInfo:
    """A V4L2 video capture node.

    Attributes
    ----------
    path : str
        Device node, e.g. ``/dev/video0``.
    driver, card, bus : str
        As the kernel reports them (``uvcvideo``, ``HD Pro Webcam C920``,
        ``usb-0000:00:14.0-1``).
    """

    path: str
    driver: str
    card: str
    bus: str


@dataclass(frozen=True)
class SerialPortInfo:
    """A serial port.

    Attributes
    ----------
    device : str
        Port path, e.g. ``/dev/ttyACM0``.
    description : str
        pyserial's description.
    vid, pid : int or None
        USB vendor and product ids (None: not a USB port).
    kind : str
        A known scanner board (``Arduino``, ``CH340 (Arduino clone)``), or ``""``.
    """

    device: str
    description: str
    vid: int | None
    pid: int | None
    kind: str

    @property
    def usb_id(self) -> str:
        """``vvvv:pppp`` in hex, or ``""``."""
        return "" if self.vid is None else f"{self.vid:04x}:{self.pid or 0:04x}"


@dataclass(frozen=True)
class DisplayInfo:
    """A screen (a projector is one).

    Attributes
    ----------
    index : int
        SDL display index (``--display N``).
    width, height : int
        Desktop resolution, pixels.
    """

    index: int
    width: int
    height: int


def parse_querycap(buf: bytes) -> tuple[str, str, str, int]:
    """Decode a ``struct v4l2_capability``: ``(driver, card, bus, device_caps)``."""
    driver, card, bus, _version, caps, device_caps, *_ = _QUERYCAP.unpack(buf)

    def text(b: bytes) -> str:
        return b.split(b"\0", 1)[0].decode("utf-8", "replace")

    return text(driver), text(card), text(bus), device_caps if caps & V4L2_CAP_DEVICE_CAPS \
        else caps


def list_cameras(pattern: str = "/dev/video*") -> list[CameraInfo]:
    """Video capture nodes, in number order; nodes that cannot be opened are skipped.

    Parameters
    ----------
    pattern : str
        Glob of device nodes.
    """
    out = []
    nodes = sorted(glob.glob(pattern), key=lambda p: (len(p), p))
    for path in nodes:
        try:
            fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)
        except OSError:
            continue
        try:
            buf = fcntl.ioctl(fd, VIDIOC_QUERYCAP, bytes(_QUERYCAP.size))
        except OSError:
            continue
        finally:
            os.close(fd)
        driver, card, bus, caps = parse_querycap(buf)
        if caps & V4L2_CAP_VIDEO_CAPTURE:
            out.append(CameraInfo(path, driver, card, bus))
    return out


def board_kind(vid: int | None, pid: int | None) -> str:
    """What a USB serial device with these ids usually is (``""`` if not known)."""
    if vid is None:
        return ""
    return KNOWN_BOARDS.get((vid, pid)) or KNOWN_BOARDS.get((vid, None), "")


def list_serial_ports(*, include_legacy: bool = False) -> list[SerialPortInfo]:
    """Serial ports, USB ones first.

    Parameters
    ----------
    include_legacy : bool
        Also list motherboard ports without a device behind them (``/dev/ttyS*``
        that pyserial describes as ``n/a``).
    """
    from serial.tools import list_ports

    out = []
    for p in list_ports.comports():
        if p.vid is None and not include_legacy and (p.description or "n/a") == "n/a":
            continue
        out.append(SerialPortInfo(p.device, p.description or "", p.vid, p.pid,
                                  board_kind(p.vid, p.pid)))
    return sorted(out, key=lambda s: (s.vid is None, s.device))


def list_displays() -> tuple[list[DisplayInfo], str]:
    """Screens SDL can open, and why there are none when there are none.

    Returns
    -------
    displays : list of DisplayInfo
    reason : str
        ``""``, or one line such as ``no graphical session (SDL: No available video device)``.
    """
    if not any(os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER")):
        # SDL would fall back to an off-screen driver and invent a screen.
        return [], "no graphical session (DISPLAY and WAYLAND_DISPLAY are not set)"
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError:
        return [], "pygame-ce is not installed"
    try:
        pygame.display.init()
    except pygame.error as exc:
        return [], f"no graphical session (SDL: {exc})"
    try:
        sizes = pygame.display.get_desktop_sizes()
        driver = pygame.display.get_driver()
    finally:
        pygame.display.quit()
    shown = [DisplayInfo(i, int(w), int(h)) for i, (w, h) in enumerate(sizes)]
    if driver in ("dummy", "offscreen"):
        return shown, f"SDL's {driver} video driver (no real screens)"
    return shown, ""
