"""The web UI's calibration wizard (calibration.web) on the simulator: both kinds run to a
calibration file, a report and judged checks; the page's view_result messages; bad requests
named; the live board detector; a stop while waiting for the board."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

import scanner
from calibration.board import BoardSpec, Detection
from calibration.jobs import ViewResult
from calibration.routine import hold_view_text
from calibration.web import COVERAGE_GRID, MAX_CORNERS_SENT, Wizard
from scanner.pipeline.job import Started, Stopped

BOARD = "chessboard:9x6:15mm"
SPEC = BoardSpec.parse(BOARD)
SIM = scanner.SimulatorOptions(width=640, height=480, projector=True)
PNG = b"\x89PNG\r\n\x1a\n"


class Waiter:
    """A wait_for_board that records what it is asked and answers at once."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int, int, str, str]] = []

    def __call__(self, what: str, index: int, total: int, hint: str, text: str) -> None:
        self.calls.append((what, index, total, hint, text))


def _run(rig: scanner.Rig, request: dict[str, Any], out: Path,
         base: scanner.Calibration | None = None) -> tuple[Any, Waiter, list[dict], Any]:
    """Start the wizard, run its job here; the run, the waiter, the messages, the result."""
    wait = Waiter()
    run = Wizard().start(rig, request, base=base, wait_for_board=wait, out_dir=out)
    messages: list[dict] = []

    def listener(event: scanner.Event) -> None:
        msg = run.message(event)
        if msg is not None:
            messages.append(msg)

    run.job.subscribe(listener)
    return run, wait, messages, run.job.run()


@pytest.fixture(scope="module")
def rig():
    with scanner.open_rig(SIM) as r:
        yield r


def test_laser_wizard_calibrates_the_simulator(tmp_path: Path) -> None:
    # 5 views: at 640x480 the board detector misses the simulator's first pose.
    with scanner.open_rig(SIM) as rig:
        run, wait, messages, outcome = _run(rig, {"kind": "laser", "views": 5, "board": BOARD,
                                                  "origin_height_mm": None,
                                                  "auto_capture": True}, tmp_path / "cal")
        assert outcome is not None
        result = run.finish(outcome)
    cal = scanner.load_calibration(result.file)
    assert result.file == tmp_path / "cal" / "calibration.json"
    assert [las.name for las in cal.lasers] == ["left", "right"]
    assert result.report == tmp_path / "cal" / "calibration.png"
    assert result.report.read_bytes().startswith(PNG)
    names = [c["name"] for c in result.checks]
    assert names == ["camera reprojection", "turntable axis", "laser left plane",
                     "laser left outliers", "laser right plane", "laser right outliers"]
    for c in result.checks:
        assert c["pass"] is True, c
        assert c["limit"] > 0 and c["value"] <= c["limit"] and c["words"] and c["unit"]
    assert result.passed and result.notes == outcome.notes
    assert result.checks[0]["limit"] == 0.5 and "good (limit 0.5 px)" in result.checks[0]["words"]
    # Placements: every hand-held view, then the table once.
    assert [(w, i, n) for w, i, n, _, _ in wait.calls] == \
        [("hand-held", k, 5) for k in range(5)] + [("table", 0, 1)]
    assert all(text == hold_view_text(i, n, hint) for w, i, n, hint, text in wait.calls[:5])
    assert "mm above the table" in wait.calls[-1][4]
    # Messages: 5 camera views, 25 table angles; coverage grows with the views found.
    camera = [m for m in messages if m["phase"] == "camera"]
    table = [m for m in messages if m["phase"] == "table"]
    assert len(camera) == 5 and len(table) == 25 and len(messages) == 30
    assert sum(m["found"] for m in camera) >= 4 and all(m["found"] for m in table)
    sums = [sum(m["coverage"]["counts"]) for m in camera]
    assert sums == sorted(sums) and sums[-1] == 54 * sum(m["found"] for m in camera)
    assert all(sum(m["coverage"]["counts"]) == sums[-1] for m in table)
    for m in messages:
        assert m["type"] == "view_result" and m["total"] == 30
        assert (m["coverage"]["cols"], m["coverage"]["rows"]) == COVERAGE_GRID
        assert len(m["coverage"]["counts"]) == 48
        assert (len(m["corners"]) == 54) == m["found"] and (m["reason"] == "") == m["found"]
        assert all(0 <= u < 640 and 0 <= v < 480 for u, v in m["corners"])
    assert [m["done"] for m in messages] == list(range(1, 31))
    assert [round(m["angle_deg"]) for m in table] == list(range(-60, 61, 5))
    assert "angle_deg" not in camera[0] and "decoded_fraction" not in camera[0]


def test_projector_wizard_on_the_exact_calibration(tmp_path: Path) -> None:
    with scanner.open_rig(SIM) as rig:
        base = rig.exact_calibration()
        run, wait, messages, outcome = _run(rig, {"kind": "projector", "views": 4},
                                            tmp_path, base=base)
        result = run.finish(outcome)
    cal = scanner.load_calibration(result.file)
    assert cal.projector is not None
    assert np.allclose(cal.camera.matrix, base.camera.matrix)  # kept, not calibrated
    assert [las.name for las in cal.lasers] == [las.name for las in base.lasers]
    assert result.report == tmp_path / "projector.png"
    assert result.report.read_bytes().startswith(PNG)
    assert [c["name"] for c in result.checks] == ["projector reprojection",
                                                  "camera reprojection", "baseline"]
    assert result.passed and all(c["pass"] for c in result.checks)
    baseline = result.checks[2]
    assert abs(baseline["value"] - np.linalg.norm(base.projector.camera_to_projector.translation)
               ) < 1.0 and baseline["value"] >= baseline["limit"] > 0
    assert [(w, i, n) for w, i, n, _, _ in wait.calls] == [("hand-held", k, 4) for k in range(4)]
    assert [m["phase"] for m in messages] == ["projector"] * 4
    assert all(m["found"] and 0 < m["decoded_fraction"] < 1 for m in messages)
    assert [sum(m["coverage"]["counts"]) for m in messages] == [54, 108, 162, 216]


@pytest.mark.parametrize(("request_", "field"), [
    ({"views": 0}, "views"),
    ({"views": 65}, "views"),
    ({"views": 2}, "views"),
    ({"views": "8"}, "views"),
    ({"views": True}, "views"),
    ({"colour": "red"}, "colour"),
    ({"kind": "camera"}, "kind"),
    ({"board": "chessboard:9x9:15mm"}, "board"),
    ({"board": "checkers"}, "board"),
    ({"origin_height_mm": -1}, "origin_height_mm"),
    ({"origin_height_mm": "20"}, "origin_height_mm"),
])
def test_bad_requests_name_the_field(rig, tmp_path: Path, request_: dict, field: str) -> None:
    with pytest.raises(scanner.InputError, match=field):
        Wizard().start(rig, request_, base=None, wait_for_board=Waiter(), out_dir=tmp_path)


def test_what_the_rig_lacks_is_named(tmp_path: Path) -> None:
    with scanner.open_rig(scanner.SimulatorOptions(width=640, height=480)) as rig:
        with pytest.raises(scanner.InputError, match="projector"):
            Wizard().start(rig, {"kind": "projector"}, base=None, wait_for_board=Waiter(),
                           out_dir=tmp_path)

        class Hardware:  # like hardware: nobody moves the board but the person
            camera = rig.camera
            projector = None
            has_board = True

            def board_placer(self, *args: Any, **kwargs: Any) -> None:
                return None

        with pytest.raises(scanner.InputError, match="origin_height_mm: measure"):
            Wizard().start(Hardware(), {"kind": "laser"}, base=None,  # type: ignore[arg-type]
                           wait_for_board=Waiter(), out_dir=tmp_path)


def test_defaults_and_what_the_calibration_in_use_gives(rig, tmp_path: Path) -> None:
    run = Wizard().start(rig, {"kind": None, "views": None, "board": None,
                               "origin_height_mm": 21.5}, base=None, wait_for_board=Waiter(),
                         out_dir=tmp_path / "new")
    assert (tmp_path / "new").is_dir() and run.job.total == 8 + 25
    assert str(run.settings.board) == BOARD and run.settings.origin_height_mm == 21.5
    assert run.settings.lasers == (("left", 0), ("right", 1))
    exact = rig.exact_calibration()
    named = dataclasses.replace(exact, lasers=tuple(
        dataclasses.replace(las, name=f"laser{k}") for k, las in enumerate(exact.lasers)))
    run = Wizard().start(rig, {}, base=named, wait_for_board=Waiter(), out_dir=tmp_path)
    assert run.settings.lasers == tuple((las.name, las.output) for las in named.lasers)
    with scanner.open_rig(scanner.SimulatorOptions(width=320, height=240)) as small:
        other = small.exact_calibration()
    with pytest.raises(scanner.InputError, match="320x240"):
        Wizard().start(rig, {"kind": "projector"}, base=other, wait_for_board=Waiter(),
                       out_dir=tmp_path)


def test_detector_finds_the_placed_board_and_says_why_not(rig) -> None:
    with pytest.raises(scanner.InputError, match="board"):
        Wizard().detector("chessboard:nine")
    detect = Wizard().detector(BOARD)
    inner = rig.board_placer(SPEC, views=4)
    # Pose 1: the board detector (the capture's too) misses pose 0 at 640x480.
    inner.hold_view(1, 4, "")
    frame = rig.camera.capture(timeout=5.0).image
    seen = detect(frame)
    assert seen.found and seen.reason == ""
    assert seen.corners.shape == (SPEC.cols * SPEC.rows, 2)
    assert np.allclose(seen.corners, SPEC.detect(frame).image_points)
    # A large frame is searched downscaled; the corners come back in its pixels.
    big = cv2.resize(frame, (1280, 960), interpolation=cv2.INTER_LINEAR)
    seen_big = detect(big)
    assert seen_big.found
    assert np.max(np.abs(seen_big.corners - ((seen.corners + 0.5) * 2 - 0.5))) < 1.0
    for image in (np.zeros_like(frame), np.zeros((960, 1280, 3), np.uint8)):
        dark = detect(image)
        assert not dark.found and "dark" in dark.reason and dark.corners.shape == (0, 2)
    inner.take_away()
    nothing = detect(rig.camera.capture(timeout=5.0, not_before=time.monotonic()).image)
    assert not nothing.found and "no 9x6 chessboard found" in nothing.reason
    assert not detect(np.zeros((4, 4), np.float32)).found  # not an image: no raise


def test_view_result_thins_and_counts_once(rig, tmp_path: Path) -> None:
    run = Wizard().start(rig, {"views": 4}, base=None, wait_for_board=Waiter(), out_dir=tmp_path)
    assert run.message(Started(29)) is None
    u, v = np.meshgrid(np.linspace(0.04, 639.46, 25), np.linspace(0.04, 479.46, 20))
    pts = np.column_stack([u.ravel(), v.ravel()])
    det = Detection(np.arange(len(pts)), pts, np.zeros((len(pts), 3)), required=len(pts))
    event = ViewResult(1, 29, 1.0, None, "camera", index=0, detection=det)
    first, again = run.message(event), run.message(event)
    assert len(first["corners"]) <= MAX_CORNERS_SENT
    assert all(round(x, 1) == x for p in first["corners"] for x in p)
    assert sum(again["coverage"]["counts"]) == len(pts)  # the same view counts once
    assert min(again["coverage"]["counts"]) > 0


def test_a_stop_while_waiting_for_the_board_ends_with_no_result(rig, tmp_path: Path) -> None:
    def walked_away(what: str, index: int, total: int, hint: str, text: str) -> None:
        raise scanner.JobStopped("stopped from the page")

    run = Wizard().start(rig, {"kind": "laser", "views": 4}, base=None,
                         wait_for_board=walked_away, out_dir=tmp_path)
    events: list = []
    run.job.subscribe(events.append)
    assert run.job.run() is None
    assert any(isinstance(e, Stopped) for e in events)
    assert not any(run.message(e) for e in events)
    assert not any(rig.firmware.state_at().lasers)
