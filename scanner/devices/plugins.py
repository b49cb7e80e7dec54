"""Backends and serial URL handlers found through entry points.

``scanner`` never imports ``sim``: the simulator registers itself as the
``sim`` backend and as the package holding pyserial's ``sim://`` handler, and
the scanner looks those up by name.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

import serial

from scanner.errors import InputError

__all__ = ["load_backend", "register_serial_url_handlers"]


def load_backend(name: str) -> Callable[..., Any]:
    """The factory of the backend called ``name`` (group ``triscan.backends``).

    Raises
    ------
    InputError
        If no installed package provides it.
    """
    found = entry_points(group="triscan.backends", name=name)
    for ep in found:
        return ep.load()
    available = ", ".join(sorted(ep.name for ep in entry_points(group="triscan.backends")))
    raise InputError(
        f"no scanner backend named {name!r} is installed (available: {available or 'none'}); "
        "is triscan installed with 'pip install -e .'?"
    )


def register_serial_url_handlers() -> None:
    """Let ``serial.serial_for_url`` open the URL schemes that plugins provide (``sim://``)."""
    for ep in entry_points(group="triscan.serial_url_handlers"):
        if ep.value not in serial.protocol_handler_packages:
            serial.protocol_handler_packages.append(ep.value)
