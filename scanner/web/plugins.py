"""What other packages plug into the web UI: the calibration wizard.

``scanner`` never imports the calibration routines (they sit above it), so
the wizard's back end lives in :mod:`calibration.web` and is found through the
``triscan.ui`` entry point, as ``triscan calibrate`` is found through
``triscan.commands``.  This module is the written interface both sides keep.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from scanner.devices.rig import Rig
    from scanner.io.calibration_file import Calibration
    from scanner.pipeline.job import Event, Job

__all__ = ["BoardSeen", "WaitForBoard", "Wizard", "WizardResult", "WizardRun", "load_wizard"]

#: Entry-point group of the UI's plug-ins; the ``wizard`` entry is the calibration wizard.
GROUP = "triscan.ui"

#: ``wait_for_board(what, index, total, hint, text)``: blocks until the person (or the
#: auto-capture) says the board is in place and still; raises
#: :class:`~scanner.pipeline.job.JobStopped` when the job is stopped meanwhile and
#: :class:`~scanner.errors.CalibrationError` when nobody answers in time.  ``what`` is
#: ``"hand-held"`` or ``"table"``; ``text`` the instruction in words.
WaitForBoard = Callable[[str, int, int, str, str], None]


@dataclass(frozen=True)
class BoardSeen:
    """The board as one live frame shows it.

    Attributes
    ----------
    found : bool
        True when the whole board (enough corners for a pose) was found.
    reason : str
        Why it was not found (too dark, blurred, wrong board, ...); empty when found.
    corners : (K, 2) float array
        Corner positions found, pixels (may be partial when not found).
    """

    found: bool
    reason: str
    corners: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


@dataclass
class WizardResult:
    """What a finished calibration gave, for the page and for the next scans.

    Attributes
    ----------
    calibration : Calibration or None
        The new calibration (already saved to ``file``); None when it failed.
    checks : list of dict
        One per figure: ``{"name", "value", "unit", "limit", "pass", "words"}``
        (``value``/``limit`` numbers or None).
    passed : bool
        True when every check passed.
    file : Path or None
        The calibration file written.
    report : Path or None
        The report picture (PNG) written.
    notes : list of str
        Further lines worth telling the user.
    """

    calibration: Calibration | None
    checks: list[dict[str, Any]]
    passed: bool
    file: Path | None
    report: Path | None
    notes: list[str] = field(default_factory=list)


class WizardRun(Protocol):
    """One calibration started from the page."""

    #: The calibration job (not started yet); the UI starts, watches and stops it.
    job: Job[Any]

    def message(self, event: Event) -> dict[str, Any] | None:
        """The page's message for a per-view event (``view_result``, see API.md), with
        the coverage grid so far; None for events the UI words itself."""

    def finish(self, outcome: Any) -> WizardResult:
        """Write the calibration file and the report PNG of the job's result (the job's
        return value, not None) and judge every figure.

        Raises
        ------
        TriscanError
            When the files cannot be written.
        """


class Wizard(Protocol):
    """The calibration wizard's back end (``calibration.web``)."""

    def detector(self, board: str) -> Callable[[np.ndarray], BoardSeen]:
        """A board detector for live frames ((H, W, 3) BGR uint8 -> :class:`BoardSeen`).

        Raises
        ------
        InputError
            For a board spec that does not parse (naming it).
        """

    def start(self, rig: Rig, request: Mapping[str, Any], *, base: Calibration | None,
              wait_for_board: WaitForBoard, out_dir: Path) -> WizardRun:
        """Check a ``POST /api/calibrate`` body and make the job.

        ``request``: ``kind`` (``"laser"`` or ``"projector"``), ``views``, ``board``,
        ``origin_height_mm`` (None: the simulator's own), ``auto_capture`` (the UI's
        business).  ``base`` is the calibration in use (kept by the projector
        calibration: its camera and turntable).  Files go to ``out_dir`` (created).

        Raises
        ------
        InputError
            Naming the field that is wrong (``views``, ``board``, ``origin_height_mm``,
            ``kind``) or what the rig lacks (a projector, a board).
        """


def load_wizard() -> Wizard | None:
    """The installed calibration wizard (``triscan.ui`` entry point ``wizard``), or None."""
    for ep in entry_points(group=GROUP):
        if ep.name == "wizard":
            factory = ep.load()
            return factory()
    return None
