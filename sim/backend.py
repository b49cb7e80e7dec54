"""The simulator as a scanner backend: virtual firmware, serial transport, camera.

``scanner`` finds this through the ``triscan.backends`` entry point and uses
it exactly like real hardware: a serial port object for the controller and a
:class:`~scanner.devices.camera.Camera`.  The ground-truth calibration and mesh are
exposed for tests and benchmarks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from calibration.board import BoardSpec
from scanner.devices.clock import MONOTONIC, Clock
from scanner.devices.controller import Controller
from scanner.devices.rig import Rig, SimulatorOptions
from scanner.errors import InputError
from scanner.io.calibration_file import Calibration, ProjectorCalibration
from scanner.processing.geometry import Plane, rotation_z
from sim.board import SimBoardPlacer
from sim.camera import SimCamera
from sim.clock import SimClock
from sim.firmware import VirtualFirmware
from sim.materials import material as material_preset
from sim.objects import SimObject, load_object, parse_pose, turn_object
from sim.projector import SimProjector, default_projector
from sim.realism import apply_realism
from sim.render import Renderer
from sim.rig import Rig as SimGeometry
from sim.rig import default_rig
from sim.simavr import SimavrBoard
from sim.timed_camera import TimedCamera
from sim.timing import TimingModel, timing_model
from sim.transport import VirtualSerial

__all__ = ["SimRig", "create_rig", "open_simulator"]


class SimRig(Rig):
    """A complete simulated scanner, behind the same :class:`~scanner.devices.rig.Rig`
    contract as real hardware.

    Attributes
    ----------
    port : VirtualSerial or str
        Open serial port to the virtual firmware, or the pty path of the real
        firmware under simavr (:attr:`controller` talks to it).
    firmware : VirtualFirmware or SimavrBoard
        The board whose state the camera shows (fault knobs live on VirtualFirmware).
    rig : sim.rig.Rig
        Exact geometry and optics.
    obj : SimObject
        The exact object mesh (turntable frame at angle 0).
    renderer : Renderer
        The renderer behind the camera.
    timing : TimingModel or None
        The timed simulator's device timing (its clock is :attr:`clock`); None: untimed.
    """

    def __init__(self, port: VirtualSerial | str, camera: SimCamera,
                 firmware: VirtualFirmware | SimavrBoard, rig: SimGeometry, obj: SimObject,
                 renderer: Renderer, projector: SimProjector | None = None,
                 options: SimulatorOptions | None = None,
                 timing: TimingModel | None = None) -> None:
        self.port = port
        self.timing = timing
        self._camera = camera
        self.firmware = firmware
        self.rig = rig
        self.obj = obj
        self.renderer = renderer
        self._projector = projector
        self._controller: Controller | None = None
        self.options = options or SimulatorOptions(width=camera.size[0], height=camera.size[1])

    @property
    def camera(self) -> SimCamera:
        """The simulated camera."""
        return self._camera

    @property
    def clock(self) -> Clock:
        """The clock every device and the scan loop share: simulated with a timing model,
        else real time."""
        return self._camera.clock

    @property
    def projector(self) -> SimProjector | None:
        """The projector lighting the scene (ground truth ``rig.projector_truth()``), or None."""
        return self._projector

    @property
    def controller(self) -> Controller:
        """The board, opened on :attr:`port` and identified on first use."""
        if self._controller is None:
            controller = Controller(self.port, timeout=self.options.timeout_s)
            try:
                controller.identify()
            except BaseException:
                controller.close()
                raise
            self._controller = controller
        return self._controller

    def board_if_open(self) -> Controller | None:
        """The board if :attr:`controller` has opened it (tests may talk to :attr:`port`
        with their own)."""
        return self._controller

    @property
    def ground_truth(self) -> Calibration:
        """The exact calibration of the simulated scanner (camera, turntable, lasers)."""
        return self.rig.calibration()

    def exact_calibration(self) -> Calibration:
        """The exact calibration, with the projector when the rig has one."""
        truth = self.ground_truth
        if self._projector is not None:
            model, cam_to_proj = self.rig.projector_truth()
            truth = replace(truth, projector=ProjectorCalibration(model, cam_to_proj, 0.0))
        return truth

    @property
    def simulation_seconds(self) -> float:
        """Seconds the camera spent rendering."""
        return float(self._camera.render_seconds)

    def describe(self) -> str:
        """One line saying what is simulated."""
        w, h = self.rig.camera.size
        board = "real firmware under simavr" if isinstance(self.port, str) else "virtual firmware"
        text = f"simulated scanner: {w}x{h} camera, object {self.obj.name}, {board}"
        if self._projector is not None:
            pw, ph = self._projector.size
            text += f", {pw}x{ph} projector"
        if self.timing is not None:
            text += (f", timed ({self.timing.fps:g} frames/s, "
                     f"{self.timing.latency_s * 1e3:.0f} ms latency)")
        return text

    def board_placer(self, spec: BoardSpec, *, views: int = 16,
                     for_projector: bool = False,
                     board_at: tuple[float, float] | None = None,
                     printed: BoardSpec | None = None) -> SimBoardPlacer:
        """The simulated person who moves a calibration board for ``triscan calibrate``.

        Parameters
        ----------
        spec : BoardSpec
            The printed board.
        views : int
            Hand-held views for the camera intrinsics.
        for_projector : bool
            Hold the board where the projector lights it whole (projector
            calibration; the rig must have a projector).
        board_at : (float, float) or None
            ``(face_y_mm, x_mm)``: where the board stands on the table (default
            22 mm in front of the axis, 6 mm to the side).
        printed : BoardSpec or None
            The board actually held, when it is not the one the user named (a
            wrong ``--board``).
        """
        kw: dict = {} if board_at is None else {"face_y_mm": board_at[0], "x_mm": board_at[1]}
        if for_projector:
            kw["projector"] = self.rig.projector_truth()
        return SimBoardPlacer(self.renderer, self.firmware, printed or spec,
                              table_to_camera=self.rig.table_to_camera, views=views, **kw)

    def release(self) -> None:
        """Close board, camera, projector, port and firmware."""
        if self._controller is not None:
            self._controller.close()
            self._controller = None
        self._camera.close()
        if self._projector is not None:
            self._projector.close()
        if not isinstance(self.port, str):
            self.port.close()
        self.firmware.close()


def open_simulator(options: SimulatorOptions) -> SimRig:
    """The ``triscan.backends`` entry point: the simulator that ``options`` describe.

    Raises
    ------
    InputError
        For an unknown object, unreadable mesh file or a bad setting.
    """
    faults = dict(options.faults)
    camera_faults = {k: float(faults.pop(k)) for k in ("latency_s", "stamp_lag_s")
                     if k in faults}
    rig = create_rig(object=options.object, pose=options.pose, seed=options.seed,
                     width=options.width, height=options.height, noise=options.noise,
                     firmware=options.firmware, light=options.light,
                     laser_turn_deg=options.laser_turn_deg, projector=options.projector,
                     realism=options.realism, material=options.material,
                     timing=options.timing, **camera_faults, **faults)
    rig.options = options
    if options.camera_lag_s is not None:
        rig.camera.timestamp_lag_s = options.camera_lag_s
    return rig


def create_rig(
    *,
    object: str = "vase",
    pose: str = "",
    seed: int = 0,
    width: int = 1280,
    height: int = 960,
    noise: bool = True,
    rig: SimGeometry | None = None,
    latency_s: float = 0.0,
    stamp_lag_s: float = 0.0,
    firmware: str = "virtual",
    light: float = 1.0,
    laser_turn_deg: float = 0.0,
    projector: bool = False,
    projector_latency_s: float = 0.0,
    realism: str = "ideal",
    material: str = "matte",
    timing: TimingModel | str | Mapping[str, Any] | None = None,
    **firmware_faults: float,
) -> SimRig:
    """Build a simulated scanner.

    Parameters
    ----------
    object : str
        Built-in object name or mesh file (millimetres).
    pose : str
        Turns of the object before it is placed on the table (:func:`sim.objects.parse_pose`,
        e.g. ``"x90"``: on its side), for a second pose of a multi-pose scan.
    seed : int
        Seed for camera noise and firmware faults.
    width, height : int
        Camera resolution in pixels.
    noise : bool
        Camera shot and read noise.
    rig : sim.rig.Rig or None
        A custom rig instead of :func:`sim.rig.default_rig`.
    latency_s : float
        Camera latency, seconds.
    stamp_lag_s : float
        Camera fault: a driver that stamps frames on arrival, this many seconds
        after their exposure (what ``triscan devices latency`` measures and the
        device profile corrects); on top of ``latency_s``.
    firmware : str
        ``"virtual"`` (the Python firmware, behind a serial object) or
        ``"simavr"`` (the real C firmware in simavr, behind a pty).
    light : float
        Room light as a fraction of normal (0.05: a dark room).
    laser_turn_deg : float
        Turn every laser's fan about the vertical through its emitter, degrees
        (a misaligned laser that misses the middle of the table).
    projector : bool
        Add a projector (the rig's own, else :func:`sim.projector.default_projector`
        beside the camera) for structured light.
    projector_latency_s : float
        Projector latency, seconds (from ``show`` until the pattern is on screen).
    realism : str
        Image formation preset (:data:`sim.realism.REALISMS`): ``"ideal"`` or
        ``"webcam"`` (speckle, MJPG, vignetting, depth of field, glossy table).
    material : str
        The object's material (:data:`sim.materials.MATERIALS`): ``"matte"``,
        ``"dark"``, ``"glossy"`` or ``"translucent"``.
    timing : TimingModel, str, mapping or None
        None: untimed (real time, frames rendered when asked for).  Else the timed
        simulator (:mod:`sim.timing`): a model, a name from
        :data:`sim.timing.TIMINGS` or its parameters; camera, board, projector
        and the scan loop then share one :class:`~sim.clock.SimClock`
        (``rig.clock``).  Needs the virtual firmware.
    **firmware_faults
        Passed to :class:`VirtualFirmware` (``drop_reply``, ``garbage``, ``stall_after``).

    Raises
    ------
    InputError
        For an unknown object or unreadable mesh file, or a bad setting.
    """
    obj = load_object(object)
    if material != "matte":
        obj = replace(obj, materials=(material_preset(material),), part=None)
    if pose:
        turned, _ = turn_object(obj, parse_pose(pose))
        obj = replace(turned, name=f"{obj.name} in pose {pose}")
    if rig is None:
        rig = default_rig(width=width, height=height, noise=noise)
    rig = apply_realism(rig, realism)
    if laser_turn_deg:
        turned = []
        for las in rig.lasers:
            normal = rotation_z(laser_turn_deg) @ las.plane.normal
            turned.append(replace(las, plane=Plane.from_point_normal(las.origin, normal)))
        rig = replace(rig, lasers=tuple(turned))
    if light != 1.0:
        if not 0.0 <= light <= 10.0:
            raise InputError(f"simulated room light {light} out of range (0 to 10)")
        rig = rig.with_optics(ambient=rig.optics.ambient * light,
                              room_light=rig.optics.room_light * light)
    if projector:
        if not (math.isfinite(projector_latency_s) and projector_latency_s >= 0.0):
            raise InputError(f"projector latency {projector_latency_s} s must be >= 0")
        if rig.projector is None:
            rig = replace(rig, projector=default_projector(rig.table_to_camera))
    model = timing_model(timing)
    clock: Clock = MONOTONIC if model is None else SimClock()
    if firmware == "virtual":
        timed: dict[str, Any] = {} if model is None else {
            "clock": clock, "serial_delay_s": model.serial_delay_s,
            "factory": model.board_settings()}
        board: VirtualFirmware | SimavrBoard = VirtualFirmware(lasers=2, seed=seed, **timed,
                                                               **firmware_faults)
        port: VirtualSerial | str = VirtualSerial(board, port_name="sim://")
    elif firmware == "simavr":
        if firmware_faults:
            raise InputError("fault injection needs the virtual firmware, not simavr")
        if model is not None:
            raise InputError("the timed simulator needs the virtual firmware, not simavr "
                             "(simavr runs on real time)")
        board = SimavrBoard()
        port = board.port
    else:
        raise InputError(f"unknown simulated firmware {firmware!r} (use virtual or simavr)")
    renderer = Renderer(rig, obj, seed=seed)
    sim_projector = None
    if projector and rig.projector is not None:
        if model is None:
            sim_projector = SimProjector(rig.projector, latency_s=projector_latency_s)
        else:
            # The host's latency covers the wait for the next refresh (what measuring gives).
            sim_projector = SimProjector(
                rig.projector, latency_s=projector_latency_s,
                host_latency_s=projector_latency_s + 1.0 / model.projector_hz,
                clock=clock, refresh_hz=model.projector_hz)
    camera: SimCamera
    if model is None:
        camera = SimCamera(renderer, board, latency_s=latency_s + stamp_lag_s,
                           stamp_lag_s=stamp_lag_s,
                           projector=sim_projector)
    else:
        camera = TimedCamera(renderer, board, clock, model, seed=seed,
                             extra_latency_s=latency_s, stamp_lag_s=stamp_lag_s,
                             projector=sim_projector)
    faults = dict(firmware_faults)
    for key, value in (("latency_s", latency_s), ("stamp_lag_s", stamp_lag_s)):
        if value:
            faults[key] = value
    options = SimulatorOptions(object=object, pose=pose, seed=seed, width=width, height=height,
                               noise=noise, firmware=firmware, projector=projector, light=light,
                               laser_turn_deg=laser_turn_deg, faults=faults, realism=realism,
                               material=material,
                               timing=None if model is None else model.to_dict())
    return SimRig(port, camera, board, rig, obj, renderer, sim_projector, options, model)
