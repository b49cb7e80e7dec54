"""``triscan laser-cloud DIR``: a point cloud from another program's laser-turntable frames.

One laser-on frame per table step, no laser-off frames (FabScan, Ciclop/Horus
captures, a home-made rig): each frame's stripe is found by the laser's colour
(:func:`scanner.processing.laser_colour.extract_line_colour`), triangulated
with the laser plane and turned back by its table angle into the turntable
frame.  The calibration is either a triscan calibration file
(``--calibration``: camera, turntable, lasers) or the pieces other programs
give: ``--intrinsics`` (OpenCV FileStorage YAML), ``--plane "a b c d"``
(``a x + b y + c z = d``, camera frame, mm) and ``--axis "px py pz dx dy dz"``
(the table-top centre and the axis's up direction, camera frame, mm); given
together with ``--calibration`` they replace its parts.  Without any axis the
points stay in the camera frame, unturned (a check of a plane on a few frames,
not a model).

Frame ``k`` (0-based, in name order with numbers compared as numbers:
``scan_2`` before ``scan_10``) was taken at table angle ``start + k * step``,
counterclockwise seen from above for ``--direction ccw`` (triscan's sense),
clockwise for ``cw``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

from scanner.cli.common import check_output, number_type, say
from scanner.errors import InputError

if TYPE_CHECKING:
    import numpy as np

__all__ = ["add_parser", "cmd_laser_cloud"]

_positive = number_type(float, lambda v: math.isfinite(v) and v > 0, "must be a number > 0")
_finite = number_type(float, math.isfinite, "must be a finite number")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``laser-cloud`` to the top-level subparsers."""
    p = sub.add_parser(
        "laser-cloud", help="a point cloud from a folder of laser-on frames of another rig",
        description="Turn a folder of laser-on frames (one per turntable step, no laser-off "
                    "frames) into a coloured PLY point cloud: the stripe is found by the "
                    "laser's colour.")
    p.add_argument("folder", type=Path, metavar="DIR", help="folder of the frames")
    p.add_argument("--step", type=_positive, required=True, metavar="DEG",
                   help="table turn between consecutive frames, degrees")
    p.add_argument("--direction", choices=("ccw", "cw"), default="ccw",
                   help="turn of the table seen from above (default ccw, triscan's sense)")
    p.add_argument("--start", type=_finite, default=0.0, metavar="DEG",
                   help="table angle of the first frame, degrees (default 0)")
    p.add_argument("--frames", metavar="GLOB",
                   help="only the files matching this in DIR, e.g. 'img_*.jpg' (default: "
                        "every image but the background)")
    p.add_argument("--background", type=Path, metavar="FILE",
                   help="a frame of the empty scene (laser on or off) to subtract static "
                        "coloured things")
    p.add_argument("--laser-colour", choices=("red", "green", "blue"), default="red",
                   help="the laser's colour (default red)")
    p.add_argument("--calibration", type=Path, metavar="FILE.json",
                   help="triscan calibration file: camera, turntable and laser plane")
    p.add_argument("--laser", metavar="NAME",
                   help="with --calibration: which of its lasers (default: its only one)")
    p.add_argument("--intrinsics", type=Path, metavar="FILE.yaml",
                   help="camera intrinsics, OpenCV FileStorage YAML/XML (camera_matrix, "
                        "distortion_coefficients, image_width, image_height)")
    p.add_argument("--plane", metavar="'a b c d'|FILE",
                   help="laser plane a x + b y + c z = d in the camera frame, mm (or a file "
                        "holding that line)")
    p.add_argument("--axis", metavar="'px py pz dx dy dz'",
                   help="turntable axis in the camera frame, mm: the table-top centre and the "
                        "up direction (without one: camera-frame points, unturned)")
    p.add_argument("--out", type=Path, default=Path("cloud.ply"), metavar="FILE.ply",
                   help="point cloud to write (default cloud.ply)")
    p.add_argument("--min-z", type=_finite, default=0.5, metavar="MM",
                   help="drop points lower than this above the table top (default 0.5)")
    p.add_argument("--max-radius", type=_positive, default=150.0, metavar="MM",
                   help="drop points farther than this from the axis (default 150)")
    p.add_argument("--max-height", type=_positive, default=400.0, metavar="MM",
                   help="drop points higher than this above the table (default 400)")
    p.add_argument("--min-contrast", type=_positive, metavar="LEVELS",
                   help="smallest stripe contrast kept, 8-bit levels (default 4; the noise "
                        "threshold adapts per row anyway)")
    p.add_argument("--max-width", type=_positive, metavar="PX",
                   help="widest stripe kept, pixels (default 20)")
    p.set_defaults(func=cmd_laser_cloud)


def _calibration(args: argparse.Namespace, size: tuple[int, int]):
    """Camera, laser plane and turntable pose (or None) from the options."""
    from scanner.io.calibration_file import Calibration
    from scanner.io.thirdparty import (
        parse_axis,
        parse_plane,
        read_opencv_intrinsics,
        table_from_axis,
    )

    camera = plane = table = None
    if args.calibration is not None:
        cal = Calibration.load(args.calibration)
        if cal.units != "mm":
            raise InputError(f"--calibration {args.calibration}: lengths in {cal.units}, not mm")
        camera, table = cal.camera, cal.table_to_camera
        if args.plane is None:
            if args.laser is not None:
                plane = cal.laser(args.laser).plane
            elif len(cal.lasers) == 1:
                plane = cal.lasers[0].plane
            else:
                names = ", ".join(las.name for las in cal.lasers) or "none"
                raise InputError(f"--calibration {args.calibration} has lasers {names}: choose "
                                 "one with --laser NAME (or give --plane)")
    elif args.laser is not None:
        raise InputError("--laser NAME chooses a laser of --calibration FILE.json; give that")
    if args.intrinsics is not None:
        camera = read_opencv_intrinsics(args.intrinsics, image_size=size)
    if args.plane is not None:
        plane = parse_plane(args.plane)
    if args.axis is not None:
        table = table_from_axis(*parse_axis(args.axis))
    if camera is None:
        raise InputError("laser-cloud needs the camera: --intrinsics FILE.yaml or "
                         "--calibration FILE.json")
    if plane is None:
        raise InputError("laser-cloud needs the laser plane: --plane 'a b c d' or "
                         "--calibration FILE.json")
    if camera.size != size:
        raise InputError(f"the intrinsics are for {camera.width}x{camera.height} images but the "
                         f"frames are {size[0]}x{size[1]}")
    return camera, plane, table


def _side_colours(frame: np.ndarray, pixels: np.ndarray, width: np.ndarray) -> np.ndarray:
    import numpy as np
    """RGB (N, 3) uint8 of the surface beside each stripe point (not the laser's tint)."""
    from scanner.processing.triangulate import sample_bilinear

    gap = 1.5 * width + 3.0
    left = sample_bilinear(frame, pixels - np.stack([gap, np.zeros_like(gap)], axis=1))
    right = sample_bilinear(frame, pixels + np.stack([gap, np.zeros_like(gap)], axis=1))
    bgr = 0.5 * (left + right)
    if frame.dtype == np.uint16:
        bgr = bgr / 257.0
    return np.clip(np.rint(bgr[:, ::-1]), 0, 255).astype(np.uint8)


def cmd_laser_cloud(args: argparse.Namespace) -> int:
    """``triscan laser-cloud DIR --step DEG ...``: frames -> stripe -> points -> PLY."""
    import numpy as np

    from scanner.io.calibration_file import Calibration, LaserCalibration
    from scanner.io.ply import write_ply
    from scanner.io.thirdparty import list_frames, read_frame
    from scanner.models.cloud import PointCloud, estimate_normals
    from scanner.pipeline.laser_scan import ScanSettings, laser_step_points
    from scanner.processing.geometry import rotation_z
    from scanner.processing.laser_colour import ColourParams, extract_line_colour
    from scanner.processing.triangulate import triangulate_laser

    t0 = time.perf_counter()
    check_output(args.out, ".ply", "the point cloud is written as PLY")
    if args.background is not None and not args.background.is_file():
        raise InputError(f"--background {args.background} does not exist")
    exclude = () if args.background is None else (args.background,)
    if args.frames is None:
        # The conventional name of the empty-scene frame is no scan frame.
        exclude = exclude + tuple(args.folder.glob("background.*")) if args.folder.is_dir() \
            else exclude
    files = list_frames(args.folder, args.frames, exclude)
    first = read_frame(files[0])
    size = (first.shape[1], first.shape[0])
    camera, plane, table = _calibration(args, size)
    background = None
    if args.background is not None:
        background = read_frame(args.background)
        if background.shape != first.shape or background.dtype != first.dtype:
            raise InputError(f"--background {args.background} is {background.shape[1]}x"
                             f"{background.shape[0]}, the frames {size[0]}x{size[1]}")
    changes = {}
    if args.min_contrast is not None:
        changes["min_contrast"] = args.min_contrast
    if args.max_width is not None:
        changes["max_width"] = args.max_width
    params = ColourParams(**changes)
    laser = LaserCalibration("laser", 0, plane)
    sign = 1.0 if args.direction == "ccw" else -1.0
    if table is not None:
        cal = Calibration(camera, table, (laser,), source="laser-cloud")
        settings = ScanSettings(lasers=("laser",), min_z_mm=args.min_z,
                                max_radius_mm=args.max_radius, max_height_mm=args.max_height)
        centre = cal.camera_center_table
    parts, empty, behind, stripe_points = [], [], 0, 0
    for k, path in enumerate(files):
        frame = first if k == 0 else read_frame(path)
        if frame.shape != first.shape or frame.dtype != first.dtype:
            raise InputError(f"frame {path} is {frame.shape[1]}x{frame.shape[0]} {frame.dtype}, "
                             f"the first {size[0]}x{size[1]} {first.dtype}")
        line = extract_line_colour(frame, args.laser_colour, background, params)
        if len(line) == 0:
            empty.append(f"{path.name} ({line.reason})")
            continue
        pixels = line.pixels
        stripe_points += len(pixels)
        colours = _side_colours(frame, pixels, line.width)
        angle = args.start + sign * k * args.step
        if table is None:
            pts = triangulate_laser(pixels, camera, plane)
            ok = np.isfinite(pts).all(axis=1)
            behind += int((~ok).sum())
            pts, colours = pts[ok], colours[ok]
            view = np.zeros_like(pts)
        else:
            cam_pts = triangulate_laser(pixels, camera, plane)
            behind += int((~np.isfinite(cam_pts).all(axis=1)).sum())
            pts, colours = laser_step_points(pixels, colours, cal, laser, angle, settings)
            view = np.tile(rotation_z(-angle) @ centre, (len(pts), 1))
        parts.append(PointCloud(points=pts, colors=colours, normals=None, viewpoints=view,
                                laser=np.zeros(len(pts), np.int8),
                                step=np.full(len(pts), k, np.int32)))
    cloud = PointCloud.concatenate(parts) if parts else PointCloud.empty()
    if len(cloud) == 0:
        hint = ""
        if behind > 0:
            hint = (" the camera rays meet the plane behind the camera: is the plane written "
                    "a x + b y + c z + d = 0? then negate d;")
        why = empty[0] if empty else "every point fell outside the working volume"
        raise InputError(f"no points from {len(files)} frames in {args.folder}:{hint} {why}")
    if len(cloud) >= 3:
        cloud = estimate_normals(cloud, radius_mm=2.0)
    write_ply(cloud, args.out)
    frame_note = "camera frame, unturned (no --axis)" if table is None else "turntable frame"
    say(f"{len(cloud)} points ({frame_note}) from {len(files) - len(empty)} of {len(files)} "
        f"frames written to {args.out}; {stripe_points - len(cloud)} of {stripe_points} "
        f"stripe points left out (behind the camera or outside the working volume); "
        f"{time.perf_counter() - t0:.1f} s")
    if empty:
        say(f"{len(empty)} frames without a stripe, e.g. {empty[0]}")
    return 0
