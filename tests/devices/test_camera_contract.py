"""One contract for the camera device kind, run against every backend.

``camera`` is parametrised over:

``sim``
    the simulated camera (:class:`sim.camera.SimCamera`) on a small rendered rig;
``v4l2``
    the V4L2 backend (:class:`scanner.devices.v4l2.V4L2Camera`) on the device in
    ``$TRISCAN_V4L2_DEVICE`` (the ``vivid`` virtual camera inside the qemu guest
    that ``tests/devices/test_vivid.py`` boots) or given with ``--hardware-camera DEVICE``.

Without a device there is no ``v4l2`` parameter on this run (the host run
reaches V4L2 through ``tests/devices/test_vivid.py``).  The tests at the end marked
``real camera`` need what vivid lacks (MJPG, exposure, white balance): they
run with ``--hardware-camera`` and are skipped otherwise, counted as skipped.
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from scanner.devices.camera import Camera, Control
from scanner.devices.v4l2 import DECODABLE, V4L2Camera
from scanner.errors import (
    CameraBusy,
    CameraControlMissing,
    CameraError,
    CameraFormatUnavailable,
    CameraFrameTimeout,
    CameraGone,
    CameraNotFound,
    CameraPermission,
    NotACaptureDevice,
)


def _device(config: pytest.Config) -> str | None:
    return config.getoption("hardware_camera") or os.environ.get("TRISCAN_V4L2_DEVICE") or None


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "backend" in metafunc.fixturenames:
        params = ["sim"] + (["v4l2"] if _device(metafunc.config) else [])
        metafunc.parametrize("backend", params)


@pytest.fixture(scope="module")
def sim_scene() -> Iterator[object]:
    """A small rendered rig shared by the module's simulated cameras."""
    from sim.backend import create_rig

    rig = create_rig(width=320, height=240, noise=False)
    yield rig
    rig.close()


V4L2_SIZE = (640, 360)  # a size vivid's webcam input and most webcams offer


def _open_v4l2(config: pytest.Config, *, stamps: str = "start", **kwargs: object) -> V4L2Camera:
    """The device under test; vivid at 640x360, 25 fps, stamping like a UVC webcam.

    ``stamps="start"`` switches vivid to start-of-exposure timestamps, as uvcvideo
    gives; ``"end"`` keeps vivid's end-of-frame ones.
    """
    dev = _device(config)
    assert dev is not None
    vivid = bool(os.environ.get("TRISCAN_V4L2_DEVICE"))
    if vivid:
        kwargs.setdefault("size", V4L2_SIZE)
        kwargs.setdefault("fps", 25)
    cam = V4L2Camera(dev, **kwargs)  # type: ignore[arg-type]
    if vivid and "timestamp_source" in cam.controls():
        cam.set_controls({"timestamp_source": 1 if stamps == "start" else 0})
    return cam


@pytest.fixture
def camera(backend: str, request: pytest.FixtureRequest) -> Iterator[Camera]:
    """A fresh open camera of each backend, closed after the test."""
    if backend == "sim":
        from sim.camera import SimCamera

        scene = request.getfixturevalue("sim_scene")
        cam: Camera = SimCamera(scene.renderer, scene.firmware)
    else:
        cam = _open_v4l2(request.config, pixel_format="auto", buffers=4)
    try:
        yield cam
    finally:
        cam.close()


def _numeric_control(cam: Camera, prefer: str = "brightness") -> Control:
    ctls = cam.controls()
    if prefer in ctls and ctls[prefer].writable and not ctls[prefer].inactive:
        return ctls[prefer]
    for c in ctls.values():
        if c.kind == "integer" and c.writable and not c.inactive and c.maximum > c.minimum:
            return c
    raise AssertionError(f"camera {cam.name} has no writable integer control: {sorted(ctls)}")


def _grey_mean(frame_image: np.ndarray) -> float:
    return float(cv2.cvtColor(frame_image, cv2.COLOR_BGR2GRAY).mean())


class TestCameraContract:
    """What every camera backend promises the scan loop and the calibration routine."""

    def test_frames_are_bgr_of_the_camera_size(self, camera: Camera) -> None:
        frame = camera.capture(timeout=5.0)
        w, h = camera.size
        assert frame.image.shape == (h, w, 3)
        assert frame.image.dtype == np.uint8
        assert frame.image.std() > 1.0, "a constant frame: nothing is being captured"

    def test_timestamps_are_exposure_starts_on_the_monotonic_clock(self, camera: Camera) -> None:
        before = time.monotonic()
        frames = [camera.capture(timeout=5.0, not_before=before) for _ in range(4)]
        after = time.monotonic()
        stamps = [f.timestamp for f in frames]
        assert all(before <= s <= after for s in stamps), (before, stamps, after)
        assert all(b > a for a, b in itertools.pairwise(stamps)), stamps
        assert [f.index for f in frames] == list(range(frames[0].index, frames[0].index + 4))

    def test_no_frame_exposed_before_a_change_is_returned(self, camera: Camera) -> None:
        camera.capture(timeout=5.0)
        time.sleep(0.4)  # let the driver's queue fill with frames that predate the change
        for _ in range(3):
            change = time.monotonic()
            frame = camera.capture(timeout=5.0, not_before=change)
            assert frame.timestamp >= change

    def test_a_control_change_is_read_back_and_seen_in_fresh_frames(self, camera: Camera) -> None:
        ctl = _numeric_control(camera)
        low = ctl.minimum + (ctl.maximum - ctl.minimum) // 5
        high = ctl.maximum - (ctl.maximum - ctl.minimum) // 5
        if ctl.step > 1:
            low -= (low - ctl.minimum) % ctl.step
            high -= (high - ctl.minimum) % ctl.step
        try:
            assert camera.set_controls({ctl.name: low}) == {ctl.name: low}
            assert camera.controls()[ctl.name].value == low
            dark = _grey_mean(camera.capture(timeout=5.0).image)
            changed = time.monotonic()
            assert camera.set_controls({ctl.name: high}) == {ctl.name: high}
            # No not_before: the control change alone makes earlier frames stale.
            frame = camera.capture(timeout=5.0)
            assert frame.timestamp >= changed
            bright = _grey_mean(frame.image)
            assert bright > dark + 5.0, (ctl.name, low, dark, high, bright)
        finally:
            camera.set_controls({ctl.name: ctl.default})

    def test_a_menu_control_takes_its_label(self, camera: Camera) -> None:
        menus = [c for c in camera.controls().values()
                 if c.kind == "menu" and c.writable and len(c.menu) >= 2]
        assert menus, f"camera {camera.name} has no menu control"
        ctl = menus[0]
        target, label = next((k, v) for k, v in ctl.menu.items() if k != ctl.value)
        try:
            assert camera.set_controls({ctl.name: label}) == {ctl.name: target}
            assert camera.controls()[ctl.name].value == target
        finally:
            camera.set_controls({ctl.name: ctl.value})

    def test_a_control_the_camera_lacks_is_named(self, camera: Camera) -> None:
        ctl = _numeric_control(camera)
        with pytest.raises(CameraControlMissing, match=r"has no control 'no_such_knob' "
                                                      r"\(it has: .*" + ctl.name) as info:
            camera.set_controls({"no_such_knob": 1})
        assert "\n" not in str(info.value) and camera.name in str(info.value)

    def test_a_value_out_of_range_says_the_range(self, camera: Camera) -> None:
        ctl = _numeric_control(camera)
        with pytest.raises(CameraControlMissing, match=f"{ctl.name} must be {ctl.minimum} to "
                                                       f"{ctl.maximum}.*got {ctl.maximum + 1}"):
            camera.set_controls({ctl.name: ctl.maximum + 1})
        assert camera.controls()[ctl.name].value == ctl.value

    def test_a_wait_past_the_deadline_is_an_error_naming_the_camera(self, camera: Camera) -> None:
        start = time.monotonic()
        with pytest.raises(CameraFrameTimeout,
                           match=f"camera {camera.name} .*no fresh frame within"):
            camera.capture(timeout=0.5, not_before=time.monotonic() + 60.0)
        assert time.monotonic() - start < 3.0

    def test_formats_include_the_one_delivered(self, camera: Camera) -> None:
        fmts = camera.formats()
        assert fmts
        assert any(camera.size in f.sizes for f in fmts), (camera.size, fmts)

    def test_closed_camera_refuses_everything(self, camera: Camera) -> None:
        camera.capture(timeout=5.0)
        camera.close()
        camera.close()
        assert camera.closed
        with pytest.raises(CameraError, match="closed"):
            camera.capture(timeout=1.0)
        with pytest.raises(CameraError, match="closed"):
            camera.controls()


# ----------------------------------------------------------------- V4L2 only

# Deselected by conftest.py without a device: on the host these run inside the vivid guest.
v4l2 = pytest.mark.v4l2


def test_missing_or_wrong_device_is_a_one_line_error(tmp_path) -> None:
    with pytest.raises(CameraNotFound, match="/dev/video97: no such device"):
        V4L2Camera("/dev/video97")
    with pytest.raises(NotACaptureDevice, match="/dev/null is not a V4L2 device"):
        V4L2Camera("/dev/null")
    with pytest.raises(CameraError, match="buffers must be 2 to 32"):
        V4L2Camera("/dev/null", buffers=1)


def test_a_node_without_permission_is_camera_permission(tmp_path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from linuxpy.video import device as linuxpy_device

    node = str(tmp_path / "video42")

    class Refused:  # linuxpy's Device as open() finds a node outside the video group
        def __init__(self, path: str, **kwargs: object) -> None:
            pass

        def open(self) -> None:
            raise PermissionError(13, "Permission denied", node)

    monkeypatch.setattr(linuxpy_device, "Device", Refused)
    with pytest.raises(CameraPermission, match=f"camera {node}: permission denied") as info:
        V4L2Camera(node)
    assert "\n" not in str(info.value)


def test_the_sim_camera_unplugged_is_camera_gone(sim_scene) -> None:
    """The same fault as ``test_v4l2_disconnect_ends_captures_with_a_named_error``, simulated."""
    from sim.camera import SimCamera

    with SimCamera(sim_scene.renderer, sim_scene.firmware, disconnect_after=1) as cam:
        cam.capture(timeout=5.0)
        with pytest.raises(CameraGone, match="camera sim disconnected"):
            cam.capture(timeout=2.0)
        with pytest.raises(CameraGone, match="camera sim disconnected"):
            cam.set_controls({"gain": 1})


def test_the_sim_camera_dropping_a_frame_is_a_frame_timeout(sim_scene) -> None:
    from sim.camera import SimCamera

    with SimCamera(sim_scene.renderer, sim_scene.firmware, drop_every=1) as cam, \
            pytest.raises(CameraFrameTimeout, match=r"camera sim delivered no frame within 0\.2"):
        cam.capture(timeout=0.2)


@v4l2
def test_v4l2_stale_frames_really_exist_and_are_dropped(request: pytest.FixtureRequest) -> None:
    """The driver's queue holds frames from before a change; the timestamp rule drops them."""
    with _open_v4l2(request.config, buffers=4) as cam:
        cam.capture(timeout=5.0)
        time.sleep(0.6)
        change = time.monotonic()
        _, raw_stamp = cam._capture(5.0, None)  # what a "grab the next frame" camera would use
        assert raw_stamp < change - 0.05, "no stale frame was queued: the rule is untested"
        assert cam.capture(timeout=5.0, not_before=change).timestamp >= change


@v4l2
def test_v4l2_end_of_frame_stamps_are_moved_to_the_exposure_start(
        request: pytest.FixtureRequest) -> None:
    """A driver stamping the end of the frame: the exposure (here one frame period) is taken
    off, so a frame asked for after a change never started before it."""
    with _open_v4l2(request.config, stamps="end") as cam:
        if os.environ.get("TRISCAN_V4L2_DEVICE"):
            assert cam.controls()["timestamp_source"].value == 0
        period = cam.exposure_s
        assert period is not None and 0.0 < period <= 1.0
        for _ in range(3):
            change = time.monotonic()
            frame = cam.capture(timeout=5.0, not_before=change)
            assert change <= frame.timestamp <= time.monotonic() + period


@v4l2
def test_v4l2_every_raw_format_decodes_to_the_same_picture(request: pytest.FixtureRequest) -> None:
    """Each decodable format gives the same bars (channel order, stride and chroma right)."""
    with _open_v4l2(request.config) as cam:
        offered = {f.fourcc: f for f in cam.formats()}
    usable = [c for c in DECODABLE if c in offered and c != "MJPG"
              and any(s == V4L2_SIZE for s in offered[c].sizes)]
    assert len(usable) >= 2, f"need two raw formats at {V4L2_SIZE}: {sorted(offered)}"
    bands = {}
    for fourcc in usable:
        with _open_v4l2(request.config, pixel_format=fourcc, size=V4L2_SIZE) as cam:
            assert cam.pixel_format == fourcc
            img = cam.capture(timeout=5.0).image
        h, w = img.shape[:2]
        mid = img[h // 4: h // 2]  # vivid's bars; below them text moves
        cols = np.array_split(np.arange(w), 8)
        bands[fourcc] = np.array([np.median(mid[:, c].reshape(-1, 3), axis=0) for c in cols])
    colour = [c for c in usable if c != "GREY"]
    ref = bands[colour[0]]
    assert np.ptp(ref) > 100, "the reference frame has no bars"
    for fourcc in colour[1:]:
        assert np.abs(bands[fourcc] - ref).max() < 40, (fourcc, bands[fourcc], ref)
    if "GREY" in bands:
        luma = ref @ np.array([0.114, 0.587, 0.299])
        assert np.abs(bands["GREY"][:, 0] - luma).max() < 40


@v4l2
def test_v4l2_refuses_what_the_camera_does_not_offer(request: pytest.FixtureRequest) -> None:
    with _open_v4l2(request.config) as cam:
        offered = {f.fourcc for f in cam.formats()}
    missing = next(c for c in ("MJPG", "YUYV", "GREY") if c not in offered)
    with pytest.raises(CameraFormatUnavailable,
                       match=f"does not offer {missing} \\(it offers") as info:
        _open_v4l2(request.config, pixel_format=missing)
    assert info.value.pixel_format == missing and set(info.value.offered or {}) == offered
    with pytest.raises(CameraFormatUnavailable,
                       match=r"delivers \w+ \d+x\d+ when asked for \w+ 1001x999") as info:
        _open_v4l2(request.config, size=(1001, 999))
    assert info.value.size == (1001, 999) and info.value.pixel_format in offered


@v4l2
def test_v4l2_device_is_in_use_by_another_program(request: pytest.FixtureRequest) -> None:
    with _open_v4l2(request.config), pytest.raises(CameraBusy,
                                                   match="in use by another program") as info:
        _open_v4l2(request.config)
    assert "\n" not in str(info.value) and "fuser -v" in str(info.value)


@v4l2
def test_v4l2_buffers_and_inactive_controls(request: pytest.FixtureRequest) -> None:
    with _open_v4l2(request.config, buffers=3) as cam:
        assert cam.buffers >= 3
        ctls = cam.controls()
        assert all(isinstance(c, Control) for c in ctls.values())
        lines = [c.describe() for c in ctls.values()]
        assert all(c.name in line for c, line in zip(ctls.values(), lines, strict=True))
        if "gain_automatic" in ctls and "gain" in ctls:
            # Asking for a manual gain switches automatic gain off first, and says so by value.
            cam.set_controls({"gain_automatic": 1})
            got = cam.set_controls({"gain": ctls["gain"].minimum + 1})
            assert got == {"gain_automatic": 0, "gain": ctls["gain"].minimum + 1}


@v4l2
def test_v4l2_disconnect_ends_captures_with_a_named_error(request: pytest.FixtureRequest) -> None:
    """vivid's Disconnect button unplugs the device as a USB camera would (run last)."""
    with _open_v4l2(request.config) as cam:
        ctls = cam.controls()
        if "disconnect" not in ctls:
            pytest.fail(f"vivid has no disconnect control here: {sorted(ctls)}")
        cam.capture(timeout=5.0)
        start = time.monotonic()
        with pytest.raises(CameraGone, match="disconnected"):
            cam.set_controls({"disconnect": 1})  # reading the controls back may already fail
            for _ in range(100):
                cam.capture(timeout=2.0)
        with pytest.raises(CameraGone, match="disconnected"):
            cam.capture(timeout=2.0)
        assert time.monotonic() - start < 5.0


# ------------------------------------------------------- real camera (--hardware-camera)

real_camera = pytest.mark.skipif("not config.getoption('hardware_camera')",
                                 reason="needs a real webcam: pytest --hardware-camera /dev/videoN")


@real_camera
def test_real_camera_delivers_mjpg_at_its_largest_size(request: pytest.FixtureRequest) -> None:
    dev = request.config.getoption("hardware_camera")
    with V4L2Camera(dev) as probe:
        offered = {f.fourcc: f for f in probe.formats()}
    assert "MJPG" in offered, f"{dev} offers no MJPG: {sorted(offered)}"
    size = offered["MJPG"].sizes[0]
    with V4L2Camera(dev, pixel_format="MJPG", size=size) as cam:
        frames = [cam.capture(timeout=5.0) for _ in range(5)]
    assert all(f.image.shape[:2] == (size[1], size[0]) for f in frames)


@real_camera
def test_real_camera_exposure_is_kept_and_changes_the_picture(
        request: pytest.FixtureRequest) -> None:
    with V4L2Camera(request.config.getoption("hardware_camera")) as cam:
        ctl = cam.controls().get("exposure_time_absolute")
        assert ctl is not None, "the camera has no exposure_time_absolute control"
        short = max(ctl.minimum, 20)
        long_ = min(ctl.maximum, short * 8)
        got = cam.set_controls({"exposure": short})
        assert got["exposure_time_absolute"] == short
        assert got.get("auto_exposure", 1) == 1  # manual mode, switched if it was automatic
        assert cam.exposure_s == pytest.approx(short * 1e-4)
        dark = _grey_mean(cam.capture(timeout=5.0).image)
        cam.set_controls({"exposure": long_})
        bright = _grey_mean(cam.capture(timeout=5.0).image)
        assert bright > dark + 5.0


@real_camera
def test_real_camera_white_balance_is_kept(request: pytest.FixtureRequest) -> None:
    with V4L2Camera(request.config.getoption("hardware_camera")) as cam:
        ctl = cam.controls().get("white_balance_temperature")
        assert ctl is not None, "the camera has no white_balance_temperature control"
        value = ctl.minimum + ((ctl.maximum - ctl.minimum) // 2) // ctl.step * ctl.step
        got = cam.set_controls({"white_balance": value})
        assert got["white_balance_temperature"] == value
        assert cam.controls()["white_balance_temperature"].value == value
