"""The calibration routines as observable jobs: events in order, the same result as the
routine's own steps, board placements answered by a front end from another thread, stop."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from calibration import (
    BoardSpec,
    CalibrationJob,
    CalibrationSettings,
    PlaceBoard,
    ProcamViewResult,
    ProjectorCalibrationJob,
    TableViewResult,
    ViewResult,
    capture,
    solve,
)
from calibration.jobs import HAND_HELD, TABLE
from scanner.devices.camera import Camera
from scanner.devices.controller import Controller
from scanner.devices.open import open_rig
from scanner.devices.projector import Projector
from scanner.devices.rig import HardwareOptions, Rig, SimulatorOptions
from scanner.errors import CalibrationError
from scanner.pipeline.job import Finished, Paused, Progress, Resumed, Started, Stopped

SPEC = BoardSpec.parse("chessboard:9x6:15mm")
ANGLES = (-40.0, -20.0, 0.0, 20.0, 40.0)
VIEWS = 6
SMALL = SimulatorOptions(width=320, height=240, seed=5)


def _settings(origin_height_mm: float) -> CalibrationSettings:
    # Small: 320x240, 6 views, 5 angles; the limits relaxed to what so few frames give.
    return CalibrationSettings(SPEC, origin_height_mm, views=VIEWS, angles_deg=ANGLES,
                               min_table_views=4, min_laser_points=50)


class PretendHardware(Rig):
    """The simulator behind a rig that, like hardware, has nobody to place the board."""

    def __init__(self, sim: Rig) -> None:
        self.sim = sim
        self.options = HardwareOptions()

    @property
    def camera(self) -> Camera:
        return self.sim.camera

    @property
    def controller(self) -> Controller:
        return self.sim.controller

    @property
    def projector(self) -> Projector | None:
        return self.sim.projector

    def board_if_open(self) -> Controller | None:
        return self.sim.board_if_open()

    def describe(self) -> str:
        return f"pretend hardware: {self.sim.describe()}"

    def release(self) -> None:
        """Nothing: the test closes the simulator."""


def _lasers_on(rig: Rig) -> bool:
    return any(rig.firmware.state_at().lasers)


def test_job_emits_each_view_in_order_and_solves_as_capture_and_solve() -> None:
    with open_rig(SMALL) as rig:
        placer = rig.board_placer(SPEC, views=VIEWS)
        settings = _settings(placer.origin_height_mm)
        expected = solve(capture(rig.controller, rig.camera, placer, settings), settings)

    with open_rig(SMALL) as rig:
        placer = rig.board_placer(SPEC, views=VIEWS)
        job = CalibrationJob(rig, settings, placer=placer)
        events = []
        job.subscribe(events.append)
        outcome = job.run()
        assert not _lasers_on(rig)

    total = VIEWS + len(ANGLES)
    assert [type(e) for e in events] == \
        [Started] + [ViewResult] * VIEWS + [TableViewResult] * len(ANGLES) + [Finished]
    assert events[0].total == total and job.total == total
    steps = events[1:-1]
    assert all(isinstance(e, Progress) for e in steps)
    assert [e.done for e in steps] == list(range(1, total + 1))
    assert {e.total for e in steps} == {total}
    assert [e.index for e in steps] == list(range(VIEWS)) + list(range(len(ANGLES)))
    assert [e.phase for e in steps] == ["camera"] * VIEWS + ["table"] * len(ANGLES)
    for e in steps[:VIEWS]:
        assert e.found == (e.reason == "")
        assert e.corners.shape == ((54, 2) if e.found else (0, 2))
    assert sum(e.found for e in steps[:VIEWS]) >= 4
    table = steps[VIEWS:]
    assert [e.angle_deg for e in table] == pytest.approx(ANGLES, abs=0.06)
    assert all(e.found and set(e.stripes) == {"left", "right"} for e in table)
    assert steps[-1].eta_s == 0.0
    assert events[-1].result is outcome and job.observations is not None

    # The job is the routine's own steps: the same frames give the same calibration.
    got, want = outcome.calibration, expected.calibration
    np.testing.assert_allclose(got.camera.matrix, want.camera.matrix, rtol=1e-12)
    np.testing.assert_allclose(got.camera.distortion, want.camera.distortion, rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose(got.table_to_camera.translation,
                               want.table_to_camera.translation, rtol=1e-9)
    for a, b in zip(got.lasers, want.lasers, strict=True):
        assert a.name == b.name
        np.testing.assert_allclose(a.plane.normal, b.plane.normal, atol=1e-12)
        assert a.plane.distance == pytest.approx(b.plane.distance, abs=1e-9)
    assert outcome.notes == expected.notes


def test_on_hardware_the_job_waits_for_each_placement_from_the_front_end() -> None:
    with open_rig(SMALL) as sim:
        person = sim.board_placer(SPEC, views=VIEWS)  # the person the front end asks
        settings = _settings(person.origin_height_mm)
        job = CalibrationJob(PretendHardware(sim), settings)
        events: list = []
        paused = threading.Event()
        answerers: list[threading.Thread] = []

        def answer(event: PlaceBoard) -> None:
            if event.what == HAND_HELD and event.index == 0:
                # Paused while waiting for the board: the job waits, then goes on.
                job.pause()
                assert paused.wait(5)
                job.resume()
            time.sleep(0.05)  # a person is slower than the job's poll
            events.append(("answered", event.what, event.index))
            if event.what == TABLE:
                person.stand_on_table()
            else:
                person.hold_view(event.index, event.total, event.hint)
            event.placed()

        def listener(event) -> None:
            events.append(event)
            if isinstance(event, Paused):
                paused.set()
            if isinstance(event, PlaceBoard):
                # A front end with its own thread: the listener only hands the event over.
                thread = threading.Thread(target=answer, args=(event,))
                answerers.append(thread)
                thread.start()

        job.subscribe(listener)
        outcome = job.start().wait(timeout=120)
        for thread in answerers:
            thread.join(5)
        assert not _lasers_on(sim)

    asks = [e for e in events if isinstance(e, PlaceBoard)]
    assert [(e.what, e.index, e.total) for e in asks] == \
        [(HAND_HELD, k, VIEWS) for k in range(VIEWS)] + [(TABLE, 0, 1)]
    assert asks[0].hint == "" and asks[0].text.startswith(f"view 1/{VIEWS}: hold the board")
    assert f"{person.origin_height_mm:g} mm above the table" in asks[-1].text
    assert all(e.answered for e in asks)
    # Each view was captured only after its placement was answered.
    for k in range(VIEWS):
        answered = events.index(("answered", HAND_HELD, k))
        result = next(i for i, e in enumerate(events)
                      if isinstance(e, ViewResult) and e.index == k)
        assert events.index(asks[k]) < answered < result
    first_view = next(i for i, e in enumerate(events) if isinstance(e, ViewResult))
    kinds = [type(e) for e in events[:first_view]]
    assert kinds.index(Paused) < kinds.index(Resumed)
    table_answered = events.index(("answered", TABLE, 0))
    assert all(events.index(e) > table_answered for e in events
               if isinstance(e, TableViewResult))
    assert sum(isinstance(e, ViewResult) and e.found for e in events) >= 4
    assert isinstance(events[-1], Finished) and outcome is not None
    assert len(outcome.calibration.lasers) == 2


def test_stop_while_waiting_for_a_placement_ends_the_job_at_once() -> None:
    with open_rig(SMALL) as sim:
        settings = _settings(20.0)
        job = CalibrationJob(PretendHardware(sim), settings,
                             camera=sim.exact_calibration().camera)
        events: list = []
        asked = threading.Event()

        def listener(event) -> None:
            events.append(event)
            if isinstance(event, PlaceBoard):
                asked.set()  # and never answered

        job.subscribe(listener)
        job.start()
        assert asked.wait(30)
        time.sleep(0.2)
        assert not job.done and job.state == "running"
        t0 = time.monotonic()
        job.stop("the user cancelled")
        assert job.wait(timeout=2) is None
        assert time.monotonic() - t0 < 1.0
        assert not _lasers_on(sim)
    # With the camera known, the first placement is the table's.
    assert [type(e) for e in events] == [Started, PlaceBoard, Stopped, Finished]
    assert events[1].what == TABLE and not events[1].answered
    assert events[2].reason == "the user cancelled" and events[2].by_user
    assert events[-1].result is None and job.observations is None


def test_stop_between_table_angles_leaves_the_lasers_off() -> None:
    with open_rig(SMALL) as rig:
        placer = rig.board_placer(SPEC, views=VIEWS)
        job = CalibrationJob(rig, _settings(placer.origin_height_mm), placer=placer,
                             camera=rig.exact_calibration().camera)
        events: list = []

        def listener(event) -> None:
            events.append(event)
            if isinstance(event, TableViewResult):
                job.stop()  # from the job's own thread, as a listener may

        job.subscribe(listener)
        assert job.run() is None
        assert not _lasers_on(rig)
    assert [type(e) for e in events] == [Started, TableViewResult, Stopped, Finished]


def test_a_placement_nobody_can_answer_fails_instead_of_waiting_for_ever() -> None:
    with open_rig(SMALL) as sim:
        settings = _settings(20.0)
        alone = CalibrationJob(PretendHardware(sim), settings)
        with pytest.raises(CalibrationError, match="nothing listens for PlaceBoard"):
            alone.run()
        ignored = CalibrationJob(PretendHardware(sim), settings, placement_timeout_s=0.2)
        asks = []
        ignored.subscribe(lambda e: isinstance(e, PlaceBoard) and asks.append(e))
        t0 = time.monotonic()
        with pytest.raises(CalibrationError, match=r"nobody placed the board for view 1/6 "
                                                   r"within 0.2 s"):
            ignored.run()
        assert time.monotonic() - t0 < 2.0 and len(asks) == 1
        assert not _lasers_on(sim)


def test_projector_calibration_job_on_the_simulator() -> None:
    options = SimulatorOptions(width=320, height=240, seed=5, projector=True)
    with open_rig(options) as rig:
        placer = rig.board_placer(SPEC, views=5, for_projector=True)
        job = ProjectorCalibrationJob(rig, SPEC, views=5, placer=placer)
        events: list = []
        job.subscribe(events.append)
        outcome = job.run()
        assert not rig.projector.pattern_at().any()  # blank after
    assert [type(e) for e in events] == [Started] + [ProcamViewResult] * 5 + [Finished]
    steps = events[1:-1]
    assert [(e.index, e.done, e.total, e.phase) for e in steps] == \
        [(k, k + 1, 5, "projector") for k in range(5)]
    assert all(e.found and e.corners.shape == (54, 2) and 0 < e.decoded_fraction < 1
               for e in steps)
    assert [v.name for v in outcome.views] == [f"capture_{k}" for k in range(5)]
    assert outcome.calibration.projector is not None
    assert outcome.result.rms_projector_px < 0.5


def test_projector_placements_are_events_on_hardware() -> None:
    options = SimulatorOptions(width=320, height=240, seed=5, projector=True)
    with open_rig(options) as sim:
        job = ProjectorCalibrationJob(PretendHardware(sim), SPEC, views=2)
        asks: list[PlaceBoard] = []

        def listener(event) -> None:
            if isinstance(event, PlaceBoard):
                asks.append(event)
                job.stop()  # the person walked away: stopped while waiting
        job.subscribe(listener)
        assert job.run() is None
        assert not sim.projector.pattern_at().any()
    assert [(e.what, e.index, e.total) for e in asks] == [(HAND_HELD, 0, 2)]
