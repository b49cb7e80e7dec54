"""pyserial URL handlers of the simulator (``sim://``).

pyserial looks for a module ``protocol_<scheme>`` in every package named in
``serial.protocol_handler_packages``; `register` adds this package there.
"""

from __future__ import annotations

import serial

__all__ = ["register"]


def register() -> None:
    """Make ``serial.serial_for_url("sim://...")`` work (idempotent)."""
    if __name__ not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(__name__)
