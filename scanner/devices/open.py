"""Opening a rig from its description: the simulator (found by entry point) or the real
devices of a device profile."""

from __future__ import annotations

from scanner.devices.rig import HardwareOptions, Rig, RigOptions, SimulatorOptions
from scanner.errors import InputError

__all__ = ["open_rig"]


def open_rig(options: RigOptions) -> Rig:
    """Open the rig ``options`` describe.

    Parameters
    ----------
    options : SimulatorOptions or HardwareOptions

    Returns
    -------
    Rig
        Open and identified; close it (or use it as a context manager).

    Raises
    ------
    InputError
        When a device is not named anywhere or the simulator is not installed.
    DeviceError
        When a device cannot be opened (the message names it).
    """
    if isinstance(options, SimulatorOptions):
        from scanner.devices.plugins import load_backend, register_serial_url_handlers

        register_serial_url_handlers()
        return load_backend("sim")(options)
    if isinstance(options, HardwareOptions):
        from scanner.devices.hardware import open_hardware
        from scanner.devices.plugins import register_serial_url_handlers

        register_serial_url_handlers()
        return open_hardware(options.profile, port=options.port, video=options.video,
                             display=options.display, board=options.board,
                             projector=options.projector, timeout_s=options.timeout_s)
    raise InputError(f"open_rig: {options!r} is not a SimulatorOptions or HardwareOptions")
