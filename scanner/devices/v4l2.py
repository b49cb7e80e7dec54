"""The V4L2 camera backend: USB webcams (UVC) and any other Linux capture node.

Built on linuxpy's ioctl wrappers: formats and frame sizes are enumerated,
the format is negotiated and read back (a camera that delivers something else
than asked is an error, not a surprise), frames come through memory-mapped
driver buffers, and controls are set by name through :class:`scanner.devices.camera.Camera`.

Frame times: the kernel stamps each buffer on ``CLOCK_MONOTONIC`` (the clock
of ``time.monotonic``) at the start of exposure or at the end of the frame
(the ``TSTAMP_SRC`` flag says which); the end-of-frame kind is moved back by
the exposure time so ``Frame.timestamp`` is always the exposure start.  Frames
exposed before a change are handed straight back to the driver without
decoding (draining the queue costs microseconds, not a JPEG decode each).
"""

from __future__ import annotations

import errno
import logging
import mmap
import os
import select
import time
from pathlib import Path

import cv2
import numpy as np

from scanner.devices.camera import Camera, Control, FormatInfo
from scanner.devices.locks import DeviceLock
from scanner.errors import (
    CameraBusy,
    CameraControlMissing,
    CameraError,
    CameraFormatUnavailable,
    CameraFrameTimeout,
    CameraGone,
    CameraNotFound,
    CameraPermission,
    NotACaptureDevice,
)

log = logging.getLogger(__name__)

__all__ = ["DECODABLE", "V4L2Camera", "open_camera"]

#: Pixel formats this backend turns into BGR, in the order ``pixel_format="auto"`` tries them.
DECODABLE = ("MJPG", "YUYV", "BGR3", "RGB3", "NV12", "GREY")
_MAX_CORRUPT = 10  # consecutive undecodable frames before the camera counts as broken
# errno of an ioctl or read on a camera that has been unplugged (or whose driver was reset).
_GONE = (errno.ENODEV, errno.EIO, errno.ENXIO, errno.EPIPE)

try:  # linuxpy is a dependency; importing lazily keeps `triscan --help` quick.
    from linuxpy.video import device as _lp
    from linuxpy.video import raw as _raw
except ImportError:  # pragma: no cover - only on a broken install
    _lp = None
    _raw = None


def _fourcc(code: int) -> str:
    return "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)).rstrip("\0 ")


def _fourcc_code(text: str) -> int:
    t = (text + "    ")[:4]
    return ord(t[0]) | ord(t[1]) << 8 | ord(t[2]) << 16 | ord(t[3]) << 24


def _os_message(exc: OSError) -> str:
    return os.strerror(exc.errno) if exc.errno else str(exc)


class V4L2Camera(Camera):
    """A V4L2 video capture device (streaming: frames come on the camera's own clock).

    Parameters
    ----------
    path : str or Path
        Device node (``/dev/video0``).
    pixel_format : str
        FourCC to ask for (``MJPG``, ``YUYV``, ``GREY``, ...) or ``"auto"``:
        MJPG where offered (USB 2 webcams deliver large frames at full rate
        only compressed), else the first of :data:`DECODABLE` the camera has.
    size : (int, int) or None
        Frame ``(width, height)`` in pixels; None takes the largest the
        format offers.
    buffers : int
        Driver buffers, 2 to 32 (few: less to drain after a change).
    fps : float or None
        Frame rate to ask for; None keeps the driver's.
    controls : mapping or None
        Controls to set once open (see :meth:`Camera.set_controls`).
    timestamp_lag_s : float
        See :class:`scanner.devices.camera.Camera`.

    Raises
    ------
    CameraNotFound
        For a missing node.
    CameraPermission
        For a node this user may not open (video group).
    NotACaptureDevice
        For a node that does not capture video or cannot stream.
    CameraBusy
        For a device in use by another program: ``"camera PATH is in use by PID N
        (COMMAND)"`` where another triscan holds it.
    CameraFormatUnavailable
        For a format or size the camera does not offer, or a camera that
        delivers another format than negotiated.
    CameraControlMissing
        For ``controls`` the camera lacks or refuses.
    CameraError
        For anything else; each message names the device and says what to do.
    """

    streaming = True

    def __init__(self, path: str | Path, *, pixel_format: str = "auto",
                 size: tuple[int, int] | None = None, buffers: int = 4,
                 fps: float | None = None, controls: dict[str, int | bool | str] | None = None,
                 timestamp_lag_s: float = 0.0) -> None:
        self.path = str(path)
        if _lp is None:
            raise CameraError("the V4L2 backend needs linuxpy (pip install linuxpy)")
        if not 2 <= buffers <= 32:
            raise CameraError(f"camera {self.path}: buffers must be 2 to 32, got {buffers}")
        self._dev = None
        self._maps: list[mmap.mmap] = []
        self._streaming = False
        self._corrupt = 0
        self._warned_clock = False
        self._exposure: float | bool | None = False  # False: not read since the last change
        self._lock: DeviceLock | None = None
        # V4L2 lets any number of programs open a node (and change its format under a
        # stream): the lock file keeps a second triscan off and names the one that has it.
        # Shared within this process, where the driver's EBUSY on a second stream decides.
        if os.path.exists(self.path):  # a missing node is CameraNotFound below
            self._lock = DeviceLock(self.path, name=f"camera {self.path}", error=CameraBusy,
                                    shared=True)
        try:
            self._dev = self._open(self.path)
            info = self._dev.info
            caps = self._ioctl(lambda d: info.device_capabilities, what="identify itself")
            if _raw.Capability.VIDEO_CAPTURE not in caps:
                raise NotACaptureDevice(f"camera {self.path} ({info.card}) does not capture "
                                        "video; `triscan devices` lists the capture nodes")
            if _raw.Capability.STREAMING not in caps:
                raise NotACaptureDevice(f"camera {self.path} ({info.card}) cannot stream to "
                                        "memory buffers")
            self.driver, self.card, self.bus = info.driver, info.card, info.bus_info
            fmt = self._negotiate(pixel_format, size)
            super().__init__(self.path, (fmt.width, fmt.height), timestamp_lag_s=timestamp_lag_s)
            if fps is not None:
                self._ioctl(_lp.set_fps, _raw.BufType.VIDEO_CAPTURE, fps, what="set the frame rate")
            self._start(buffers)
            if controls:
                self.set_controls(controls)
        except BaseException:
            self._release()
            raise
        log.info("camera %s (%s, %s): %s %dx%d, %d buffers", self.path, self.card, self.driver,
                 self.pixel_format, self.size[0], self.size[1], buffers)

    # ------------------------------------------------------------------ set-up

    @classmethod
    def probe(cls, path: str | Path) -> tuple[dict[str, str], list[FormatInfo],
                                               dict[str, Control]]:
        """What a camera is and offers, without streaming or changing its format.

        Returns
        -------
        info : dict
            ``driver``, ``card``, ``bus`` and ``current`` (format and size now set).
        formats : list of FormatInfo
        controls : dict of str to Control

        Raises
        ------
        CameraError
            As the constructor does for a node that cannot be opened.
        """
        self = cls.__new__(cls)  # just enough of a camera to ask it questions
        self.path = str(path)
        self._dev = cls._open(self.path)
        self._maps, self._streaming, self._exposure = [], False, False
        try:
            info = self._dev.info
            caps = self._ioctl(lambda d: info.device_capabilities, what="identify itself")
            if _raw.Capability.VIDEO_CAPTURE not in caps:
                raise NotACaptureDevice(f"camera {self.path} ({info.card}) does not capture "
                                        "video")
            fmt = self._ioctl(_lp.get_format, _raw.BufType.VIDEO_CAPTURE, what="read its format")
            about = {"driver": info.driver, "card": info.card, "bus": info.bus_info,
                     "current": f"{_fourcc(int(fmt.pixel_format))} {fmt.width}x{fmt.height}"}
            return about, self.formats(), self._controls()
        finally:
            self._release()

    @staticmethod
    def _open(path: str):  # -> linuxpy Device
        try:
            dev = _lp.Device(path, read_write=True, blocking=False)
            dev.open()
            return dev
        except FileNotFoundError:
            raise CameraNotFound(f"camera {path}: no such device (is it plugged in? "
                                 "`triscan devices` lists the cameras)") from None
        except PermissionError:
            raise CameraPermission(f"camera {path}: permission denied (add yourself to the "
                                   "video group: sudo usermod -aG video $USER, then log in "
                                   "again)") from None
        except OSError as exc:
            if exc.errno == errno.ENOTTY:
                raise NotACaptureDevice(f"camera {path} is not a V4L2 device") from None
            if exc.errno == errno.EBUSY:
                raise CameraBusy(f"camera {path} is in use by another program (close it; "
                                 f"`fuser -v {path}` shows which)") from None
            # The node is there but its device is not (unplugged after udev made the node).
            kind = CameraNotFound if exc.errno in (errno.ENODEV, errno.ENXIO) else CameraError
            raise kind(f"camera {path} cannot be opened: {_os_message(exc)}") from None

    def _ioctl(self, fn, *args, what: str):
        """Call a linuxpy ioctl wrapper; OSError becomes a CameraError saying what failed.

        EBUSY is :class:`CameraBusy`, a lost device :class:`CameraGone`, ENOTTY
        :class:`NotACaptureDevice`; anything else a plain :class:`CameraError`.
        """
        try:
            return fn(self._dev, *args)
        except OSError as exc:
            if exc.errno == errno.EBUSY:
                raise CameraBusy(f"camera {self.path} is in use by another program (close it; "
                                 f"`fuser -v {self.path}` shows which)") from None
            if exc.errno in _GONE:
                raise CameraGone(f"camera {self.path} disconnected") from None
            if exc.errno == errno.ENOTTY:
                raise NotACaptureDevice(f"camera {self.path} is not a V4L2 device") from None
            raise CameraError(f"camera {self.path} could not {what}: {_os_message(exc)}") from None

    def formats(self) -> list[FormatInfo]:
        """Every capture format the camera offers, with its frame sizes (largest first)."""
        out = []
        fmts = self._ioctl(lambda d: list(_lp.iter_read_formats(d, _raw.BufType.VIDEO_CAPTURE)),
                           what="list its formats")
        for f in fmts:
            sizes = []
            pf = f.pixel_format
            for fs in self._ioctl(lambda d, pf=pf: list(_lp.iter_read_frame_sizes(d, pf)),
                                  what="list its frame sizes"):
                if fs.type == _raw.Frmsizetypes.DISCRETE:
                    sizes.append((int(fs.info.width), int(fs.info.height)))
                else:  # stepwise or continuous: the extremes
                    sizes.append((int(fs.info.max_width), int(fs.info.max_height)))
                    sizes.append((int(fs.info.min_width), int(fs.info.min_height)))
            sizes = sorted(set(sizes), key=lambda s: (s[0] * s[1], s[0]), reverse=True)
            flags = int(f.flags)
            out.append(FormatInfo(_fourcc(int(f.pixel_format)), str(f.description), sizes,
                                  compressed=bool(flags & 0x1)))
        return out

    def _negotiate(self, pixel_format: str, size: tuple[int, int] | None):  # -> linuxpy Format
        offered = {f.fourcc: f for f in self.formats()}
        want = pixel_format.upper()
        asked = {"pixel_format": None if want == "AUTO" else want,
                 "size": None if size is None else (int(size[0]), int(size[1])),
                 "offered": {c: list(f.sizes) for c, f in offered.items()}}
        if not offered:
            raise CameraFormatUnavailable(f"camera {self.path} offers no capture format",
                                          **asked)
        if want == "AUTO":
            usable = [c for c in DECODABLE if c in offered]
            if not usable:
                raise CameraFormatUnavailable(f"camera {self.path} offers {', '.join(offered)}; "
                                              f"triscan decodes {', '.join(DECODABLE)}", **asked)
            want = usable[0]
        elif want not in offered:
            raise CameraFormatUnavailable(f"camera {self.path} does not offer {want} (it offers "
                                          f"{', '.join(offered)})", **asked)
        elif want not in DECODABLE:
            raise CameraFormatUnavailable(
                f"camera {self.path}: triscan cannot decode {want} (use one of "
                f"{', '.join(c for c in DECODABLE if c in offered)})", **asked)
        sizes = offered[want].sizes
        if size is None:
            size = sizes[0]
        w, h = int(size[0]), int(size[1])
        self._ioctl(_lp.set_format, _raw.BufType.VIDEO_CAPTURE, w, h, want, what="set its format")
        got = self._ioctl(_lp.get_format, _raw.BufType.VIDEO_CAPTURE, what="read its format")
        got_fourcc = _fourcc(int(got.pixel_format))
        if (got_fourcc, got.width, got.height) != (want, w, h):
            listed = ", ".join(f"{a}x{b}" for a, b in sizes[:12])
            raise CameraFormatUnavailable(
                f"camera {self.path} delivers {got_fourcc} {got.width}x{got.height} when asked "
                f"for {want} {w}x{h} (it lists {want} at {listed})",
                **{**asked, "pixel_format": want, "size": (w, h)})
        self.pixel_format = want
        self._bytes_per_line = int(got.bytes_per_line)
        self._image_bytes = int(got.size)
        return got

    def _start(self, count: int) -> None:
        bt, mem = _raw.BufType.VIDEO_CAPTURE, _raw.Memory.MMAP
        req = self._ioctl(_lp.request_buffers, bt, mem, count, what="allocate buffers")
        for i in range(req.count):
            buf = self._ioctl(_lp.query_buffer, bt, mem, i, what="map its buffers")
            self._maps.append(mmap.mmap(self._dev.fileno(), buf.length, mmap.MAP_SHARED,
                                        mmap.PROT_READ | mmap.PROT_WRITE, offset=buf.m.offset))
            self._ioctl(_lp.enqueue_buffer_raw, buf, what="queue its buffers")
        self.buffers = req.count
        self._ioctl(_lp.stream_on, bt, what="start streaming")
        self._streaming = True

    # ------------------------------------------------------------------ frames

    def _frame_time(self, buf) -> float:
        flags = int(buf.flags)
        stamp = buf.timestamp.secs + buf.timestamp.usecs * 1e-6
        if flags & 0xE000 != 0x2000:  # not V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC
            if not self._warned_clock:
                log.warning("camera %s stamps frames on an unknown clock; using arrival times",
                            self.path)
                self._warned_clock = True
            stamp = time.monotonic()
            flags &= ~0x70000  # arrival is after the frame: treat as end of frame
        if flags & 0x70000 == 0:  # V4L2_BUF_FLAG_TSTAMP_SRC_EOF: back to the exposure start
            if self._exposure is False:
                self._exposure = self._exposure_s()
            stamp -= self._exposure or 0.0
        return stamp

    def _capture(self, timeout: float, not_before: float | None) -> tuple[np.ndarray, float]:
        if self._dev is None:
            raise CameraError(f"camera {self.path} is closed")
        deadline = time.monotonic() + timeout
        bt, mem = _raw.BufType.VIDEO_CAPTURE, _raw.Memory.MMAP
        fd = self._dev.fileno()
        polled = False  # a zero timeout still takes a frame that is already queued
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 and polled:
                raise CameraFrameTimeout(f"camera {self.path} delivered no fresh frame within "
                                         f"{timeout:.1f} s")
            polled = True
            try:
                ready, _, broken = select.select([fd], [], [fd], max(0.0, remaining))
            except (OSError, ValueError):
                raise CameraGone(f"camera {self.path} disconnected") from None
            if broken and not ready:
                raise CameraGone(f"camera {self.path} disconnected")
            if not ready:
                continue
            try:
                buf = _lp.dequeue_buffer(self._dev, bt, mem)
            except BlockingIOError:
                continue
            except OSError as exc:
                if exc.errno in _GONE:
                    raise CameraGone(f"camera {self.path} disconnected") from None
                raise CameraError(f"camera {self.path}: reading a frame failed: "
                                  f"{_os_message(exc)}") from None
            stamp = self._frame_time(buf)
            try:
                if not_before is not None and stamp < not_before:
                    continue  # stale: straight back to the driver, not decoded
                if int(buf.flags) & 0x40:  # V4L2_BUF_FLAG_ERROR: the driver says it is damaged
                    image = None
                else:
                    data = bytes(self._maps[buf.index][:buf.bytesused])
                    image = self._decode(data)
            finally:
                self._requeue(buf)
            if image is None:
                self._corrupt += 1
                log.debug("camera %s: dropped a damaged frame", self.path)
                if self._corrupt >= _MAX_CORRUPT:
                    # Frames arrive but none decodes: the format is what fails, not the link.
                    raise CameraFormatUnavailable(
                        f"camera {self.path} delivered {self._corrupt} damaged "
                        f"{self.pixel_format} frames in a row", pixel_format=self.pixel_format,
                        size=self.size)
                continue
            self._corrupt = 0
            return image, stamp

    def _requeue(self, buf) -> None:
        try:
            _lp.enqueue_buffer_raw(self._dev, buf)
        except OSError as exc:
            if exc.errno in _GONE:
                raise CameraGone(f"camera {self.path} disconnected") from None
            raise CameraError(f"camera {self.path}: requeueing a buffer failed: "
                              f"{_os_message(exc)}") from None

    def _decode(self, data: bytes) -> np.ndarray | None:
        """BGR (H, W, 3) uint8 from one buffer's bytes, or None if it is short or corrupt."""
        w, h = self.size
        fmt = self.pixel_format
        raw = np.frombuffer(data, np.uint8)
        if fmt == "MJPG":
            img = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
            if img is None or img.shape[:2] != (h, w):
                return None
            return img
        bpl = self._bytes_per_line
        rows = h * 3 // 2 if fmt == "NV12" else h
        if raw.size < bpl * rows:
            return None
        plane = raw[:bpl * rows].reshape(rows, bpl)
        if fmt == "YUYV":
            return cv2.cvtColor(plane[:, :2 * w].reshape(h, w, 2), cv2.COLOR_YUV2BGR_YUYV)
        if fmt == "GREY":
            return cv2.cvtColor(plane[:, :w], cv2.COLOR_GRAY2BGR)
        if fmt == "RGB3":
            return cv2.cvtColor(plane[:, :3 * w].reshape(h, w, 3), cv2.COLOR_RGB2BGR)
        if fmt == "BGR3":
            return np.ascontiguousarray(plane[:, :3 * w].reshape(h, w, 3))
        if fmt == "NV12":
            return cv2.cvtColor(np.ascontiguousarray(plane[:, :w]), cv2.COLOR_YUV2BGR_NV12)
        return None

    # ---------------------------------------------------------------- controls

    def _controls(self) -> dict[str, Control]:
        if self._dev is None:
            raise CameraError(f"camera {self.path} is closed")
        infos = self._ioctl(lambda d: list(_lp.iter_read_controls(d)), what="list its controls")
        out: dict[str, Control] = {}
        readable = []
        for info in infos:
            kind = {_raw.CtrlType.INTEGER: "integer", _raw.CtrlType.BOOLEAN: "boolean",
                    _raw.CtrlType.MENU: "menu", _raw.CtrlType.INTEGER_MENU: "menu",
                    _raw.CtrlType.BUTTON: "button"}.get(info.type)
            if info.type == _raw.CtrlType.CTRL_CLASS:
                continue
            flags = int(info.flags)
            if kind is None or flags & 0x0100:  # V4L2_CTRL_FLAG_HAS_PAYLOAD (arrays, strings)
                kind = "other"
            name = _lp.BaseControl(self._dev, info, None).config_name
            menu: dict[int, str] = {}
            if kind == "menu":
                for item in self._menu_items(info):
                    menu[int(item.index)] = (item.name.decode() if info.type == _raw.CtrlType.MENU
                                             else str(item.value))
            out[name] = Control(
                name, kind, int(info.minimum), int(info.maximum), max(int(info.step), 1),
                int(info.default_value), None, menu,
                writable=not flags & (0x1 | 0x2 | 0x4),  # disabled, grabbed, read-only
                inactive=bool(flags & 0x10))
            if kind not in ("button", "other") and not flags & (0x1 | 0x40):  # write-only
                readable.append((name, info))
        if readable:
            values = self._ioctl(lambda d: _lp.get_controls_values(d, [i for _, i in readable]),
                                 what="read its controls")
            for (name, _), value in zip(readable, values, strict=True):
                c = out[name]
                out[name] = Control(c.name, c.kind, c.minimum, c.maximum, c.step, c.default,
                                    int(value), c.menu, c.writable, c.inactive)
        return out

    def _menu_items(self, info) -> list:
        qmenu = _raw.v4l2_querymenu()
        qmenu.id = info.id
        items = []
        for index in range(int(info.minimum), int(info.maximum) + 1, max(int(info.step), 1)):
            qmenu.index = index
            try:
                _lp.ioctl(self._dev, _raw.IOC.QUERYMENU, qmenu)
            except OSError:
                continue  # holes in a menu are allowed
            items.append(type(qmenu).from_buffer_copy(qmenu))
        return items

    def _set_control(self, name: str, value: int) -> None:
        infos = {(_lp.BaseControl(self._dev, i, None).config_name): i
                 for i in self._ioctl(lambda d: list(_lp.iter_read_controls(d)),
                                      what="list its controls")}
        info = infos[name]
        self._exposure = False
        try:
            _lp.set_controls_values(self._dev, [(info, int(value))])
        except OSError as exc:
            if exc.errno in _GONE:
                raise CameraGone(f"camera {self.path} disconnected") from None
            why = {errno.EACCES: "an automatic mode overrides it",
                   errno.EBUSY: "it cannot change while streaming",
                   errno.ERANGE: "out of range"}.get(exc.errno or 0, _os_message(exc))
            raise CameraControlMissing(f"camera {self.path} refused {name} = {value}: "
                                       f"{why}") from None

    def _frame_period_s(self) -> float | None:
        try:
            fps = _lp.get_fps(self._dev, _raw.BufType.VIDEO_CAPTURE)
            return 1.0 / float(fps) if fps else None
        except (OSError, ZeroDivisionError, TypeError, ValueError):
            return None

    def _exposure_s(self) -> float | None:
        try:
            ctl = self._controls().get("exposure_time_absolute")
        except CameraError:
            return None
        if ctl is not None and ctl.value is not None and not ctl.inactive:
            return ctl.value * 1e-4  # V4L2 units: 100 µs
        try:  # unknown or automatic: at most one frame period
            fps = _lp.get_fps(self._dev, _raw.BufType.VIDEO_CAPTURE)
            return 1.0 / float(fps) if fps else None
        except (OSError, ZeroDivisionError):
            return None

    # ---------------------------------------------------------------- lifetime

    def _release(self) -> None:
        lock, self._lock = getattr(self, "_lock", None), None
        if lock is not None:  # after the device below: released on every path
            try:
                self._release_device()
            finally:
                lock.release()
            return
        self._release_device()

    def _release_device(self) -> None:
        if self._dev is None:
            return
        try:
            if self._streaming:
                _lp.stream_off(self._dev, _raw.BufType.VIDEO_CAPTURE)
        except OSError:
            pass  # a disconnected camera cannot stop streaming; closing frees it anyway
        for m in self._maps:
            m.close()
        self._maps = []
        try:
            _lp.free_buffers(self._dev, _raw.BufType.VIDEO_CAPTURE, _raw.Memory.MMAP)
        except OSError:
            pass  # same: the close below releases them
        try:
            self._dev.close()
        except OSError:
            pass
        self._dev = None
        self._streaming = False

    def _close(self) -> None:
        self._release()


def open_camera(path: str | Path, **kwargs: object) -> V4L2Camera:
    """Open ``path`` as a :class:`V4L2Camera` (keyword arguments as its constructor's)."""
    return V4L2Camera(path, **kwargs)  # type: ignore[arg-type]
