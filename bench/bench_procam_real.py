"""Phase-shift projector calibration and point clouds on SLStudio's real captures.

Run ``python bench/bench_procam_real.py`` from the repository root.  It uses
``../shared/realdata/slstudio`` (four poses of a 9x13-corner chessboard under
SLStudio's 3-step, two-frequency calibration codec on both axes; a skull under
a 10-bit Gray code of columns without inverses) and prints:

* triscan's calibration (:func:`calibration.procam_routine.solve_procam`: the
  camera from the corners on the fringes' mean image, the projector by the
  joint fit of both devices' reprojection): camera, projector and stereo
  reprojection RMS, pixels, and the σ of the projector's focal length;
* the anchor in the same process: OpenCV's pipeline as SLStudio runs it, on the
  *same* corners and projector points -- ``cv2.calibrateCamera`` for the camera
  and for the projector (its corners as a second camera), then
  ``cv2.stereoCalibrate`` with both intrinsics fixed; and SLStudio's own
  published figures for this rig (camera 0.282, projector 0.463, stereo
  0.422 px: its calibration dialog's output for these frames);
* board flatness: each pose reconstructed with the calibration
  (:func:`scanner.pipeline.capture_cloud.capture_cloud`), the RMS distance of
  the points inside the corners from their plane, in board squares and as a
  fraction of the corner grid's diagonal (14.4 squares);
* the skull: points kept, of the lit pixels, and the time.

The board's square size is not recorded, so lengths are in board squares.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration.board import BoardSpec
from calibration.board_check import board_flatness
from calibration.procam_routine import observe_capture, solve_procam
from scanner.io.capture import read_capture
from scanner.pipeline.capture_cloud import capture_cloud
from scanner.processing.structured.sequence import load_sequence
from scanner.processing.structured.texture import texture_image

SLSTUDIO = {"camera": 0.282, "projector": 0.463, "stereo": 0.422}


def _opencv_pipeline(views, size_cam, size_proj) -> dict[str, float]:
    """SLStudio's method: calibrateCamera per device, stereoCalibrate with both fixed."""
    obj = [v.detection.object_points.astype(np.float32) for v in views]
    cam = [v.detection.image_points.astype(np.float32) for v in views]
    pro = [v.projection.points.astype(np.float32) for v in views]
    rms_c, kc, dc, _, _ = cv2.calibrateCamera(obj, cam, size_cam, None, None)
    # As SLStudio does: no starting guess (OpenCV starts the principal point at the centre).
    rms_p, kp, dp, _, _ = cv2.calibrateCamera(obj, pro, size_proj, None, None)
    rms_s, *_ = cv2.stereoCalibrate(obj, cam, pro, kc, dc, kp, dp, size_cam,
                                    flags=cv2.CALIB_FIX_INTRINSIC)
    return {"camera": rms_c, "projector": rms_p, "stereo": rms_s}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path,
                    default=Path(__file__).resolve().parents[1] / ".." / "shared" / "realdata"
                    / "slstudio")
    ap.add_argument("--stride", type=int, default=1, help="board clouds: every N-th pixel")
    args = ap.parse_args()
    if not args.data.is_dir():
        print(f"bench_procam_real: no data at {args.data}", file=sys.stderr)
        return 1
    board = BoardSpec.parse("chessboard:13x9")
    seq = load_sequence("slstudio-calibration")
    poses = sorted((args.data / "calibration").glob("calseq*"))
    t0 = time.perf_counter()
    captures = [read_capture(p, seq) for p in poses]
    views = [observe_capture(c, seq, board, p.name) for c, p in zip(captures, poses, strict=True)]
    t_obs = time.perf_counter() - t0
    size_cam = views[0].image_size
    t0 = time.perf_counter()
    cal, result, notes = solve_procam(views, board, seq.projector, size_cam)
    t_solve = time.perf_counter() - t0
    q = cal.quality
    ours = {"camera": q["reprojection_rms_px"], "projector": q["projector_rms_px"],
            "stereo": q["stereo_rms_px"]}
    base = _opencv_pipeline(views, size_cam, seq.projector)
    print(f"calibration from {len(views)} poses ({t_obs:.1f} s decode + corners, "
          f"{t_solve:.1f} s solve); reprojection RMS, px:")
    print(f"  {'':10s} {'triscan':>8s} {'OpenCV pipeline':>16s} {'SLStudio':>9s}  "
          "ratio SLStudio / triscan")
    for key in ("camera", "projector", "stereo"):
        print(f"  {key:10s} {ours[key]:8.3f} {base[key]:16.3f} {SLSTUDIO[key]:9.3f}  "
              f"{SLSTUDIO[key] / ours[key]:.2f}")
    print(f"  triscan's camera RMS in the joint fit: {result.rms_camera_px:.3f} px; projector "
          f"fx {result.projector.matrix[0, 0]:.1f} ± {result.parameter_std['fx']:.1f} px")
    for n in notes:
        print(f"  note: {n}")
    print("board flatness (points inside the corners vs their plane), board squares:")
    rel = []
    for cap, pose in zip(captures, poses, strict=True):
        det = board.detect(texture_image(cap, seq))
        res = capture_cloud(cap, seq, cal, stride=args.stride)
        f = board_flatness(res.pixels, res.cloud.points, det.image_points, det.object_points)
        rel.append(f.relative)
        print(f"  {pose.name}: RMS {f.rms:.4f} (p95 {f.p95:.4f}) over {f.n_points} points = "
              f"{100 * f.relative:.3f} % of the board's {f.board_size:.1f}")
    print(f"  median {100 * float(np.median(rel)):.3f} %")
    skull_seq = load_sequence("slstudio-gray")
    skull = read_capture(args.data / "skull_gray", skull_seq)
    t0 = time.perf_counter()
    res = capture_cloud(skull, skull_seq, cal)
    print(f"skull: {res.summary()}; {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
