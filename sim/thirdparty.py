"""Frames as another program's laser turntable would leave them: a test folder for
``triscan laser-cloud`` and ``triscan calibrate laser``.

:func:`render_thirdparty` renders, with the simulator's webcam realism, a rig in
the style of a FabScan or a Ciclop running third-party software: one *green*
line laser (532 nm, a weak stripe: a few tens of levels over a white surface),
a 640x480 webcam whose MJPG frames are then saved again as JPEG files, one
laser-on frame per table step (no laser-off frames), numbered without leading
zeros (``scan_1.jpg``, ..., ``scan_36.jpg``: name order is not step order), and
beside them what such a program's calibration gives: the intrinsics as OpenCV
FileStorage YAML, the laser plane as ``a b c d`` and the turntable axis as
``px py pz dx dy dz`` (camera frame, mm).  Optionally a frame of the empty
scene with the laser on, and photographs of the calibration board standing on
the table at several angles with the stripe on it (the laser-plane calibration).

Layout of the folder::

    scan_1.jpg ... scan_N.jpg   laser-on frames, table angle (k - 1) * step
    background.jpg              the empty scene, laser on (optional)
    board/board_1.jpg ...       board photographs with the stripe (optional)
    intrinsics.yaml             OpenCV FileStorage: camera_matrix, distortion_coefficients
    plane.txt                   a b c d: a x + b y + c z = d, camera frame, mm
    axis.txt                    px py pz dx dy dz: table-top centre and up direction
    calibration.json            the same as a triscan calibration file
    truth.json                  object, step, direction, board poses (for tests)
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from calibration.board import BoardSpec
from scanner.io.calibration_file import export_opencv
from scanner.io.thirdparty import format_plane
from scanner.processing.geometry import CameraModel, Plane, RigidTransform, rotation_z
from sim.board import SimBoard, standing_pose
from sim.objects import SimObject, load_object
from sim.realism import apply_realism
from sim.render import Renderer
from sim.rig import CameraOptics, LaserSpec, Rig

__all__ = ["GREEN", "ThirdPartySet", "render_thirdparty", "thirdparty_rig"]

#: Linear RGB of a 532 nm laser as a webcam's colour filters see it (some crosstalk).
GREEN = np.array([0.10, 1.0, 0.16])


@dataclass(frozen=True)
class ThirdPartySet:
    """What :func:`render_thirdparty` wrote.

    Attributes
    ----------
    folder : Path
        The folder (layout in the module docstring).
    rig : Rig
        The simulated rig (ground truth).
    obj : SimObject
        The object scanned (turntable frame at angle 0).
    step_deg : float
        Table step between frames, degrees (counterclockwise seen from above).
    frames : tuple of Path
        The laser-on frames in step order.
    board_photos : tuple of Path
        The board photographs.
    board_poses : tuple of RigidTransform
        Board -> camera pose of each photograph.
    """

    folder: Path
    rig: Rig
    obj: SimObject
    step_deg: float
    frames: tuple[Path, ...]
    board_photos: tuple[Path, ...]
    board_poses: tuple[RigidTransform, ...]

    @property
    def plane(self) -> Plane:
        """The true laser plane, camera frame, mm."""
        return self.rig.lasers[0].plane.transformed(self.rig.table_to_camera)


def thirdparty_rig(*, width: int = 640, height: int = 480, colour: np.ndarray = GREEN,
                   wavelength_nm: float = 532.0, power_scale: float = 0.15,
                   realism: str = "webcam") -> Rig:
    """A FabScan-like rig: one laser 35 degrees to the camera's left, webcam realism.

    Parameters
    ----------
    width, height : int
        Image size, pixels (the intrinsics scale with the width).
    colour : (3,) array
        Linear RGB of the laser light.
    wavelength_nm : float
        Sets the speckle grain.
    power_scale : float
        The laser's power relative to the simulator's red diode (0.15: a stripe
        15-60 levels over a white surface in the room light).
    realism : str
        A :data:`sim.realism.REALISMS` preset.

    Returns
    -------
    Rig
        Camera 280 mm from the axis, 95 mm up, one laser output 0 called ``laser``.
    """
    s = width / 640.0
    matrix = np.array([[620.0 * s, 0.0, 0.5 * width - 3.0 * s],
                       [0.0, 620.0 * s, 0.5 * height + 5.0 * s], [0.0, 0.0, 1.0]])
    camera = CameraModel(matrix, np.array([0.06, -0.12, 0.0004, 0.0003, 0.02]), (width, height))
    eye = np.array([0.0, -280.0, 95.0])
    pose = RigidTransform.look_at(eye, np.array([0.0, 0.0, 55.0]), np.array([0.0, 0.0, 1.0]))
    origin = np.array([-165.0, -235.0, 96.0])
    forward = np.array([0.8, 0.4, 0.0]) - origin
    forward /= np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0]) - forward * forward[2]
    up /= np.linalg.norm(up)
    tilt = np.deg2rad(0.5)  # a real laser's fan is never exactly vertical
    up = np.cos(tilt) * up + np.sin(tilt) * np.cross(forward, up)
    laser = LaserSpec("laser", 0, origin, Plane.from_point_normal(origin, np.cross(forward, up)))
    rig = apply_realism(Rig(camera, pose, (laser,), CameraOptics()), realism)
    las = rig.lasers[0]
    las = replace(las, color=np.asarray(colour, np.float64), wavelength_nm=float(wavelength_nm),
                  power=las.power * float(power_scale))
    return replace(rig, lasers=(las,))


def _nowhere() -> SimObject:
    """A tiny triangle far under the table: an empty scene for the renderer."""
    v = np.array([[0.0, 0.0, -5000.0], [1.0, 0.0, -5000.0], [0.0, 1.0, -5000.0]])
    return SimObject("nothing", v, np.array([[0, 1, 2]], np.int32))


def _write_jpeg(path: Path, frame: np.ndarray, quality: int) -> None:
    if not cv2.imwrite(str(path), frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
        raise OSError(f"cannot write {path}")


def render_thirdparty(folder: str | Path, *, obj: str | SimObject = "vase", steps: int = 36,
                      width: int = 640, height: int = 480, seed: int = 0,
                      background: bool = True, board_photos: int = 0,
                      board: str = "chessboard:9x6:15mm", jpeg_quality: int = 90,
                      direction: str = "ccw", rig: Rig | None = None) -> ThirdPartySet:
    """Render a third-party-style laser scan folder (see the module docstring).

    Parameters
    ----------
    folder : str or Path
        Created if missing.
    obj : str or SimObject
        The object (a built-in name or a mesh).
    steps : int
        Frames over a full turn; the step is ``360 / steps`` degrees (0: none).
    width, height : int
        Image size, pixels.
    seed : int
        Camera noise and speckle seed.
    background : bool
        Also write ``background.jpg`` (empty scene, laser on).
    board_photos : int
        Board photographs to write under ``board/`` (0: none).
    board : str
        The board's spec (:meth:`calibration.board.BoardSpec.parse`).
    jpeg_quality : int
        Quality of the saved JPEG files.
    direction : {"ccw", "cw"}
        Turn of the table between frames seen from above.
    rig : Rig or None
        The rig (default :func:`thirdparty_rig` at this size).

    Returns
    -------
    ThirdPartySet
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rig = thirdparty_rig(width=width, height=height) if rig is None else rig
    thing = load_object(obj) if isinstance(obj, str) else obj
    renderer = Renderer(rig, thing, seed=seed)
    step = 360.0 / steps if steps else 0.0  # steps=0: only the background and the photos
    sign = 1.0 if direction == "ccw" else -1.0
    frames = []
    for k in range(steps):
        path = folder / f"scan_{k + 1}.jpg"
        _write_jpeg(path, renderer.render(sign * k * step, (True,)), jpeg_quality)
        frames.append(path)
    if background:
        renderer.set_object(_nowhere())
        _write_jpeg(folder / "background.jpg", renderer.render(0.0, (True,)), jpeg_quality)
    photos, poses = _board_photos(renderer, folder / "board", board_photos, board, jpeg_quality)
    cal = rig.calibration()
    export_opencv(rig.camera, folder / "intrinsics.yaml")
    plane = cal.lasers[0].plane
    if plane.distance < 0:  # written with d >= 0, as triscan calibrate laser writes it
        plane = Plane(-plane.normal, -plane.distance)
    (folder / "plane.txt").write_text(f"{format_plane(plane)}\n")
    t = rig.table_to_camera
    axis = np.r_[t.translation, t.rotation[:, 2]]
    (folder / "axis.txt").write_text(" ".join(f"{x:.6f}" for x in axis) + "\n")
    cal.save(folder / "calibration.json")
    truth = {"object": thing.name, "steps": steps, "step_deg": step, "direction": direction,
             "laser_colour": "green", "board": board,
             "board_poses": [p.matrix.tolist() for p in poses]}
    (folder / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    return ThirdPartySet(folder, rig, thing, sign * step, tuple(frames), tuple(photos),
                         tuple(poses))


def _board_photos(renderer: Renderer, folder: Path, count: int, board: str,
                  quality: int) -> tuple[list[Path], list[RigidTransform]]:
    """Board photographs with the stripe on: the board standing on the table, turned."""
    if count <= 0:
        return [], []
    folder.mkdir(parents=True, exist_ok=True)
    sim_board = SimBoard(BoardSpec.parse(board))
    rig = renderer.rig
    # Turned both ways and at two distances, so the stripes span the laser plane.
    angles = np.linspace(-40.0, 40.0, count)
    paths, poses = [], []
    for i, angle in enumerate(angles):
        face_y = -30.0 if i % 2 == 0 else -5.0
        board_to_table, _ = standing_pose(sim_board, face_y_mm=face_y, x_mm=0.0, lean_deg=3.0)
        renderer.set_object(sim_board.mesh(board_to_table), table=True)
        path = folder / f"board_{i + 1}.jpg"
        _write_jpeg(path, renderer.render(float(angle), (True,)), quality)
        paths.append(path)
        poses.append(rig.table_to_camera @ RigidTransform(rotation_z(float(angle)), np.zeros(3))
                     @ board_to_table)
    return paths, poses
