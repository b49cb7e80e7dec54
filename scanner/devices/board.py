"""The board contract: what scans and calibration need of the turntable and laser board.

Every board, real or simulated, speaks the line protocol of
``firmware/PROTOCOL.md``; :class:`~scanner.devices.controller.Controller` is
the host side of it, on any pyserial port or URL (``/dev/ttyACM0``, the
simulator's ``sim://``, simavr's pty), so the simulator plugs in below the
controller, as firmware.  The scan loops, latency measurement and calibration
routines are written against this :class:`Board` protocol only: a board that
speaks another protocol plugs in as another class with these methods
(the contract suite ``tests/devices/test_protocol.py`` tests the wire protocol
on every firmware).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

__all__ = ["Board"]


@runtime_checkable
class Board(Protocol):
    """A turntable with line lasers, as the scan loops drive it.

    Every call has a deadline: a board that does not answer raises
    :class:`~scanner.errors.DeviceTimeout`, a lost one
    :class:`~scanner.errors.PortGone`.
    """

    #: The port or URL the board is on, for messages.
    port: str

    def identify(self) -> object:
        """Check that the board runs a supported firmware; returns what it said (name,
        version, protocol)."""
        ...

    def move_to(self, deg: float, *, wait: bool = True) -> float:
        """Turn the table to ``deg`` degrees; returns the angle it reports after the move,
        degrees (whole microsteps, what triangulation must use)."""
        ...

    def wait_moves(self, timeout: float | None = None) -> None:
        """Wait until the table stands still (after ``move_to(..., wait=False)``)."""
        ...

    def set_laser(self, index: int, on: bool) -> None:
        """Switch laser output ``index`` on or off (confirmed by the board)."""
        ...

    def lasers_off(self, *, quiet: bool = False) -> None:
        """Every laser off; with ``quiet`` a board that does not answer is only logged
        (the way out of every error path)."""
        ...

    def close(self) -> None:
        """Release the port."""
        ...
