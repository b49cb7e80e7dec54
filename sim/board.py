"""A printed calibration board in the simulator, and the simulated person who moves it.

The board is a plate with the pattern of a :class:`calibration.board.BoardSpec`
printed on its front face.  Its texture is sampled through a Gaussian pyramid at
the size of each pixel's footprint on the board, so corners are antialiased as a
real lens and sensor would blur them, not aliased to the pixel grid.

:class:`SimBoardPlacer` plays the person running the calibration routine: it
holds the board up to the camera in a series of poses that together cover the
image (camera intrinsics), then stands it on the turntable facing the camera
(laser planes and turntable axis).  It implements the routine's placer
interface, so the routine cannot tell it from a person.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.board import BoardSpec
from scanner.processing.geometry import CameraModel, RigidTransform, rotation_z
from sim.camera import BoardState
from sim.objects import SimObject
from sim.render import Renderer

__all__ = ["SimBoard", "SimBoardPlacer", "hand_held_poses", "standing_pose"]


def _rot_x(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class SimBoard:
    """A calibration board: the printed pattern on a plate.

    Parameters
    ----------
    spec : BoardSpec
        The pattern.
    px_per_mm : float
        Texture resolution (finer than any pixel's footprint on the board).
    margin_mm : float
        White border around the printed squares.
    thickness_mm : float
        Plate thickness (behind the printed face, board +z).
    black, white, edge : float
        Linear albedo of the ink, the paper, and the plate's back and sides.
    """

    def __init__(
        self,
        spec: BoardSpec,
        *,
        px_per_mm: float = 16.0,
        margin_mm: float = 8.0,
        thickness_mm: float = 3.0,
        black: float = 0.04,
        white: float = 0.80,
        edge: float = 0.35,
    ) -> None:
        self.spec = spec
        self.px_per_mm = float(px_per_mm)
        self.margin_mm = float(margin_mm)
        self.thickness_mm = float(thickness_mm)
        self.edge = float(edge)
        image, (xo, yo) = spec.pattern_image(px_per_mm, margin_mm)
        self.origin_mm = (float(xo), float(yo))
        h, w = image.shape
        self.size_mm = (w / self.px_per_mm, h / self.px_per_mm)
        level = (black + (white - black) * (image.astype(np.float32) / 255.0)).astype(np.float32)
        self._levels = [level]
        while min(self._levels[-1].shape) > 16:
            self._levels.append(cv2.pyrDown(self._levels[-1]))

    @property
    def plate_mm(self) -> tuple[float, float, float, float]:
        """The plate's face ``(x0, y0, x1, y1)`` in the board frame, mm."""
        xo, yo = self.origin_mm
        return xo, yo, xo + self.size_mm[0], yo + self.size_mm[1]

    def albedo_board(self, points: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
        """Linear RGB albedo (N, 3) at board-frame points (N, 3) seen with footprints (N,) mm."""
        p = np.asarray(points, np.float64)
        out = np.full(p.shape[0], self.edge, np.float32)
        front = np.abs(p[:, 2]) < 0.05
        if front.any():
            xo, yo = self.origin_mm
            ppm = self.px_per_mm
            j = (p[front, 0] - xo) * ppm - 0.5
            i = (p[front, 1] - yo) * ppm - 0.5
            # Mip level from the footprint in texels; trilinear between two levels.
            lod = np.log2(np.maximum(np.asarray(footprint_mm, np.float64)[front] * ppm, 1.0))
            lod = np.minimum(lod, len(self._levels) - 1.001)
            lo = np.floor(lod).astype(int)
            frac = (lod - lo).astype(np.float32)
            vals = np.empty(j.size, np.float32)
            for level in np.unique(lo):
                sel = lo == level
                a = self._sample(level, j[sel], i[sel])
                b = self._sample(level + 1, j[sel], i[sel])
                vals[sel] = (1.0 - frac[sel]) * a + frac[sel] * b
            out[front] = vals
        return np.repeat(out[:, None], 3, axis=1)

    def _sample(self, level: int, j: np.ndarray, i: np.ndarray) -> np.ndarray:
        # cv2.pyrDown keeps texel 2k of the finer level as texel k: coordinates halve.
        scale = 0.5 ** level
        n = j.size
        # remap wants maps under 32767 rows and columns: lay the samples out in rows of 1024.
        cols = 1024
        pad = (-n) % cols
        mx = np.pad((j * scale).astype(np.float32), (0, pad)).reshape(-1, cols)
        my = np.pad((i * scale).astype(np.float32), (0, pad)).reshape(-1, cols)
        img = self._levels[level]
        out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1)[:n]

    def mesh(self, board_to_object: RigidTransform, name: str = "board") -> SimObject:
        """The plate placed by ``board_to_object`` (board frame -> object frame), as an object."""
        x0, y0, x1, y1 = self.plate_mm
        z0, z1 = 0.0, self.thickness_mm
        corners = np.array([[x, y, z] for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)])
        # A box: 0..3 the printed face (z = 0), 4..7 the back.
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4),
                 (1, 5, 7, 3)]
        tris = []
        for a, b, c, d in quads:
            tris += [(a, b, c), (a, c, d)]
        verts = board_to_object.apply(corners)
        to_board = board_to_object.inverse()

        def texture(points: np.ndarray, footprint: np.ndarray) -> np.ndarray:
            return self.albedo_board(to_board.apply(points), footprint)

        return SimObject(name, verts, np.asarray(tris, np.int32), texture=texture)


def standing_pose(board: SimBoard, *, face_y_mm: float = -22.0, x_mm: float = 6.0,
                  lean_deg: float = 0.4) -> tuple[RigidTransform, float]:
    """A board standing on the table, printed face toward the camera (table -y).

    Parameters
    ----------
    board : SimBoard
    face_y_mm : float
        Where the printed face crosses the table's y axis, mm (negative: in front
        of the axis, toward the camera).  A face through the axis would make every
        laser line the same line, so a real user is told to keep it off the centre.
    x_mm : float
        Sideways offset of the pattern's centre from the axis, mm.
    lean_deg : float
        Backward lean of the board (no real board stands exactly upright).

    Returns
    -------
    board_to_table : RigidTransform
        Board frame -> turntable frame (at table angle 0).
    origin_height_mm : float
        Height of the lowest row of corners above the table top (what the user
        measures with a ruler and gives the routine).
    """
    # Board x = table x, board y (down the print) = table -z, board z (into it) = table +y.
    upright = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    rot = _rot_x(-lean_deg) @ upright  # top tilted away from the camera
    y1 = board.plate_mm[3]
    px0, _, px1, _ = board.spec.extent_mm()
    # The bottom edge of the plate's face (board y = y1) rests on the table top.
    bottom = rot @ np.array([0.0, y1, 0.0])
    t = np.array([x_mm - 0.5 * (px0 + px1), face_y_mm - bottom[1], -bottom[2]])
    pose = RigidTransform(rot, t)
    corners_z = pose.apply(board.spec.object_points())[:, 2]
    return pose, float(corners_z.min())


def hand_held_poses(
    camera: CameraModel, board: SimBoard, count: int = 16, *, seed: int = 0,
    partial: bool = True,
    projector: tuple[CameraModel, RigidTransform] | None = None,
) -> list[RigidTransform]:
    """Board poses a careful person holds up to the camera for intrinsics.

    Together they put corners into every part of the image, with tilts of 15 to
    40 degrees in alternating directions (frontal views alone cannot separate
    focal length from distance).

    Parameters
    ----------
    camera : CameraModel
    board : SimBoard
    count : int
        Number of poses.
    seed : int
        Jitter of the poses.
    partial : bool
        For a ChArUco board, let the first four views hang over the image
        corners (a chessboard must always be seen whole).
    projector : (CameraModel, RigidTransform) or None
        The projector's model and camera-to-projector pose: the board must then
        also be whole in the projector's image (projector calibration).

    Returns
    -------
    list of RigidTransform
        Board frame -> camera frame; the whole pattern in view except for
        those partial views.
    """
    rng = np.random.default_rng(seed)
    w, h = camera.size
    x0, y0, x1, y1 = board.spec.extent_mm()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    x0, y0, x1, y1 = board.plate_mm  # the whole plate in view, margin and all
    outline = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    spots = [(fx, fy) for fy in (0.2, 0.5, 0.8) for fx in (0.15, 0.5, 0.85)]
    spots += [(0.5, 0.5), (0.35, 0.4), (0.65, 0.6), (0.4, 0.65), (0.6, 0.35), (0.3, 0.5),
              (0.7, 0.5)]
    corners = [(0.1, 0.12), (0.9, 0.88), (0.9, 0.12), (0.1, 0.88)]
    partial = partial and board.spec.kind == "charuco"
    poses = []
    for k in range(count):
        fx, fy = spots[k % len(spots)]
        sign = 1.0 if k % 2 == 0 else -1.0
        pitch = sign * rng.uniform(15.0, 35.0) * (1.0 if k % 4 < 2 else 0.4)
        yaw = -sign * rng.uniform(15.0, 40.0) * (0.4 if k % 4 < 2 else 1.0)
        roll = rng.uniform(-20.0, 20.0)
        rot = rotation_z(roll) @ _rot_y(yaw) @ _rot_x(pitch)
        if partial and projector is None and k < len(corners):
            # A ChArUco board may hang over the edge: put its centre near an image
            # corner, where distortion is strongest and whole boards never reach.
            spot = np.array([[corners[k][0] * w, corners[k][1] * h]])
            ray = camera.pixel_to_ray(spot)[0]
            poses.append(RigidTransform(rot, ray / ray[2] * 380.0 - rot @ centre))
            continue
        target = np.array([[fx * w, fy * h]])
        ray = camera.pixel_to_ray(target)[0]
        pose = None
        for depth in np.arange(220.0, 900.0, 10.0):
            for pull in np.linspace(0.0, 1.0, 6):
                # Pull the spot toward the image centre when the board cannot fit there.
                spot = (1 - pull) * target + pull * np.array([[w / 2, h / 2]])
                ray = camera.pixel_to_ray(spot)[0]
                t = ray / ray[2] * depth - rot @ centre
                cand = RigidTransform(rot, t)
                px = camera.project(cand.apply(outline))
                if (np.all(np.isfinite(px)) and px[:, 0].min() > 12 and px[:, 1].min() > 12
                        and px[:, 0].max() < w - 12 and px[:, 1].max() < h - 12
                        and _in_projector(projector, cand.apply(outline))):
                    pose = cand
                    break
            if pose is not None:
                break
        if pose is None:
            raise ValueError(f"board {board.spec} cannot be shown whole to a {w}x{h} camera")
        poses.append(pose)
    return poses


def _in_projector(projector: tuple[CameraModel, RigidTransform] | None,
                  points_cam: np.ndarray) -> bool:
    """Whether camera-frame points are all inside the projector's image (or no projector)."""
    if projector is None:
        return True
    model, cam_to_proj = projector
    px = model.project(cam_to_proj.apply(points_cam))
    pw, ph = model.size
    return bool(np.all(np.isfinite(px)) and px[:, 0].min() > 8 and px[:, 1].min() > 8
                and px[:, 0].max() < pw - 8 and px[:, 1].max() < ph - 8)


@dataclass
class _Placement:
    board_to_world: RigidTransform  # board frame -> turntable frame at the current angle
    table: bool


class SimBoardPlacer:
    """The simulated person who holds the board up and then stands it on the table.

    Parameters
    ----------
    renderer : Renderer
        The renderer whose scene the board joins (the object is taken off the table).
    board_state : BoardState
        The firmware, for the table angle when the board is put down.
    spec : BoardSpec
        The printed pattern.
    table_to_camera : RigidTransform
        The true camera pose (to hold the board where the camera sees it).
    views : int
        Number of hand-held views offered.
    seed : int
        Jitter of the hand-held poses.
    projector : (CameraModel, RigidTransform) or None
        Hold the board where this projector lights it whole (projector model,
        camera-to-projector pose).
    face_y_mm, x_mm, lean_deg : float
        Where the board stands on the table (see :func:`standing_pose`).
    """

    def __init__(
        self,
        renderer: Renderer,
        board_state: BoardState,
        spec: BoardSpec,
        *,
        table_to_camera: RigidTransform,
        views: int = 16,
        seed: int = 0,
        projector: tuple[CameraModel, RigidTransform] | None = None,
        face_y_mm: float = -22.0,
        x_mm: float = 6.0,
        lean_deg: float = 0.4,
    ) -> None:
        self.renderer = renderer
        self.board_state = board_state
        self.board = SimBoard(spec)
        self.table_to_camera = table_to_camera
        self.views = views
        self._poses = hand_held_poses(renderer.rig.camera, self.board, views, seed=seed,
                                      projector=projector)
        self._standing, self._origin_height = standing_pose(
            self.board, face_y_mm=face_y_mm, x_mm=x_mm, lean_deg=lean_deg)
        self._object = renderer.obj
        self.placement: _Placement | None = None

    @property
    def origin_height_mm(self) -> float:
        """Height of the board's lowest corner row above the table when standing, mm."""
        return self._origin_height

    @property
    def standing_pose(self) -> RigidTransform:
        """The true board -> turntable pose (at table angle 0) of the standing board."""
        return self._standing

    def hand_held_views(self) -> int:
        """How many hand-held views this person will offer."""
        return self.views

    def hold_view(self, index: int, total: int, hint: str = "") -> None:
        """Hold the board up to the camera in pose ``index`` (of ``total``)."""
        cam_pose = self._poses[index % len(self._poses)]
        world = self.table_to_camera.inverse() @ cam_pose
        self._place(world, table=False)

    def stand_on_table(self) -> None:
        """Stand the board on the table, facing the camera, whatever angle the table is at."""
        # Put down facing the camera in the world, whatever the table angle.
        self._place(self._standing, table=True)

    def take_away(self) -> None:
        """Put the original object back on the table."""
        self.renderer.set_object(self._object, table=True)
        self.placement = None

    def _place(self, board_to_world: RigidTransform, *, table: bool) -> None:
        angle = self.board_state.state_at().angle_deg
        # The scene is in the object frame (table at 0): undo the current table angle.
        to_object = RigidTransform(rotation_z(-angle), np.zeros(3)) @ board_to_world
        self.renderer.set_object(self.board.mesh(to_object), table=table)
        self.placement = _Placement(board_to_world, table)
