"""The timing model of the timed simulator: how long each device takes, in simulated seconds.

With a :class:`TimingModel` the simulated scanner runs on a
:class:`sim.clock.SimClock` shared by the scan loop and every device:

* **Camera** (:class:`sim.timed_camera.TimedCamera`): the sensor exposes frames
  back to back on a frame clock, frame ``k`` starting at
  ``open + phase_s + k / fps + jitter``; each is delivered ``exposure + latency_s``
  after it started, unless it is dropped (probability ``drop_rate``, or no free
  driver buffer of ``buffers``).  Frame times are the exposure start, as
  uvcvideo gives them (plus the ``stamp_lag_s`` fault, if any).  A frame shows
  the table, lasers and pattern as they were at its exposure start.
* **Board** (:class:`sim.firmware.VirtualFirmware`): each command line and each
  reply takes ``serial_delay_s`` on the wire; a laser switches when its
  command arrives; a move takes its trapezoidal time from ``table_speed_deg_s``
  and ``table_accel_deg_s2`` and ``WAIT`` replies when it is over.
* **Projector** (:class:`sim.projector.SimProjector`): a pattern is on screen
  from the first refresh (``projector_hz``) after it is shown.

Rendering takes real time only: the clock never sees it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from scanner.errors import InputError

__all__ = ["TIMINGS", "TimingModel", "timing_model"]


@dataclass(frozen=True)
class TimingModel:
    """Device timing of the timed simulator (all times in seconds on the simulated clock).

    Parameters
    ----------
    fps : float
        Frame rate of the camera, frames/s.
    exposure_s : float or None
        Exposure time of each frame, s; None: the camera's exposure control
        (``exposure_time_absolute``, 10 ms by default).  At most one frame period.
    latency_s : float
        Pipeline latency from the end of a frame's exposure to its delivery to
        the host (readout, compression, USB, driver), s.
    jitter_s : float
        Standard deviation of each exposure start around the frame clock, s
        (clipped to a quarter period, so frames stay in order).
    drop_rate : float
        Probability that a frame is lost on the way (never delivered), 0 to 1.
    buffers : int
        Driver buffers: delivered frames not read yet are kept up to this many;
        later ones are lost until the host reads (as V4L2 does).
    phase_s : float
        Exposure start of the first frame after the camera is opened, s.
    serial_delay_s : float
        One way over the serial line, s: a command takes effect this long after
        the host sends it and its reply arrives this long after that (a
        16-byte line at 115200 baud is 1.4 ms, plus USB and the board's loop).
    table_speed_deg_s, table_accel_deg_s2 : float or None
        The board's factory ``speed`` (deg/s) and ``accel`` (deg/s²); None: the
        virtual firmware's own (720 deg/s, 7200 deg/s²).
    projector_hz : float
        Refresh rate of the projector, Hz: a pattern shown is on screen from the
        next refresh.
    """

    fps: float = 30.0
    exposure_s: float | None = None
    latency_s: float = 0.100
    jitter_s: float = 0.0
    drop_rate: float = 0.0
    buffers: int = 4
    phase_s: float = 0.0
    serial_delay_s: float = 0.002
    table_speed_deg_s: float | None = None
    table_accel_deg_s2: float | None = None
    projector_hz: float = 60.0

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, what: str) -> None:
            if not ok:
                raise InputError(f"timing: {name} must be {what}, got {getattr(self, name)!r}")

        check("fps", _finite(self.fps) and 0.1 <= self.fps <= 1000.0, "0.1 to 1000 frames/s")
        check("exposure_s", self.exposure_s is None or (_finite(self.exposure_s)
                                                        and self.exposure_s > 0.0), "> 0 s")
        check("latency_s", _finite(self.latency_s) and 0.0 <= self.latency_s <= 10.0,
              "0 to 10 s")
        check("jitter_s", _finite(self.jitter_s) and self.jitter_s >= 0.0, ">= 0 s")
        check("drop_rate", _finite(self.drop_rate) and 0.0 <= self.drop_rate < 1.0,
              "from 0 to below 1")
        check("buffers", isinstance(self.buffers, int) and 1 <= self.buffers <= 32, "1 to 32")
        check("phase_s", _finite(self.phase_s) and self.phase_s >= 0.0, ">= 0 s")
        check("serial_delay_s", _finite(self.serial_delay_s) and 0.0 <= self.serial_delay_s
              <= 1.0, "0 to 1 s")
        for name in ("table_speed_deg_s", "table_accel_deg_s2"):
            value = getattr(self, name)
            check(name, value is None or (_finite(value) and value > 0.0), "> 0")
        check("projector_hz", _finite(self.projector_hz) and self.projector_hz > 0.0, "> 0 Hz")

    @property
    def period_s(self) -> float:
        """Frame period ``1 / fps``, s."""
        return 1.0 / self.fps

    def board_settings(self) -> dict[str, float]:
        """The firmware factory settings this model sets (``speed``, ``accel``)."""
        out = {}
        if self.table_speed_deg_s is not None:
            out["speed"] = float(self.table_speed_deg_s)
        if self.table_accel_deg_s2 is not None:
            out["accel"] = float(self.table_accel_deg_s2)
        return out

    def to_dict(self) -> dict[str, Any]:
        """The parameters by name (what :func:`timing_model` takes back)."""
        return dataclasses.asdict(self)


def _finite(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and \
        math.isfinite(value)


#: Named timing models.  ``webcam30``: a USB webcam at 30 frames/s with 100 ms from the
#: end of exposure to delivery, 1 ms jitter and one frame in a thousand lost, on a
#: Ciclop table (the virtual firmware's 3200 microsteps a turn) at the speed and
#: acceleration Horus scans with (200 deg/s, 200 deg/s²); a 60 Hz projector.
TIMINGS: dict[str, TimingModel] = {
    "webcam30": TimingModel(fps=30.0, latency_s=0.100, jitter_s=0.001, drop_rate=0.001,
                            table_speed_deg_s=200.0, table_accel_deg_s2=200.0),
}


def timing_model(spec: TimingModel | str | Mapping[str, Any] | None) -> TimingModel | None:
    """The timing model that ``SimulatorOptions.timing`` describes.

    Parameters
    ----------
    spec : TimingModel, str, mapping or None
        None (untimed: real time, no frame clock), a name from :data:`TIMINGS`,
        a mapping of :class:`TimingModel` fields (with ``"preset"``: that named
        model with these fields changed), or a model.

    Raises
    ------
    InputError
        For an unknown name or field, or a bad value.
    """
    if spec is None or isinstance(spec, TimingModel):
        return spec
    if isinstance(spec, str):
        spec = {"preset": spec}
    fields = dict(spec)
    name = fields.pop("preset", None)
    base = TimingModel()
    if name is not None:
        if name not in TIMINGS:
            raise InputError(f"timing: unknown model {name!r} (known: {', '.join(TIMINGS)})")
        base = TIMINGS[name]
    known = {f.name for f in dataclasses.fields(TimingModel)}
    for key in fields:
        if key not in known:
            raise InputError(f"timing: unknown parameter {key!r} (known: preset, "
                             f"{', '.join(sorted(known))})")
    return dataclasses.replace(base, **fields)
