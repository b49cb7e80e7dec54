"""What the ``triscan calibrate`` commands share: running a calibration job in this
thread with its progress bar and terminal prompts, and one line per projector pose."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, TypeVar

from scanner.errors import InputError

if TYPE_CHECKING:
    from calibration.procam_routine import ProcamView
    from calibration.routine import PromptPlacer
    from scanner.cli.common import ProgressBar
    from scanner.pipeline.job import Job

R = TypeVar("R")

__all__ = ["pose_line", "run_job"]


def run_job(job: Job[R | None], *, bar: ProgressBar | None = None,
             prompt: PromptPlacer | None = None) -> R:
    """Run a calibration job in this thread and return what it solved.

    ``bar`` (a progress bar) moves with the job; ``prompt`` (a
    :class:`~calibration.routine.PromptPlacer`) asks the person at the terminal for
    each board placement the job asks for.  Each projector pose's line is said once
    the capture is over, also when the solve then fails.
    """
    from calibration.jobs import TABLE, PlaceBoard, ProcamViewResult

    poses: list[str] = []

    def listener(event: object) -> None:
        if isinstance(event, PlaceBoard) and prompt is not None:
            if event.what == TABLE:
                prompt.stand_on_table()
            else:
                prompt.hold_view(event.index, event.total, event.hint)
            event.placed()
        elif isinstance(event, ProcamViewResult):
            poses.append(pose_line(event.view))

    job.subscribe(listener)
    if bar is not None:
        job.subscribe(bar)
    try:
        result = job.run()
    finally:
        if bar is not None:
            bar.close()
        # After the bar and the prompts, together: the poses side by side.
        for line in poses:
            print(line, file=sys.stderr)
    if result is None:  # only a stop() from elsewhere; Ctrl-C raises
        raise InputError(f"{job.name} stopped: {job.stop_requested}")
    return result


def pose_line(view: ProcamView) -> str:
    """What one projector calibration pose gave, one line."""
    got = 0 if view.projection is None else int(view.projection.ok.sum())
    return (f"{view.name}: {view.decoded_fraction * 100:.1f} % of pixels decoded; "
            + (f"{got} of {len(view.detection.ids)} corners with projector coordinates"
               if view.detection.ok else f"board not found: {view.detection.reason}"))
