"""Scans paced to the camera's frame clock (scanner/pipeline/pacing.py) on the timed simulator.

The freshness rule is checked against what the virtual firmware really did
(its event log): every frame a scan used was exposed entirely while the table
stood still and while exactly the lasers it should show were on, over a sweep
of latency, jitter and dropped frames.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from scanner.devices.camera import Frame
from scanner.errors import CameraError, CameraFrameTimeout, InputError, StorageError
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from scanner.pipeline.pacing import FrameClock, PacedCapture, Shot, StepWorker, can_pace
from sim.backend import create_rig
from sim.timing import TimingModel
from sim.truth import surface_distances

SIZE = {"width": 160, "height": 120}


def timed(**kw: float) -> TimingModel:
    base = {"fps": 30.0, "latency_s": 0.1, "jitter_s": 0.001, "drop_rate": 0.0,
            "table_speed_deg_s": 200.0, "table_accel_deg_s2": 200.0}
    base.update(kw)
    return TimingModel(**base)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- frame clock


def test_frame_clock_learns_period_and_phase_through_gaps_and_jitter() -> None:
    rng = np.random.default_rng(4)
    period, phase = 1 / 30, 12.3456
    # a few frames in a row (as PacedCapture.start reads them), then many missing between
    k = np.concatenate([np.arange(4), np.sort(rng.choice(np.arange(4, 200), 60, replace=False))])
    stamps = phase + k * period + rng.normal(0, 0.0005, len(k))
    fc = FrameClock()  # period not told: learned
    for t in stamps:
        fc.observe(float(t))
    assert fc.ready
    assert fc.period_s == pytest.approx(period, rel=2e-3)
    assert 0.0002 < fc.jitter_s < 0.001
    t = float(stamps[-1]) + 0.2
    nxt = fc.next_start(t)
    assert t <= nxt < t + period + 1e-9
    assert abs((nxt - phase) / period - round((nxt - phase) / period)) < 0.03


def test_frame_clock_with_a_nominal_period_needs_one_frame() -> None:
    fc = FrameClock(0.04)
    assert not fc.ready
    with pytest.raises(RuntimeError):
        fc.next_start(0.0)
    fc.observe(1.0)
    assert fc.next_start(1.0) == pytest.approx(1.0)
    assert fc.next_start(1.001) == pytest.approx(1.04)
    with pytest.raises(ValueError):
        FrameClock(0.0)


# ---------------------------------------------------------------------- freshness


def check_against_events(rig, used: list[tuple[str, Frame, tuple[bool, ...]]],
                         exposure: float) -> int:
    """Every used frame's exposure interval against the firmware's event log; returns how
    many were checked (raises AssertionError on the first violation)."""
    events = list(rig.firmware.events)
    moves = [(a, b) for kind, a, b, _ in events if kind == "move"]
    switches = [(t, v) for kind, t, _, v in events if kind == "lasers"]
    count = len(rig.firmware.state_at(0.0).lasers)
    for name, frame, expected in used:
        a, b = frame.timestamp, frame.timestamp + exposure
        for m0, m1 in moves:
            assert not (m0 < b and m1 > a), f"{name} frame at {a:.4f} s exposed during a move"
        state = (False,) * count
        for t, outputs in switches:
            assert not (a <= t <= b), f"{name} frame at {a:.4f} s exposed across a switch"
            if t < a:
                state = tuple(outputs[:count])
        assert state == expected, f"{name} frame at {a:.4f} s shows lasers {state}"
    return len(used)


def frames_used() -> tuple[list[tuple[str, Frame, tuple[bool, ...]]], object]:
    """A list and the frame hook that fills it: (shot, frame, lasers it must show)."""
    used: list[tuple[str, Frame, tuple[bool, ...]]] = []

    def hook(step, angle, off, frames):
        used.append(("off", off, (False, False)))
        for las, frame in frames:
            used.append((las.name, frame, tuple(i == las.output for i in range(2))))
    return used, hook


@pytest.mark.parametrize(("latency", "jitter", "drops", "exposure"), [
    (0.0, 0.0, 0.0, None), (0.1, 0.001, 0.0, None), (0.25, 0.004, 0.0, None),
    (0.1, 0.002, 0.08, None), (0.18, 0.0, 0.1, None), (0.1, 0.001, 0.0, 0.031),
    (0.12, 0.002, 0.02, 0.024)])
def test_every_used_frame_was_exposed_in_its_state(latency: float, jitter: float,
                                                   drops: float,
                                                   exposure: float | None) -> None:
    model = timed(latency_s=latency, jitter_s=jitter, drop_rate=drops, exposure_s=exposure)
    rig = create_rig(timing=model, noise=False, seed=2, **SIZE)
    used, hook = frames_used()

    with rig:
        settings = ScanSettings(steps=12, pacing="stream")
        result = run_scan(rig.controller, rig.camera, rig.ground_truth, settings,
                          frame_hook=hook)
        assert result.complete, result.stopped_by
        assert check_against_events(rig, used, rig.camera.frame_exposure_s) == 36
        # The dropped frames were replaced by taking their steps again.
        assert rig.camera.lost > 0 or drops == 0
        assert sorted(set(np.unique(result.cloud.step))) == list(range(12))
        assert rig.firmware.state_at().lasers == (False, False)


def test_paced_scan_is_as_accurate_as_waiting_and_much_faster() -> None:
    figures = {}
    for pacing in ("wait", "stream"):
        rig = create_rig(timing=timed(drop_rate=0.01), seed=5, width=320, height=240)
        with rig:
            t0 = rig.clock.now()
            result = run_scan(rig.controller, rig.camera, rig.ground_truth,
                              ScanSettings(steps=16, pacing=pacing))
            took = rig.clock.now() - t0
            assert result.complete
            d = surface_distances(rig.obj, result.cloud.points)
            figures[pacing] = (took, len(d), float(np.sqrt(np.mean(d ** 2))))
    (t_wait, n_wait, rms_wait), (t_stream, n_stream, rms_stream) = (figures["wait"],
                                                                    figures["stream"])
    assert abs(n_stream - n_wait) <= 0.02 * n_wait
    assert rms_stream == pytest.approx(rms_wait, rel=0.1)
    assert t_stream < 0.75 * t_wait


def test_texture_frames_are_paced_too() -> None:
    rig = create_rig(timing=timed(), noise=False, seed=1, **SIZE)
    with rig:
        settings = ScanSettings(steps=6, pacing="stream", lasers=("left",),
                                laser_controls={"exposure": 100},
                                texture_controls={"exposure": 250})
        t0 = rig.clock.now()
        result = run_scan(rig.controller, rig.camera, rig.ground_truth, settings)
        assert result.complete
        # camera-bound: 3 frames a step and a 60-degree move (a triangle at 200 deg/s^2)
        assert rig.clock.now() - t0 < 1.15 * 6 * (3 / 30 + 2 * math.sqrt(60 / 200))
        # the colour frames had the long exposure: brighter colours than the laser-off frame
        with create_rig(timing=timed(), noise=False, seed=1, **SIZE) as plain:
            ref = run_scan(plain.controller, plain.camera, plain.ground_truth,
                           ScanSettings(steps=6, pacing="stream", lasers=("left",)))
        assert result.cloud.colors.mean() > 1.5 * ref.cloud.colors.mean()
        assert rig.camera.controls()["exposure_time_absolute"].value == 100


# ---------------------------------------------------------------------- errors


def test_a_camera_that_stops_ends_the_scan_with_lasers_off() -> None:
    rig = create_rig(timing=timed(), noise=False, **SIZE)
    with rig:
        cam = rig.camera
        cam.disconnect_after = 20
        result = run_scan(rig.controller, cam, rig.ground_truth,
                          ScanSettings(steps=12, pacing="stream"))
        assert not result.complete and result.error is not None
        assert "camera" in result.stopped_by
        assert 0 < result.steps_done < 12
        assert rig.firmware.state_at().lasers == (False, False)


def test_a_failing_session_write_stops_the_scan_and_keeps_the_steps_before() -> None:
    class Sink:
        keep_frames = False

        def __init__(self) -> None:
            self.done: set[int] = set()
            self.steps: list[int] = []

        def record(self, step, data, frames) -> None:
            if len(self.steps) == 4:
                raise StorageError("disk full writing step 4")
            self.steps.append(step)

    rig = create_rig(timing=timed(), noise=False, **SIZE)
    sink = Sink()
    with rig:
        result = run_scan(rig.controller, rig.camera, rig.ground_truth,
                          ScanSettings(steps=12, pacing="stream"), sink=sink)
    assert isinstance(result.error, StorageError) and "disk full" in result.stopped_by
    assert sink.steps == [0, 1, 2, 3] and result.steps_done == 4
    assert set(np.unique(result.cloud.step)) == {0, 1, 2, 3}
    assert rig.firmware.state_at().lasers == (False, False)


def test_stream_pacing_needs_a_streaming_camera() -> None:
    rig = create_rig(noise=False, **SIZE)  # untimed: frames made on request
    with rig:
        assert not can_pace(rig.camera, rig.controller)
        with pytest.raises(InputError, match="streaming camera"):
            run_scan(rig.controller, rig.camera, rig.ground_truth,
                     ScanSettings(steps=2, pacing="stream"))
        auto = run_scan(rig.controller, rig.camera, rig.ground_truth, ScanSettings(steps=2))
        assert auto.complete  # "auto" waits for each frame instead
    with pytest.raises(InputError, match="pacing"):
        ScanSettings(pacing="fast")


def test_paced_capture_times_out_when_frames_stop() -> None:
    rig = create_rig(timing=timed(), noise=False, **SIZE)
    with rig:
        cap = PacedCapture(rig.camera, timeout_s=0.5)
        cap.start()
        rig.camera.disconnect_after = rig.camera._count  # the fault knob: gone from now
        with pytest.raises(CameraError, match="camera"):
            cap.take("s", [Shot("off", rig.clock.now, 0.01)])
            cap.flush()


def test_start_needs_a_stream() -> None:
    rig = create_rig(timing=timed(fps=0.5), noise=False, **SIZE)
    with rig:
        with pytest.raises(CameraFrameTimeout, match="stream"):
            PacedCapture(rig.camera, timeout_s=1.0).start()


# ---------------------------------------------------------------------- worker


def test_worker_keeps_order_bounds_its_queue_and_hands_errors_over() -> None:
    seen: list[int] = []
    gate = threading.Event()

    def work(item: int) -> None:
        gate.wait(5)
        if item == 7:
            raise StorageError("step 7: disk full")
        seen.append(item)

    worker: StepWorker[int] = StepWorker(work, depth=2)
    t0 = time.perf_counter()
    threading.Timer(0.3, gate.set).start()
    for i in range(5):
        worker.put(i)  # blocks once 2 wait: the producer is held back
    assert time.perf_counter() - t0 > 0.25
    assert worker.most_waiting <= 2
    worker.close()
    assert seen == [0, 1, 2, 3, 4]

    failing: StepWorker[int] = StepWorker(work, depth=1)
    with pytest.raises(StorageError, match="step 7"):
        for i in range(6, 100):
            failing.put(i)
            time.sleep(0.01)
    with pytest.raises(StorageError):
        failing.close()
    assert not math.isnan(worker.done) and worker.done == 5


def test_a_camera_off_its_stated_frame_rate_still_gets_fresh_frames(caplog) -> None:
    rig = create_rig(timing=timed(jitter_s=0.003), noise=False, seed=3, **SIZE)
    used, hook = frames_used()

    with rig:
        rig.camera._frame_period_s = lambda: 1 / 45  # says 45 frames/s, runs at 30
        result = run_scan(rig.controller, rig.camera, rig.ground_truth,
                          ScanSettings(steps=12, pacing="stream"), frame_hook=hook)
        assert result.complete, result.stopped_by
        assert check_against_events(rig, used, rig.camera.frame_exposure_s) == 36
    assert "misses its frame clock" in caplog.text


def test_structured_light_is_paced_to_frames_and_refreshes() -> None:
    import dataclasses

    from scanner.io.calibration_file import ProjectorCalibration
    from scanner.pipeline.structured_scan import StructuredSettings, run_structured_scan

    figures = {}
    for pacing in ("wait", "stream"):
        rig = create_rig(object="vase", seed=22, projector=True, width=320, height=240,
                         timing=timed(jitter_s=0.001), noise=False)
        with rig:
            model, cam_to_proj = rig.rig.projector_truth()
            cal = dataclasses.replace(rig.ground_truth,
                                      projector=ProjectorCalibration(model, cam_to_proj, 0.0))
            t0 = rig.clock.now()
            res = run_structured_scan(rig.controller, rig.camera, rig.projector, cal,
                                      StructuredSettings(steps=3, patterns="gray",
                                                         pacing=pacing))
            took = rig.clock.now() - t0
            assert res.complete, res.stopped_by
            d = surface_distances(rig.obj, res.cloud.points)
            figures[pacing] = (took, len(d), float(np.median(d)))
    (t_wait, n_wait, med_wait), (t_stream, n_stream, med_stream) = (figures["wait"],
                                                                    figures["stream"])
    assert abs(n_stream - n_wait) <= 0.01 * n_wait
    assert med_stream == pytest.approx(med_wait, rel=0.1, abs=0.01)
    assert t_stream < 0.6 * t_wait


def test_paced_structured_steps_decode_as_the_frames_come_and_equal_a_batch_decode() -> None:
    import dataclasses

    from scanner.io.calibration_file import ProjectorCalibration
    from scanner.pipeline.structured_scan import (
        StructuredSettings,
        decode_step,
        run_structured_scan,
    )
    from scanner.processing.structured import PhaseGraySpec

    class Sink:
        keep_frames = True

        def __init__(self) -> None:
            self.done: set[int] = set()
            self.steps: dict[int, tuple[dict, dict]] = {}

        def record(self, step, data, frames) -> None:
            self.steps[step] = (data, frames)

    rig = create_rig(object="vase", seed=4, projector=True, width=160, height=120,
                     timing=timed(drop_rate=0.02), noise=False)
    sink = Sink()
    with rig:
        model, cam_to_proj = rig.rig.projector_truth()
        cal = dataclasses.replace(rig.ground_truth,
                                  projector=ProjectorCalibration(model, cam_to_proj, 0.0))
        res = run_structured_scan(rig.controller, rig.camera, rig.projector, cal,
                                  StructuredSettings(steps=2, pacing="stream"), sink=sink)
        assert res.complete, res.stopped_by
        spec = PhaseGraySpec(*rig.projector.size)
    assert sorted(sink.steps) == [0, 1]
    for data, frames in sink.steps.values():
        assert len(frames) == spec.n_images
        again = decode_step([frames[f"pattern_{k:02d}"] for k in range(spec.n_images)],
                            data["colour"], spec, float(data["angle"]))
        for name in ("proj_x", "proj_y", "mask"):
            np.testing.assert_array_equal(data[name], again[name], err_msg=name)
        assert data["mask"].mean() > 0.05
