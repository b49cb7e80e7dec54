"""pyserial URL handler for ``sim://``: a serial port with a virtual firmware behind it.

URL format::

    sim://[name][?option=value[&option=value...]]

Options (all optional; they are `sim.firmware.VirtualFirmware` arguments):

``lasers``
    number of configured lasers, 1 to 4 (default 2)
``seed``
    seed of the fault generator, an integer or ``none`` (default 0)
``drop``
    probability that a reply is lost (default 0)
``garbage``
    probability that random bytes precede a reply (default 0)
``stall_after``
    the board hangs after this many lines (default: never)
``protocol``
    protocol version reported by ``ID`` (default 1)

Every opening of the port powers up a fresh firmware, available as the
port's ``firmware`` attribute; closing the port switches it off.
"""

from __future__ import annotations

import urllib.parse
from collections.abc import Callable
from typing import Any

from sim.firmware import VirtualFirmware
from sim.transport import VirtualSerial

__all__ = ["Serial", "parse_url"]


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise ValueError("expected a probability from 0 to 1")
    return value


def _optional_int(text: str) -> int | None:
    return None if text.lower() == "none" else int(text)


# URL option -> (VirtualFirmware argument, converter)
_OPTIONS: dict[str, tuple[str, Callable[[str], Any]]] = {
    "lasers": ("lasers", int),
    "seed": ("seed", _optional_int),
    "drop": ("drop_reply", _probability),
    "garbage": ("garbage", _probability),
    "stall_after": ("stall_after", _optional_int),
    "protocol": ("protocol", int),
}


def parse_url(url: str) -> dict[str, Any]:
    """Return the `VirtualFirmware` keyword arguments a ``sim://`` URL asks for.

    Parameters
    ----------
    url : str
        A URL such as ``sim://?lasers=2&seed=1&drop=0.1``.

    Returns
    -------
    dict
        Keyword arguments for `VirtualFirmware`.

    Raises
    ------
    ValueError
        If the URL is not a ``sim://`` URL, or an option is unknown, repeated
        or has a bad value.  The message names the URL and the option.
    """
    parts = urllib.parse.urlsplit(url)
    if parts.scheme.lower() != "sim":
        raise ValueError(f"not a sim:// URL: {url!r}")
    if parts.path not in ("", "/") or parts.fragment:
        raise ValueError(f"sim:// URL {url!r} has a path or fragment; expected "
                         "sim://[name][?option=value&...]")
    kwargs: dict[str, Any] = {}
    try:
        pairs = urllib.parse.parse_qsl(parts.query, keep_blank_values=True, strict_parsing=True)
    except ValueError:
        if parts.query:
            raise ValueError(f"malformed options {parts.query!r} in sim:// URL {url!r}") from None
        pairs = []
    known = ", ".join(sorted(_OPTIONS))
    for option, text in pairs:
        if option not in _OPTIONS:
            raise ValueError(f"unknown option {option!r} in sim:// URL {url!r} "
                             f"(known options: {known})")
        name, convert = _OPTIONS[option]
        if name in kwargs:
            raise ValueError(f"option {option!r} given twice in sim:// URL {url!r}")
        try:
            kwargs[name] = convert(text)
        except ValueError as exc:
            raise ValueError(f"bad value {text!r} for option {option!r} in sim:// URL "
                             f"{url!r}: {exc}") from None
    return kwargs


class Serial(VirtualSerial):
    """The port class pyserial's ``serial_for_url`` instantiates for ``sim://`` URLs."""

    def __init__(self, port: str | None = None, *args: Any, **kwargs: Any) -> None:
        super().__init__(None, port, *args, **kwargs)

    def open(self) -> None:
        """Power up a fresh virtual firmware as the URL describes, then open the port.

        Raises
        ------
        ValueError
            If the URL has an unknown option or a bad value.
        """
        if self.is_open:
            super().open()  # raises "already open"
        if self._port is None:
            super().open()  # raises "must be configured"
        firmware = VirtualFirmware(**parse_url(self._port))
        self._firmware = firmware
        try:
            super().open()
        except BaseException:
            firmware.close()
            raise

    def close(self) -> None:
        """Close the port and switch its firmware off (its last state stays readable)."""
        was_open = self.is_open
        super().close()
        if was_open and self._firmware is not None:
            self._firmware.close()
