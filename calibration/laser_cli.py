"""``triscan calibrate laser``: a laser plane from photographs of the board with the
stripe on it (single frames, no laser-off frame).

``triscan calibrate laser DIR --board chessboard:9x6:15mm --intrinsics cam.yaml
--laser-colour green --out plane.txt`` reads every image of DIR (or ``--frames
GLOB``), fits the plane (:func:`calibration.laser_photos.fit_laser_photos`) and
writes it:

* ``--out FILE.txt`` (or any suffix but ``.json``): one line ``a b c d``, the
  plane ``a x + b y + c z = d`` in the camera frame, mm, unit normal,
  ``d >= 0`` (what ``triscan laser-cloud --plane FILE`` reads);
* ``--out FILE.json``: a triscan calibration with the laser ``--name`` added
  or replaced; the other parts come from ``--calibration FILE.json``, else
  ``--camera FILE.json``, else the existing ``--out`` file.

The camera is ``--intrinsics`` (OpenCV FileStorage YAML) or the camera of
``--camera`` / ``--calibration``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from scanner.errors import InputError

__all__ = ["add_laser_options", "cmd_calibrate_laser"]

_DEFAULT_OUT = Path("calibration.json")


def say(line: str) -> None:
    """One line for the user on stderr (stdout holds the plane)."""
    print(line, file=sys.stderr)


def add_laser_options(cal: argparse.ArgumentParser) -> None:
    """Add the options of ``calibrate laser`` to the ``calibrate`` parser."""
    cal.add_argument("--intrinsics", type=Path, metavar="FILE.yaml",
                     help="'calibrate laser': camera intrinsics as OpenCV FileStorage YAML/XML "
                          "(or take them from --camera/--calibration FILE.json)")
    cal.add_argument("--laser-colour", choices=("red", "green", "blue"), default="red",
                     help="'calibrate laser': the laser's colour (default red)")
    cal.add_argument("--name", default="laser", metavar="NAME",
                     help="'calibrate laser': the laser's name in a .json --out (default laser)")


def _camera(args: argparse.Namespace, size: tuple[int, int]):
    from scanner.io.calibration_file import Calibration
    from scanner.io.thirdparty import read_opencv_intrinsics

    if args.intrinsics is not None:
        return read_opencv_intrinsics(args.intrinsics, image_size=size)
    for path in (args.camera, args.calibration):
        if path is not None:
            return Calibration.load(path).camera
    raise InputError("calibrate laser needs the camera: --intrinsics FILE.yaml, or --camera "
                     "FILE.json")


def _read_photos(folder: Path, pattern: str) -> list:
    import cv2

    from scanner.io.thirdparty import IMAGE_SUFFIXES, natural_key

    if not folder.is_dir():
        raise InputError(f"calibrate laser: photo folder {folder} does not exist")
    files = [p for p in folder.glob(pattern or "*") if p.is_file()
             and p.suffix.lower() in IMAGE_SUFFIXES]
    if not files:
        raise InputError(f"calibrate laser: no images matching {pattern!r} in {folder}")
    photos = []
    for p in sorted(files, key=lambda q: natural_key(q.name)):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"calibrate laser: cannot read photo {p} as an image")
        photos.append((p.name, img))
    return photos


def cmd_calibrate_laser(args: argparse.Namespace, folders: list[str]) -> int:
    """``triscan calibrate laser DIR``: fit the plane, print it and write ``--out``."""
    from calibration.board import BoardSpec
    from calibration.laser_photos import fit_laser_photos
    from scanner.io.calibration_file import Calibration, LaserCalibration
    from scanner.io.thirdparty import format_plane

    if len(folders) != 1:
        raise InputError("calibrate laser takes one folder of board photographs")
    out = args.out
    base_path = args.calibration or args.camera
    if out == _DEFAULT_OUT and base_path is None and not out.exists():
        out = Path("laser-plane.txt")  # no calibration to add the laser to: the plane alone
    as_json = out.suffix.lower() == ".json"
    if not out.parent.is_dir():
        raise InputError(f"--out {out}: folder {out.parent} does not exist")
    if as_json and base_path is None:
        if not out.exists():
            raise InputError(f"--out {out}: a calibration file needs the rest of a calibration "
                             "(--calibration or --camera FILE.json); or write the plane alone "
                             "with --out plane.txt")
        base_path = out
    board = BoardSpec.parse(args.board or "chessboard:9x6:15mm")
    if board.square_mm is None or not board.square_mm > 0:
        raise InputError(f"calibrate laser: the board {board} needs its square size in mm")
    photos = _read_photos(Path(folders[0]), args.frames)
    h, w = photos[0][1].shape[:2]
    camera = _camera(args, (w, h))
    fit = fit_laser_photos(photos, board, camera, args.laser_colour)
    for name, why in fit.rejected:
        say(f"photo {name} not used: {why}")
    std = (f"; std normal {fit.normal_std_deg:.3f} deg, d {fit.distance_std_mm:.2f} mm "
           "(jackknife over the photos)" if fit.normal_std_deg == fit.normal_std_deg else "")
    say(f"laser plane from {len(fit.used)} of {len(fit.photos)} photos: {fit.points} points "
        f"({fit.outliers} outliers), residual {fit.rms_mm:.3f} mm RMS{std}")
    text = format_plane(fit.plane)
    print(text)
    if not as_json:
        try:
            out.write_text(f"# a b c d: a x + b y + c z = d, camera frame, mm "
                           f"({args.laser_colour} laser, {len(fit.used)} photos, RMS "
                           f"{fit.rms_mm:.3f} mm)\n{text}\n")
        except OSError as exc:
            raise InputError(f"cannot write {out}: {exc.strerror}") from None
        say(f"plane written to {out}")
        return 0
    base = Calibration.load(base_path)
    if args.intrinsics is not None:
        base = dataclasses.replace(base, camera=camera)
    old = {las.name: las for las in base.lasers}
    used_outputs = {las.output for las in base.lasers if las.name != args.name}
    output = old[args.name].output if args.name in old else \
        next((k for k in range(4) if k not in used_outputs), None)
    if output is None:
        raise InputError(f"{base_path} already has 4 lasers; replace one with --name")
    laser = LaserCalibration(args.name, output, fit.plane, fit.rms_mm)
    lasers = tuple(laser if las.name == args.name else las for las in base.lasers)
    if args.name not in old:
        lasers = (*lasers, laser)
    quality = dict(base.quality) | {f"laser_{args.name}_residual_mm": fit.rms_mm}
    dataclasses.replace(base, lasers=lasers, quality=quality).save(out)
    say(f"laser {args.name!r} (output {output}) {'replaced' if args.name in old else 'added'} "
        f"in {out}")
    return 0
