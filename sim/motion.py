"""Motion of the virtual turntable: trapezoidal velocity profiles in (micro)steps.

`plan_move` plans a move from wherever the table is (it may be moving) to
rest at an integer step target; `MotionProfile` evaluates the plan at any
instant, so the simulated camera can ask where the table was when a frame
was exposed.  Units are steps, steps/s and steps/s²; times are seconds on the
firmware's clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["MotionProfile", "Segment", "move_time", "plan_move", "round_half_away"]


@dataclass(frozen=True)
class Segment:
    """One piece of constant acceleration of a planned move."""

    t: float  # start, seconds after the profile's start
    p: float  # position at start, steps
    v: float  # velocity at start, steps/s
    a: float  # constant acceleration, steps/s²
    dur: float  # seconds


class MotionProfile:
    """A planned motion from ``(t0, p0, v0)`` to rest at an integer step target.

    Parameters
    ----------
    t0 : float
        Start, seconds on the firmware's clock.
    p0, v0 : float
        Position (steps) and velocity (steps/s) at ``t0``.
    target : int
        Where the move ends, steps.
    segments : list of Segment
        The plan, from `plan_move`; empty for a table at rest.
    """

    def __init__(self, t0: float, p0: float, v0: float, target: int,
                 segments: list[Segment]) -> None:
        self.t0 = t0
        self.p0 = p0
        self.v0 = v0
        self.target = target
        self.segments = segments
        self.end = t0 + sum(s.dur for s in segments)

    @classmethod
    def rest(cls, t: float, steps: int) -> MotionProfile:
        """A table standing still at ``steps`` from time ``t`` on."""
        return cls(t, float(steps), 0.0, steps, [])

    def at(self, t: float) -> tuple[float, float]:
        """Position (steps) and velocity (steps/s) at time t."""
        if t >= self.end:
            return float(self.target), 0.0
        dt = t - self.t0
        if dt <= 0.0:
            return self.p0, self.v0
        for s in self.segments:
            if dt < s.t + s.dur:
                tau = dt - s.t
                return s.p + s.v * tau + 0.5 * s.a * tau * tau, s.v + s.a * tau
        return float(self.target), 0.0


def plan_move(p0: float, v0: float, target: int, vmax: float, amax: float) -> list[Segment]:
    """Plan a trapezoidal move from position p0 with velocity v0 to rest at target.

    A move already under way is first braked to a stop if it heads away from
    the target or cannot stop in time.

    Parameters
    ----------
    p0, v0 : float
        Position (steps) and velocity (steps/s) now.
    target : int
        Steps.
    vmax, amax : float
        Cruise speed (steps/s) and acceleration (steps/s²), both > 0.

    Returns
    -------
    list of Segment
        Times relative to now; empty when already at rest on the target.
    """
    segments: list[Segment] = []
    t, p, v = 0.0, p0, v0

    def push(a: float, dur: float) -> None:
        nonlocal t, p, v
        if dur <= 0.0:
            return
        segments.append(Segment(t, p, v, a, dur))
        p += v * dur + 0.5 * a * dur * dur
        v += a * dur
        t += dur

    d = target - p
    if v != 0.0 and (v * d <= 0.0 or v * v / (2.0 * amax) > abs(d)):
        push(-math.copysign(amax, v), abs(v) / amax)
        v = 0.0
        d = target - p
    if abs(d) < 1e-9:
        return segments
    s = math.copysign(1.0, d)
    u = abs(v)
    if u > vmax:  # speed was lowered during the move: slow down to the new cruise speed
        push(-s * amax, (u - vmax) / amax)
        peak = vmax
    else:
        # peak² = a·D + u²/2 makes the accelerate and brake phases cover exactly D
        peak = min(vmax, math.sqrt(amax * abs(d) + u * u / 2.0))
        push(s * amax, (peak - u) / amax)
    v = s * peak
    cruise = abs(target - p) - peak * peak / (2.0 * amax)
    if cruise > 0.0:
        push(0.0, cruise / peak)
    push(-s * amax, peak / amax)
    return segments


def move_time(steps: float, vmax: float, amax: float) -> float:
    """Seconds a move of ``steps`` (micro)steps takes from rest to rest (trapezoid or triangle).

    Parameters
    ----------
    steps : float
        Distance, steps (the sign does not matter).
    vmax, amax : float
        Cruise speed (steps/s) and acceleration (steps/s²), both > 0.
    """
    return sum(s.dur for s in plan_move(0.0, 0.0, round_half_away(abs(steps)), vmax, amax))


def round_half_away(x: float) -> int:
    """Round to the nearest integer, halves away from zero (C's ``lround``)."""
    return math.floor(x + 0.5) if x >= 0 else -math.floor(-x + 0.5)
