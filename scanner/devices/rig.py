"""The written contract of a whole scanner: what the simulator and real hardware both provide.

A :class:`Rig` is a board (turntable and lasers), a camera and, for
structured light, a projector, opened together and closed together.  Used as
a context manager it always leaves the lasers off and the projector blank,
whatever happened inside the ``with`` block.

Which rig is opened is described by data, not by a command line: a
:class:`SimulatorOptions` or a :class:`HardwareOptions`.  A session keeps that
description (``session.json`` ``"rig"``), so ``resume`` opens the same rig
again.  :func:`scanner.devices.open.open_rig` turns a description into an open
rig; the simulator is found through the ``triscan.backends`` entry point, so
``scanner`` never imports it.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from scanner.errors import DeviceError, InputError

if TYPE_CHECKING:
    from scanner.devices.board import Board
    from scanner.devices.camera import Camera
    from scanner.devices.projector import Projector
    from scanner.io.calibration_file import Calibration

log = logging.getLogger(__name__)

__all__ = ["BoardPlacer", "HardwareOptions", "Rig", "RigOptions", "SimulatorOptions",
           "parse_sim_faults", "rig_options_from_dict"]

#: Simulator faults of the board (a pulled cable): dropped on resume, the cable is back.
BOARD_FAULTS = ("drop_reply", "garbage", "stall_after")
#: Simulator faults of the camera: what the camera is, kept on resume.
CAMERA_FAULTS = ("latency_s", "stamp_lag_s")


class BoardPlacer(Protocol):
    """Whoever puts the calibration board where a calibration routine needs it.

    On hardware that is a person answering prompts (a front end turns the
    calls into prompts or events); the simulator moves its board itself.
    """

    def hold_view(self, index: int, total: int, hint: str) -> None:
        """Hold the board still in hand-held view ``index`` of ``total``; ``hint`` says
        which part of the image still lacks corners."""

    def stand_on_table(self) -> None:
        """Stand the board on the table, facing the camera, for the turntable phase."""


@dataclass(frozen=True)
class SimulatorOptions:
    """The rendered simulator, as ``triscan scan --sim`` options describe it.

    Parameters
    ----------
    object : str
        Built-in object name (``vase``, ``star``, ...) or a mesh file in millimetres.
    pose : str
        Turns of the object before it is placed (``"x90"``, ``"x90,z30"``): a second pose.
    seed : int
        Seed of the camera noise and of the board's faults.
    width, height : int
        Camera resolution, pixels.
    noise : bool
        Shot and read noise on the camera.
    firmware : str
        ``"virtual"`` (Python firmware) or ``"simavr"`` (the real C firmware in simavr).
    projector : bool
        Add the projector beside the camera (structured light).
    light : float
        Room light as a fraction of normal.
    laser_turn_deg : float
        Misalign the lasers, turning their fans by this angle, degrees.
    faults : dict of str to float
        Fault injection: board ``drop_reply``, ``garbage``, ``stall_after``; camera
        ``latency_s``, ``stamp_lag_s``.
    camera_lag_s : float or None
        Frame-time lag to correct (measured by ``triscan devices latency --sim``).
    timeout_s : float
        Deadline of each reply from the board, seconds.
    realism : str
        Image formation: ``"ideal"`` (the method's floor: no speckle, exact
        frames) or ``"webcam"`` (what a webcam and a diode laser give: speckle,
        MJPG, vignetting, depth of field, a semi-glossy table).
    material : str
        The object's material: ``"matte"``, ``"dark"``, ``"glossy"`` or ``"translucent"``.
    timing : str, mapping or None
        None (default): untimed, on real time, frames rendered on demand.  A timed
        simulator on a simulated clock that the camera, board, projector and the
        scan loop share (``rig.camera.clock``), so a scan's device time is exact
        whatever the rendering takes: a model name (``"webcam30"``: 30 frames/s,
        100 ms from exposure end to delivery, 1 ms jitter, 1 frame in 1000 lost,
        a Ciclop table at 200 deg/s and 200 deg/s², 2 ms a serial line, a 60 Hz
        projector) or its parameters by name (``{"preset": "webcam30", "fps":
        60}``; see ``sim.timing.TimingModel``: ``fps``, ``exposure_s``,
        ``latency_s``, ``jitter_s``, ``drop_rate``, ``buffers``, ``phase_s``,
        ``serial_delay_s``, ``table_speed_deg_s``, ``table_accel_deg_s2``,
        ``projector_hz``).
    """

    object: str = "vase"
    pose: str = ""
    seed: int = 0
    width: int = 1280
    height: int = 960
    noise: bool = True
    firmware: str = "virtual"
    projector: bool = False
    light: float = 1.0
    laser_turn_deg: float = 0.0
    faults: Mapping[str, float] = field(default_factory=dict)
    camera_lag_s: float | None = None
    timeout_s: float = 2.0
    realism: str = "ideal"
    material: str = "matte"
    timing: str | Mapping[str, Any] | None = None

    kind = "simulator"

    def __post_init__(self) -> None:
        unknown = set(self.faults) - set(BOARD_FAULTS) - set(CAMERA_FAULTS)
        if unknown:
            raise InputError(f"simulator: unknown fault {sorted(unknown)[0]!r} (known: "
                             f"{', '.join(BOARD_FAULTS + CAMERA_FAULTS)})")
        if self.firmware not in ("virtual", "simavr"):
            raise InputError(f"simulator: unknown firmware {self.firmware!r} (virtual or "
                             "simavr)")
        if self.realism not in ("ideal", "webcam"):
            raise InputError(f"simulator: unknown realism {self.realism!r} (ideal or webcam)")
        if self.material not in ("matte", "dark", "glossy", "translucent"):
            raise InputError(f"simulator: unknown material {self.material!r} (matte, dark, "
                             "glossy or translucent)")
        if not (16 <= self.width <= 8192 and 16 <= self.height <= 8192):
            raise InputError(f"simulator: resolution {self.width}x{self.height} out of range")
        timing = self.timing
        if not (timing is None or (isinstance(timing, str) and timing)
                or (isinstance(timing, Mapping) and all(isinstance(k, str) for k in timing))):
            raise InputError(f"simulator: timing must be a model name or its parameters by "
                             f"name, got {timing!r}")

    def without_board_faults(self) -> SimulatorOptions:
        """The same simulator with the board's faults removed (resuming after a pulled cable:
        the cable is back; the camera's faults are what the camera is, and stay)."""
        kept = {k: v for k, v in self.faults.items() if k in CAMERA_FAULTS}
        return dataclasses.replace(self, faults=kept)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, with ``"kind": "simulator"``."""
        doc = dataclasses.asdict(self)
        doc["faults"] = dict(self.faults)
        if self.timing is None:
            del doc["timing"]  # an untimed simulator's description is as it always was
        elif isinstance(self.timing, Mapping):
            doc["timing"] = dict(self.timing)
        return {"kind": self.kind, **doc}


@dataclass(frozen=True)
class HardwareOptions:
    """A real scanner: the devices of a device profile, or named explicitly.

    Parameters
    ----------
    profile : Path or None
        Device profile (default ``~/.config/triscan/devices.json`` when present).
    port : str or None
        Serial port of the board; overrides the profile's.
    video : str or None
        Camera node (``/dev/video0``); overrides the profile's.
    display : int or None
        The projector's display; overrides the profile's.
    projector : bool
        Open the projector.
    board : bool
        Open the board (a projector-camera rig without a turntable has none).
    timeout_s : float
        Deadline of each reply from the board, seconds.
    """

    profile: Path | None = None
    port: str | None = None
    video: str | None = None
    display: int | None = None
    projector: bool = False
    board: bool = True
    timeout_s: float = 2.0

    kind = "hardware"

    def __post_init__(self) -> None:
        if self.profile is not None:
            object.__setattr__(self, "profile", Path(self.profile))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, with ``"kind": "hardware"``."""
        doc = dataclasses.asdict(self)
        doc["profile"] = None if self.profile is None else str(self.profile)
        return {"kind": self.kind, **doc}


RigOptions = SimulatorOptions | HardwareOptions


def rig_options_from_dict(doc: Mapping[str, Any]) -> RigOptions:
    """Rebuild the rig description a session keeps (see ``to_dict``).

    Raises
    ------
    InputError
        For an unknown kind or field.
    """
    doc = dict(doc)
    kind = doc.pop("kind", None)
    cls: type[SimulatorOptions] | type[HardwareOptions]
    if kind == "simulator":
        cls = SimulatorOptions
    elif kind == "hardware":
        cls = HardwareOptions
        if doc.get("profile") is not None:
            doc["profile"] = Path(doc["profile"])
    else:
        raise InputError(f"rig: unknown kind {kind!r} (simulator or hardware)")
    names = {f.name for f in dataclasses.fields(cls)}
    for key in doc:
        if key not in names:
            raise InputError(f"rig: unknown {kind} option {key!r}")
    return cls(**doc)


class Rig(abc.ABC):
    """An open scanner: board, camera, projector.

    Subclasses (the simulator, real hardware) provide the devices; this class
    gives both the same safe ending.  Use it as a context manager::

        with scanner.open_rig(scanner.SimulatorOptions(width=640, height=480)) as rig:
            ...

    Leaving the block (normally, by an exception or Ctrl-C) switches the lasers
    off, blanks the projector and closes every device.
    """

    options: RigOptions
    #: The device profile the rig was opened from (kept in a session), or None.
    profile_file: Path | None = None

    @property
    @abc.abstractmethod
    def camera(self) -> Camera:
        """The camera."""

    @property
    @abc.abstractmethod
    def controller(self) -> Board:
        """The board (turntable and lasers), identified.

        Raises
        ------
        DeviceError
            When the rig has no board (a projector-camera rig opened without one).
        """

    @property
    def projector(self) -> Projector | None:
        """The projector, or None when the rig has none."""
        return None

    @property
    def has_board(self) -> bool:
        """True when the rig has a turntable board."""
        return True

    @property
    def kind(self) -> str:
        """``"simulator"`` or ``"hardware"``."""
        return self.options.kind

    @abc.abstractmethod
    def describe(self) -> str:
        """One line saying what this rig is."""

    def notes(self) -> list[str]:
        """Things the user should know before scanning (an unmeasured latency, ...)."""
        return []

    def camera_controls(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """Camera controls (name -> value) for the laser and pattern frames, and for the
        colour frame (a device profile's ``--control`` and ``--texture-control``)."""
        return {}, {}

    def exact_calibration(self) -> Calibration | None:
        """The rig's exact calibration where it is known (the simulator), else None."""
        return None

    def board_placer(self, board: Any, *, views: int = 16,
                     for_projector: bool = False, **where: Any) -> BoardPlacer | None:
        """Who places the calibration board: the simulator does it itself; on hardware
        None (the front end asks a person)."""
        return None

    @property
    def simulation_seconds(self) -> float | None:
        """Seconds spent simulating the devices (rendering) so far; None on hardware."""
        return None

    def board_if_open(self) -> Board | None:
        """The board if it is open now, else None (never opens it)."""
        return self.controller if self.has_board else None

    def safe_state(self) -> None:
        """Lasers off and projector blank; never raises for a device that is gone."""
        board = self.board_if_open()
        if board is not None:
            try:
                board.lasers_off(quiet=True)
            except DeviceError as exc:  # a board that is gone has no power on its lasers
                log.warning("could not switch the lasers off: %s", exc)
        proj = self.projector
        if proj is not None:
            try:
                proj.blank()
            except DeviceError as exc:
                log.warning("could not blank projector %s: %s", proj.name, exc)

    @abc.abstractmethod
    def release(self) -> None:
        """Close every device (called by :meth:`close` after :meth:`safe_state`)."""

    def close(self) -> None:
        """Lasers off, projector blank, every device closed."""
        try:
            self.safe_state()
        finally:
            self.release()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: ``--sim-faults`` keys and the :class:`SimulatorOptions` fault each sets, with its type.
SIM_FAULT_KEYS = {"drop": ("drop_reply", float), "garbage": ("garbage", float),
                  "stall_after": ("stall_after", int), "latency": ("latency_s", float),
                  "stamp_lag": ("stamp_lag_s", float)}


def parse_sim_faults(text: str) -> dict[str, float]:
    """Parse ``"drop=0.1,stall_after=20"`` into :attr:`SimulatorOptions.faults`.

    Raises
    ------
    InputError
        ``--sim-faults: ...`` naming an unknown fault or a bad value.
    """
    out: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, _, value = item.partition("=")
        if key not in SIM_FAULT_KEYS:
            raise InputError(f"--sim-faults: unknown fault {key!r} (known: "
                             f"{', '.join(SIM_FAULT_KEYS)})")
        name, kind = SIM_FAULT_KEYS[key]
        try:
            out[name] = kind(value)
        except ValueError:
            raise InputError(f"--sim-faults: {key} needs a {kind.__name__}, got {value!r}"
                             ) from None
    return out
