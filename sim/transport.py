"""A pyserial port whose other end is a `sim.firmware.VirtualFirmware`.

`VirtualSerial` behaves like a real serial port for the host: reads honour
``timeout`` (and may return short), writes after `close` raise
`serial.SerialException`, `reset_input_buffer` discards what arrived, and
`disconnect` simulates pulling the USB cable.
"""

from __future__ import annotations

import numbers
import threading
import time
from typing import Any

from serial import SerialBase, SerialException
from serial.serialutil import PortNotOpenError, to_bytes

from sim.firmware import VirtualFirmware

__all__ = ["VirtualSerial"]


class VirtualSerial(SerialBase):
    """A serial port connected to a virtual firmware.

    Parameters
    ----------
    firmware : VirtualFirmware or None
        The board at the other end.  Subclasses may pass None and create one
        in `open` (see ``sim.urlhandler.protocol_sim``).
    port_name : str or None, optional
        Name reported as ``port``; the port is opened at once unless None.
    *args, **kwargs
        Further `serial.SerialBase` settings (``timeout``, ``baudrate``...);
        the baud rate defaults to the protocol's 115200.  Line settings are
        accepted and ignored, like pyserial's ``loop://``.

    Notes
    -----
    Closing the port detaches it from the firmware but does not close the
    firmware: whoever created the firmware owns it.
    """

    BAUDRATES = SerialBase.BAUDRATES

    def __init__(self, firmware: VirtualFirmware | None = None,
                 port_name: str | None = "sim://", *args: Any, **kwargs: Any) -> None:
        self._firmware = firmware
        self._rx = bytearray()
        self._cond = threading.Condition()
        self._lost = False
        if not args:
            kwargs.setdefault("baudrate", 115200)
        super().__init__(port_name, *args, **kwargs)

    @property
    def firmware(self) -> VirtualFirmware | None:
        """The virtual firmware at the other end of the wire."""
        return self._firmware

    # ------------------------------------------------------------------ SerialBase hooks

    def open(self) -> None:
        """Open the port: attach to the firmware and start with an empty input buffer."""
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self._firmware is None:
            raise SerialException(f"no virtual firmware connected to {self._port}")
        self._reconfigure_port()
        with self._cond:
            self._rx.clear()
            self._lost = False
        self._firmware.attach(self._deliver)
        self.is_open = True
        self.reset_input_buffer()

    def close(self) -> None:
        """Close the port; reads blocked in another thread return what they have."""
        if self.is_open:
            self.is_open = False
            if self._firmware is not None:
                self._firmware.detach()
            with self._cond:
                self._cond.notify_all()

    def _reconfigure_port(self) -> None:
        if not isinstance(self._baudrate, numbers.Integral) or not 0 < self._baudrate < 2**32:
            raise ValueError(f"invalid baudrate: {self._baudrate!r}")

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass

    @property
    def in_waiting(self) -> int:
        """Number of received bytes not read yet."""
        if not self.is_open:
            raise PortNotOpenError()
        with self._cond:
            return len(self._rx)

    @property
    def out_waiting(self) -> int:
        """Always 0: written bytes reach the firmware at once."""
        if not self.is_open:
            raise PortNotOpenError()
        return 0

    def read(self, size: int = 1) -> bytes:
        """Read up to ``size`` bytes, waiting at most ``timeout`` seconds in all.

        With ``timeout`` None it blocks until ``size`` bytes arrived; with 0 it
        returns at once.  A short result means the time ran out.
        """
        if not self.is_open:
            raise PortNotOpenError()
        timeout = self._timeout
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while len(self._rx) < size:
                if self._lost:
                    raise SerialException(
                        "device reports readiness to read but returned no data "
                        "(device disconnected or multiple access on port?)")
                if not self.is_open or timeout == 0:
                    break
                wait = None if deadline is None else deadline - time.monotonic()
                if wait is not None and wait <= 0.0:
                    break
                gap = self._inter_byte_timeout
                if gap is not None and self._rx:
                    wait = gap if wait is None else min(wait, gap)
                had = len(self._rx)
                self._cond.wait(wait)
                if gap is not None and had and len(self._rx) == had:
                    break  # pause between bytes longer than inter_byte_timeout
            data = bytes(self._rx[:size])
            del self._rx[:size]
        return data

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Send bytes to the firmware; raises `serial.SerialException` if closed or unplugged."""
        if not self.is_open:
            raise PortNotOpenError()
        if self._lost:
            raise SerialException("write failed: device disconnected")
        data = to_bytes(data)
        assert self._firmware is not None
        self._firmware.receive(data)
        return len(data)

    def flush(self) -> None:
        """Nothing to wait for: written bytes are delivered at once."""
        if not self.is_open:
            raise PortNotOpenError()

    def reset_input_buffer(self) -> None:
        """Discard everything received and not read yet."""
        if not self.is_open:
            raise PortNotOpenError()
        with self._cond:
            self._rx.clear()

    def reset_output_buffer(self) -> None:
        """Nothing to discard: written bytes are delivered at once."""
        if not self.is_open:
            raise PortNotOpenError()

    def cancel_read(self) -> None:
        """Wake a blocked `read` (it returns what it has)."""
        with self._cond:
            self._cond.notify_all()

    @property
    def cts(self) -> bool:
        if not self.is_open:
            raise PortNotOpenError()
        return True

    @property
    def dsr(self) -> bool:
        if not self.is_open:
            raise PortNotOpenError()
        return True

    @property
    def ri(self) -> bool:
        if not self.is_open:
            raise PortNotOpenError()
        return False

    @property
    def cd(self) -> bool:
        if not self.is_open:
            raise PortNotOpenError()
        return True

    # ------------------------------------------------------------------ simulation

    def disconnect(self) -> None:
        """Simulate pulling the cable: later reads and writes raise `serial.SerialException`."""
        with self._cond:
            self._lost = True
            self._cond.notify_all()
        if self._firmware is not None:
            self._firmware.detach()

    def _deliver(self, data: bytes) -> None:
        with self._cond:
            if self.is_open and not self._lost:
                self._rx += data
                self._cond.notify_all()
