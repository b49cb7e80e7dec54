"""The timed simulator: a simulated clock, frames on a frame clock, timed moves and refreshes.

Most tests drive a :class:`~sim.timed_camera.TimedCamera` with a stub renderer (no
ray casting) so they are fast; the last ones run today's ``run_scan`` on the
timed simulator and check its device time against the model's prediction.
"""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from scanner.devices.camera import Camera
from scanner.devices.clock import MONOTONIC, MonotonicClock
from scanner.devices.controller import Controller
from scanner.devices.rig import SimulatorOptions, rig_options_from_dict
from scanner.errors import CameraFrameTimeout, InputError
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from sim.backend import create_rig, open_simulator
from sim.camera import SimCamera
from sim.clock import SimClock
from sim.firmware import DEFAULT_SETTINGS, FirmwareState, VirtualFirmware
from sim.motion import move_time
from sim.projector import ProjectorSpec, SimProjector
from sim.timed_camera import TimedCamera
from sim.timing import TIMINGS, TimingModel, timing_model
from sim.transport import VirtualSerial

SIZE = (32, 24)


class StubRenderer:
    """What TimedCamera needs of a Renderer: a size and a render call (optionally slow)."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.rig = SimpleNamespace(camera=SimpleNamespace(size=SIZE))
        self.delay_s = delay_s
        self.calls: list[tuple[float, tuple[bool, ...]]] = []
        self.patterns: list[object] = []

    def render(self, angle: float, lasers: tuple[bool, ...], pattern: object = None
               ) -> np.ndarray:
        self.calls.append((angle, lasers))
        self.patterns.append(pattern)
        if self.delay_s:
            time.sleep(self.delay_s)  # real time only: the simulated clock must not see it
        return np.zeros((SIZE[1], SIZE[0], 3), np.uint8)


class StubBoard:
    """A board whose laser 0 switches on at ``on_at`` seconds on the clock."""

    def __init__(self, on_at: float = math.inf) -> None:
        self.on_at = on_at

    def state_at(self, t: float | None = None) -> FirmwareState:
        assert t is not None
        return FirmwareState(0.0, (t >= self.on_at, False), False, True)


def timed_camera(model: TimingModel, *, clock: SimClock | None = None, seed: int = 1,
                 renderer: StubRenderer | None = None, board: StubBoard | None = None,
                 projector: SimProjector | None = None) -> TimedCamera:
    return TimedCamera(renderer or StubRenderer(), board or StubBoard(), clock or SimClock(),
                       model, seed=seed, projector=projector)


# ---------------------------------------------------------------------- clocks


def test_sim_clock_advances_only_by_sleeps() -> None:
    clock = SimClock(5.0)
    assert clock.simulated and not MONOTONIC.simulated
    time.sleep(0.01)
    assert clock.now() == 5.0  # real time passing does not move it
    clock.sleep(0.25)
    assert clock.now() == 5.25
    clock.sleep(-1.0)
    clock.sleep_until(4.0)  # the past: nothing
    assert clock.now() == 5.25
    clock.sleep_until(6.0)
    assert clock.now() == 6.0 and clock.slept_s == pytest.approx(1.0)
    with pytest.raises(ValueError):
        clock.sleep(math.inf)
    seen: list[float] = []
    reader = threading.Thread(target=lambda: seen.append(clock.now()))
    reader.start()
    reader.join()
    assert seen == [6.0]  # another thread may read it


def test_monotonic_clock_is_real_time_and_the_default() -> None:
    clock = MonotonicClock()
    t0 = clock.now()
    clock.sleep_until(t0 + 0.02)
    assert clock.now() >= t0 + 0.02
    assert Camera.clock is MONOTONIC
    assert SimCamera(StubRenderer(), StubBoard()).clock is MONOTONIC  # type: ignore[arg-type]


def test_untimed_options_are_unchanged() -> None:
    plain = SimulatorOptions(width=64, height=48)
    assert "timing" not in plain.to_dict()
    timed = SimulatorOptions(width=64, height=48, timing={"preset": "webcam30", "fps": 60})
    assert rig_options_from_dict(timed.to_dict()) == timed
    with pytest.raises(InputError, match="timing"):
        SimulatorOptions(timing=30)  # type: ignore[arg-type]


def test_timing_models_by_name_and_parameters() -> None:
    assert timing_model(None) is None
    assert timing_model("webcam30") == TIMINGS["webcam30"]
    model = timing_model({"preset": "webcam30", "fps": 60.0})
    assert model is not None and model.fps == 60.0 and model.latency_s == 0.1
    with pytest.raises(InputError, match="unknown model"):
        timing_model("webcam31")
    with pytest.raises(InputError, match="unknown parameter"):
        timing_model({"frame_rate": 30})
    with pytest.raises(InputError, match="drop_rate"):
        TimingModel(drop_rate=1.0)


# ---------------------------------------------------------------------- camera


def test_frames_arrive_on_the_frame_clock_with_jitter_and_drops() -> None:
    model = TimingModel(fps=30.0, exposure_s=0.008, latency_s=0.1, jitter_s=0.001,
                        drop_rate=0.05)
    cam = timed_camera(model)
    frames = [cam.capture() for _ in range(300)]
    timing = list(cam.timings)
    seq = np.array([f.sequence for f in timing])
    starts = np.array([f.start for f in timing])
    gaps = np.diff(seq)
    assert (gaps >= 1).all() and (gaps > 1).sum() > 0  # drops skip a sequence number
    assert cam.lost == seq[-1] + 1 - len(seq)  # every missing number is a lost frame
    assert cam.overflowed == 0  # read as they come: no buffer ever fills
    residual = np.diff(starts) - gaps * model.period_s
    assert np.abs(residual).max() <= model.period_s / 2  # jitter clipped to +-T/4 each
    assert 0.5 * model.jitter_s < residual.std() / math.sqrt(2) < 1.5 * model.jitter_s
    for frame, t in zip(frames, timing, strict=True):
        assert frame.timestamp == t.start  # uvcvideo-style: the exposure start
        assert t.end - t.start == pytest.approx(model.exposure_s)
        assert t.delivered - t.end == pytest.approx(model.latency_s)  # latency after exposure
        assert t.read == t.delivered  # waited for: read when delivered
    # The same seed gives the same frames.
    again = timed_camera(model)
    for _ in range(300):
        again.capture()
    assert [t.start for t in again.timings] == [t.start for t in timing]


def test_no_frame_exposed_before_not_before() -> None:
    model = TimingModel(fps=30.0, latency_s=0.1, jitter_s=0.002, drop_rate=0.1)
    clock = SimClock()
    cam = timed_camera(model, clock=clock, seed=3)
    rng = np.random.default_rng(0)
    for _ in range(100):
        clock.sleep(float(rng.uniform(0.0, 0.2)))  # the host does something else meanwhile
        asked = clock.now() + float(rng.uniform(-0.05, 0.05))
        frame = cam.capture(not_before=asked)
        t = cam.timings[-1]
        assert frame.timestamp >= asked
        # ... and it is the first frame exposed since, that was not lost
        assert all(cam.frame_lost(k) or cam.frame_start(k) < asked
                   for k in range(max(0, t.sequence - 10), t.sequence))
        assert t.read == clock.now() >= t.delivered  # waited for it, or it was queued


def test_frame_shows_the_scene_at_its_exposure_start() -> None:
    renderer = StubRenderer()
    clock = SimClock()
    cam = timed_camera(TimingModel(), clock=clock, renderer=renderer, board=StubBoard(0.51))
    cam.capture(not_before=0.49)
    # Exposed from 0.5 to 0.51: before the switch, however late it is rendered.
    assert renderer.calls[-1][1] == (False, False) and cam.timings[-1].start == 0.5
    cam.capture(not_before=0.51)
    assert renderer.calls[-1][1] == (True, False) and cam.timings[-1].start >= 0.51


def test_full_buffers_keep_the_oldest_frames() -> None:
    model = TimingModel(fps=30.0, latency_s=0.1, buffers=4)
    clock = SimClock()
    cam = timed_camera(model, clock=clock)
    cam.capture()
    clock.sleep(1.0)  # about 30 frames delivered meanwhile, 4 kept
    old = cam.capture()  # no not_before: the oldest frame queued, stale as it is
    assert old.timestamp < clock.now() - 0.9
    assert cam.overflowed >= 25
    fresh = cam.capture(not_before=clock.now())
    assert fresh.timestamp >= old.timestamp + 0.9


def test_capture_times_out_on_the_simulated_clock() -> None:
    clock = SimClock()
    cam = timed_camera(TimingModel(), clock=clock)
    t0 = time.perf_counter()
    with pytest.raises(CameraFrameTimeout):
        cam.capture(timeout=2.0, not_before=100.0)
    assert clock.now() == pytest.approx(2.0)
    assert time.perf_counter() - t0 < 1.0  # no real waiting


def test_render_time_does_not_reach_the_clock() -> None:
    ends = []
    for delay in (0.0, 0.02):
        clock = SimClock()
        cam = timed_camera(TimingModel(jitter_s=0.001, drop_rate=0.05), clock=clock,
                           renderer=StubRenderer(delay))
        for _ in range(10):
            cam.capture(not_before=clock.now())
        ends.append(clock.now())
    assert ends[0] == ends[1]


# ---------------------------------------------------------------------- board and projector


@pytest.fixture
def timed_board():
    clock = SimClock()
    fw = VirtualFirmware(clock=clock, serial_delay_s=0.002,
                         factory={"speed": 200.0, "accel": 200.0})
    port = VirtualSerial(fw, port_name="sim://")
    ctl = Controller(port, timeout=2.0)
    yield clock, fw, ctl
    ctl.close()
    port.close()
    fw.close()


def test_moves_take_their_trapezoid_time(timed_board) -> None:
    clock, fw, ctl = timed_board
    d = 0.002
    spd = DEFAULT_SETTINGS["steps_per_deg"]
    wall = time.perf_counter()
    t0 = clock.now()
    assert ctl.move_to(360.0) == pytest.approx(360.0)
    # 360 deg at 200 deg/s, 200 deg/s²: 1 s up, 0.8 s cruise, 1 s down.
    assert clock.now() - t0 == pytest.approx(2.8 + 4 * d, abs=1e-9)
    assert move_time(360.0 * spd, 200.0 * spd, 200.0 * spd) == pytest.approx(2.8)
    # MOVE acts one line's time after it was sent; half way in time is half way round.
    assert fw.state_at(t0 + d + 1.4).angle_deg == pytest.approx(180.0, abs=1e-6)
    t1 = clock.now()
    ctl.move_to(361.8)  # 1.8 deg: a triangle, 2 sqrt(1.8 / 200) s
    assert clock.now() - t1 == pytest.approx(2 * math.sqrt(1.8 / 200.0) + 4 * d, abs=1e-9)
    assert time.perf_counter() - wall < 1.0  # simulated seconds, not real ones


def test_a_laser_switches_when_its_command_arrives(timed_board) -> None:
    clock, fw, ctl = timed_board
    t0 = clock.now()
    ctl.set_laser(0, True)
    assert clock.now() - t0 == pytest.approx(0.004)  # a line each way
    assert fw.state_at(t0 + 0.002 - 1e-9).lasers[0] is False
    assert fw.state_at(t0 + 0.002).lasers[0] is True


def test_projector_shows_from_the_next_refresh() -> None:
    clock = SimClock(0.005)
    proj = SimProjector(ProjectorSpec(), clock=clock, refresh_hz=60.0,
                        host_latency_s=1 / 60.0)
    w, h = proj.size
    white = np.full((h, w), 255, np.uint8)
    usable = proj.show(white)
    assert usable == pytest.approx(0.005 + 1 / 60.0)  # the host's latency covers a refresh
    assert proj.pattern_at(1 / 60.0 - 1e-9) is None
    assert proj.pattern_at(1 / 60.0) is not None
    clock.sleep_until(1.5 / 60.0)
    proj.show(np.zeros((h, w), np.uint8))
    assert proj.pattern_at(1.9 / 60.0).max() == 255  # the old one until the next refresh
    assert proj.pattern_at(2 / 60.0).max() == 0


# ---------------------------------------------------------------------- a scan


def predicted_scan_time(cam: TimedCamera, start: float, steps: int, lasers: int,
                        model: TimingModel) -> float:
    """Device time of today's sequential run_scan loop, from the model alone."""
    d = model.serial_delay_s
    spd = DEFAULT_SETTINGS["steps_per_deg"]
    vmax, amax = model.table_speed_deg_s * spd, model.table_accel_deg_s2 * spd
    period, exposure = model.period_s, cam.frame_exposure_s

    def frame_after(t: float) -> float:  # delivery of the first frame exposed from t on
        k = math.ceil((t - cam.opened - model.phase_s) / period - 1e-9)
        return cam.opened + model.phase_s + k * period + exposure + model.latency_s

    t = start + 2 * 2 * d  # lasers_off: two LASER lines and replies
    pos = 0
    for step in range(steps):
        target = round(step * 360.0 / steps * spd)
        acts = t + d  # MOVE
        wait_arrives = t + 3 * d  # its reply, then WAIT
        t = max(wait_arrives, acts + move_time(target - pos, vmax, amax)) + d  # WAIT's reply
        t += 2 * d  # POS
        pos = target
        t = frame_after(t)  # laser-off frame
        for _ in range(lasers):
            t += 2 * d  # laser on
            t = frame_after(t)
            t += 2 * d  # laser off
    return t + 2 * 2 * d - start  # lasers_off at the end


@pytest.mark.parametrize("delay", [0.0, 0.03])
def test_scan_device_time_is_what_the_model_predicts(delay: float) -> None:
    model = TimingModel(fps=30.0, latency_s=0.1, serial_delay_s=0.002,
                        table_speed_deg_s=200.0, table_accel_deg_s2=200.0)
    rig = create_rig(width=320, height=240, timing=model, noise=False)
    with rig:
        ctl = rig.controller
        if delay:  # a slow machine: rendering takes 30 ms more a frame
            render = rig.renderer.render

            def slow(*args, **kwargs):
                time.sleep(delay)
                return render(*args, **kwargs)
            rig.renderer.render = slow  # type: ignore[method-assign]
        start = rig.clock.now()
        result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=10, pacing="wait"))
        took = rig.clock.now() - start
        assert result.complete and len(result.cloud.points) > 100
        assert rig.camera.clock is rig.clock and isinstance(rig.clock, SimClock)
        expected = predicted_scan_time(rig.camera, start, 10, 2, model)
        assert took == pytest.approx(expected, abs=1e-9)
        # 30 frames, each waited for from the switch: at least exposure + latency each.
        assert took > 30 * (0.010 + 0.1)


def test_open_simulator_with_a_named_timing() -> None:
    rig = open_simulator(SimulatorOptions(width=64, height=48, timing="webcam30",
                                          projector=True))
    with rig:
        assert isinstance(rig.camera, TimedCamera) and rig.camera.clock is rig.clock
        assert rig.projector is not None and rig.projector.clock is rig.clock
        assert rig.firmware.settings["speed"] == 200.0
        assert "timed" in rig.describe()
        frame = rig.camera.capture(not_before=rig.clock.now())
        assert frame.timestamp >= 0.0
    with pytest.raises(InputError, match="simavr"):
        create_rig(width=64, height=48, timing="webcam30", firmware="simavr")


def test_discarded_frames_cost_device_time_but_no_rendering() -> None:
    renderer = StubRenderer()
    a = timed_camera(TimingModel(drop_rate=0.1), renderer=renderer)
    b = timed_camera(TimingModel(drop_rate=0.1))
    a.capture()
    a.discard(3)
    a.capture()
    for _ in range(5):
        b.capture()
    assert len(renderer.calls) == 2
    assert a.clock.now() == b.clock.now()
    assert a.timings[-1].sequence == b.timings[-1].sequence


def test_each_pattern_frame_shows_its_pattern() -> None:
    clock = SimClock()
    proj = SimProjector(ProjectorSpec(), clock=clock, refresh_hz=60.0, host_latency_s=1 / 60.0)
    renderer = StubRenderer()
    cam = timed_camera(TimingModel(jitter_s=0.001), clock=clock, renderer=renderer,
                       projector=proj)
    w, h = proj.size
    for value in range(1, 12):
        usable = proj.show(np.full((h, w), value, np.uint8))
        cam.capture(not_before=usable)
        assert renderer.patterns[-1].max() == value
