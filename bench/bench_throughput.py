"""Throughput of laser stripe extraction on rendered scan frames, one core.

Run ``python bench/bench_throughput.py`` from the repository root (about 20 s).

The simulator renders the ``vase`` (``--object``, ``--material``) under
``--realism`` (default ``webcam``: speckle, MJPG 4:2:2, vignetting, depth of
field, the semi-glossy table) at 1280x960, ``--angles`` table angles, each with
a laser-off frame and one laser-on frame per laser.  Frames stay in memory;
:func:`scanner.processing.laser.extract_line` (default ``LineParams``) is then
timed on every (on, off) pair in turn, so each call reads frames that are not
in the cache (as frames fresh from a camera), ``--repeats`` rounds.  Printed:
the median time per frame, frames/s, and the ratio to the camera's 30 frames/s
(the issue asks for at least 10x).  One core: ``cv2.setNumThreads(1)`` and
BLAS/OpenMP pools at one thread.
"""

from __future__ import annotations

import os

# One core: keep BLAS/OpenMP pools from spreading the work.  Must precede numpy's import.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scanner.processing.laser import extract_line  # noqa: E402

CAMERA_FPS = 30.0


def render_pairs(realism: str, obj: str, material: str, angles: int, seed: int
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(on, off) pairs of (960, 1280, 3) uint8 BGR frames, two per table angle."""
    import scanner

    rig = scanner.open_rig(scanner.SimulatorOptions(
        object=obj, realism=realism, material=material, seed=seed))
    pairs = []
    try:
        for angle in np.linspace(0.0, 360.0, angles, endpoint=False) + 7.0:
            off = rig.renderer.render(angle, (False, False))
            for i in range(2):
                pairs.append((rig.renderer.render(angle, tuple(k == i for k in range(2))), off))
    finally:
        rig.release()
    return pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--realism", default="webcam", choices=("webcam", "ideal"))
    parser.add_argument("--object", default="vase")
    parser.add_argument("--material", default="matte")
    parser.add_argument("--angles", type=int, default=4, help="table angles (2 pairs each)")
    parser.add_argument("--repeats", type=int, default=25, help="timed rounds over the pairs")
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()

    cv2.setNumThreads(1)
    pairs = render_pairs(args.realism, args.object, args.material, args.angles, args.seed)
    h, w = pairs[0][0].shape[:2]
    points = [len(extract_line(on, off)) for on, off in pairs]  # also the warm-up
    times = []
    for _ in range(args.repeats):
        for on, off in pairs:
            t0 = time.perf_counter()
            extract_line(on, off)
            times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    print(f"extract_line, {len(pairs)} {w}x{h} {args.realism} frame pairs ({args.object}, "
          f"{args.material}, {statistics.mean(points):.0f} points/frame), one core, "
          f"median of {len(times)} calls:")
    print(f"{t * 1e3:.2f} ms/frame = {1.0 / t:.0f} frames/s = "
          f"{1.0 / t / CAMERA_FPS:.1f}x the camera's {CAMERA_FPS:.0f} frames/s")


if __name__ == "__main__":
    main()
