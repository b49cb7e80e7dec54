"""The board's firmware as shipped with triscan: find its sources, build it with make.

The C sources, Makefiles and udev rule (``firmware/`` at the top of the repository)
are the data package ``scanner.firmware``, through the link ``scanner/firmware ->
../firmware``, so importlib.resources finds them the same way in a source checkout
(editable install) and in an installed wheel, which holds a copy.

Where the build goes: a source checkout builds into its own ``firmware/build``, as
``make -C firmware`` does; an installed copy builds into a per-user cache
(``$XDG_CACHE_HOME/triscan/firmware/<version>/<board>``), because site-packages may
be read-only and is shared by every user of that Python.
"""

from __future__ import annotations

import fcntl
import importlib.metadata
import importlib.resources
import os
import re
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from scanner.errors import InputError, PortNotFound, StorageError

__all__ = ["BOARDS", "HARNESS_HEADERS", "FirmwareBuild", "build", "build_dir", "build_harness",
           "cache_dir", "flash", "harness_dir", "in_checkout", "source_dir", "udev_rule"]

BOARDS = ("cnc_shield", "zum")
"""Pin maps the firmware builds for (``firmware/BOARD.md``)."""

HARNESS_HEADERS = Path("/usr/include/simavr")
"""Where libsimavr-dev puts the headers the simavr harness compiles against."""

_PACKAGE = "scanner.firmware"
_AVR_TOOLS = (("make", "make"), ("avr-gcc", "gcc-avr avr-libc"), ("avr-objcopy", "binutils-avr"))
_HARNESS_PACKAGES = "simavr libsimavr-dev libsimavrparts1 libelf-dev"


@dataclass(frozen=True)
class FirmwareBuild:
    """What ``make`` produced for one board.

    Attributes
    ----------
    board : str
        Pin map, one of :data:`BOARDS`.
    elf, hex : Path
        ``triscan.elf`` (for simavr and debugging) and ``triscan.hex`` (what avrdude
        flashes).
    flash_bytes, ram_bytes : int or None
        Program (flash) and static data (RAM) use in bytes as ``avr-size`` reports
        them; None if its output could not be read.
    log : str
        make's standard output: the compiler lines and the size report.
    """

    board: str
    elf: Path
    hex: Path
    flash_bytes: int | None
    ram_bytes: int | None
    log: str


def source_dir() -> Path:
    """The folder holding the firmware's ``Makefile``, ``src/`` and ``harness/``.

    Returns
    -------
    Path
        ``firmware/`` of a checkout, or ``scanner/firmware`` in site-packages.

    Raises
    ------
    InputError
        If the sources are not installed (an editable install made before they
        were package data, or a triscan installed as a zip).
    """
    try:
        root = importlib.resources.files(_PACKAGE)
    except ModuleNotFoundError:
        raise InputError(f"the firmware sources ({_PACKAGE}) are not installed: reinstall "
                         "triscan (pip install ., or pip install -e . in a checkout)") from None
    makefile = root / "Makefile"
    # make needs a real folder: a Traversable inside a zip would not do.
    if not isinstance(makefile, Path) or not makefile.is_file():
        raise InputError(f"no firmware Makefile in {root}: reinstall triscan (pip install .)")
    return makefile.parent.resolve()  # the checkout's firmware/, not the scanner/firmware link


def udev_rule() -> Path:
    """The udev rule shipped with triscan (``99-triscan.rules``).

    Returns
    -------
    Path
        Its path; the file may be missing if the sources are not installed (this
        never raises, so that ``triscan doctor`` can still say how to get it).
    """
    try:
        return source_dir() / "99-triscan.rules"
    except InputError:
        return Path("firmware/99-triscan.rules")


def in_checkout(src: Path | None = None) -> bool:
    """Whether the firmware sources are those of a source checkout (not site-packages).

    Parameters
    ----------
    src : Path or None
        The firmware folder; default :func:`source_dir`.
    """
    src = source_dir() if src is None else src
    # Only a checkout has firmware/ next to pyproject.toml; a wheel has scanner/firmware.
    return src.name == "firmware" and (src.parent / "pyproject.toml").is_file()


def cache_dir() -> Path:
    """Per-user folder for firmware built from an installed triscan.

    Returns
    -------
    Path
        ``$XDG_CACHE_HOME/triscan/firmware/<version>`` (``~/.cache`` when unset).
        The version keeps the builds of two installed versions apart: make goes by
        file times and would not see that another copy's sources differ.
    """
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    try:
        version = importlib.metadata.version("triscan")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    return Path(base) / "triscan" / "firmware" / version


def build_dir(board: str = "cnc_shield", src: Path | None = None) -> Path:
    """Where ``make`` writes the objects and ``triscan.elf``/``.hex`` for ``board``.

    Parameters
    ----------
    board : str
        One of :data:`BOARDS`.
    src : Path or None
        The firmware folder; default :func:`source_dir`.

    Returns
    -------
    Path
        ``firmware/build`` in a checkout (the Makefile rebuilds on a change of
        board there), else ``cache_dir() / board``.
    """
    _check_board(board)
    src = source_dir() if src is None else src
    if in_checkout(src):
        return src / "build"
    return cache_dir() / board


def harness_dir(src: Path | None = None) -> Path:
    """Where the simavr harness ``triscan-simavr`` is built.

    Parameters
    ----------
    src : Path or None
        The firmware folder; default :func:`source_dir`.

    Returns
    -------
    Path
        ``firmware/build`` in a checkout, else ``cache_dir() / "harness"``.
    """
    src = source_dir() if src is None else src
    return src / "build" if in_checkout(src) else cache_dir() / "harness"


def build(board: str = "cnc_shield", *, targets: Sequence[str] = ("all",),
          make_vars: Sequence[str] = ()) -> FirmwareBuild:
    """Build ``triscan.elf`` and ``triscan.hex`` for ``board`` (``make all``).

    make is incremental, so calling this again when nothing changed costs one
    make run (tens of milliseconds).

    Parameters
    ----------
    board : str
        Pin map, one of :data:`BOARDS`.
    targets : sequence of str
        make targets; ``("all", "flash")`` also flashes (see :func:`flash`).
    make_vars : sequence of str
        Extra ``NAME=value`` make variables (``PORT=/dev/ttyACM0``).

    Returns
    -------
    FirmwareBuild
        The files and their flash and RAM use.

    Raises
    ------
    InputError
        If make or the AVR toolchain is missing (naming the apt package), or the
        build fails (with make's last line).
    StorageError
        If the build folder cannot be created.
    """
    _check_board(board)
    for tool, package in _AVR_TOOLS:
        _need(tool, package)
    src = source_dir()
    out = build_dir(board, src)
    log = _make(src, out, [f"BOARD={board}", *make_vars, *targets])
    flash_bytes = _size(log, "Program")
    ram_bytes = _size(log, "Data")
    return FirmwareBuild(board, out / "triscan.elf", out / "triscan.hex", flash_bytes,
                         ram_bytes, log)


def flash(port: str, board: str = "cnc_shield") -> FirmwareBuild:
    """Build the firmware for ``board`` and write it to the Uno at ``port`` with avrdude.

    Parameters
    ----------
    port : str
        Serial port of the Arduino Uno (``/dev/ttyACM0``); its bootloader takes
        the upload.
    board : str
        Pin map, one of :data:`BOARDS`.

    Returns
    -------
    FirmwareBuild
        What was flashed; ``log`` also holds avrdude's output.

    Raises
    ------
    InputError
        If avrdude or the toolchain is missing, or make or avrdude fails.
    PortNotFound
        If ``port`` does not exist.
    """
    _need("avrdude", "avrdude")
    if not Path(port).exists():
        raise PortNotFound(f"serial port {port} does not exist (is the board plugged in?)")
    return build(board, targets=("all", "flash"), make_vars=(f"PORT={port}",))


def build_harness() -> Path:
    """Build the simavr harness (``firmware/harness``) that runs the firmware on a pty.

    Returns
    -------
    Path
        The ``triscan-simavr`` executable.

    Raises
    ------
    InputError
        If a C compiler, make or the simavr headers are missing (naming the apt
        packages), or the build fails.
    StorageError
        If the build folder cannot be created.
    """
    _need("make", "make")
    _need("cc", "gcc libc6-dev")
    if not (HARNESS_HEADERS / "sim_avr.h").is_file():
        raise InputError(f"the simavr headers are missing from {HARNESS_HEADERS} "
                         f"(apt install {_HARNESS_PACKAGES})")
    src = source_dir()
    out = harness_dir(src)
    _make(src / "harness", out, [])
    return out / "triscan-simavr"


def _check_board(board: str) -> None:
    if board not in BOARDS:
        raise InputError(f"unknown board {board!r} (use {' or '.join(BOARDS)})")


def _need(tool: str, package: str) -> None:
    if shutil.which(tool) is None:
        raise InputError(f"{tool} is not installed: apt install {package}")


@contextmanager
def _locked(folder: Path) -> Iterator[None]:
    # Two triscan processes building into one cache folder would write the same
    # objects at once; the second waits for the first and then finds them up to date.
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise StorageError(f"cannot create the firmware build folder {folder}: "
                           f"{exc.strerror}", folder, exc.errno) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _make(folder: Path, out: Path, args: Sequence[str]) -> str:
    """Run make in ``folder`` with ``BUILD=out``: its stdout, or InputError with its last line."""
    # BUILD on the command line overrides the Makefiles' own (build/, ../build), so the
    # source folder is only read: it may be a read-only site-packages.
    cmd = ["make", "-C", str(folder), f"BUILD={out}", *args]
    with _locked(out):
        proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        lines = (proc.stderr.strip() or proc.stdout.strip() or "failed").splitlines()
        what = " ".join(a for a in args if "=" not in a) or "all"
        raise InputError(f"make {what} in {folder} failed: {lines[-1]}")
    return proc.stdout


def _size(log: str, label: str) -> int | None:
    # avr-size -C prints "Program:   18452 bytes (56.3% Full)" and "Data: 676 bytes ...".
    found = re.search(rf"^{label}:\s+(\d+) bytes", log, re.MULTILINE)
    return int(found.group(1)) if found else None
