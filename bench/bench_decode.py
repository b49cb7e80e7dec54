"""Benchmark of Gray-code decoding on a real 42-image 1280x1024 capture.

Run ``python bench/bench_decode.py`` from the repository root.  On one core
(``cv2.setNumThreads(1)``, BLAS/OpenMP pools at one thread) it prints:

* the time of :func:`scanner.processing.structured.decode_gray` (robust and sign-only),
  median and best of several runs, images already in memory;
* the time of OpenCV's decoding of the same capture in the same process:
  ``GrayCodePattern.getProjPixel`` called for every camera pixel (OpenCV's
  Python API has no whole-image Gray-code decode; its ``decode()`` needs a
  stereo pair), plus the white/black shadow test, vectorised, the way
  OpenCV's ``decode()`` applies it.  By default every pixel is decoded once
  (about 20 s); ``--opencv-step N`` decodes every N-th pixel in x and y and
  scales the time by N**2, which the output says;
* the ratio, and how many pixels each calls valid and how often they agree.

The capture is ``../shared/realdata/procam-graycode/capture_0`` unless
``--capture`` names another folder (a 1024x768-projector Gray-code capture).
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

from scanner.io.capture import read_capture  # noqa: E402
from scanner.processing.structured import GrayCodeSpec, decode_gray  # noqa: E402

DEFAULT_CAPTURE = (Path(__file__).resolve().parents[1] / ".." / "shared" / "realdata"
                   / "procam-graycode" / "capture_0")
WHITE_THRESHOLD = 5   # OpenCV's default
BLACK_THRESHOLD = 10  # OpenCV's default is 40; the board's black squares have white-black ~10


def time_ours(images: list[np.ndarray], spec: GrayCodeSpec, robust: bool, runs: int
              ) -> tuple[float, float, np.ndarray, np.ndarray, np.ndarray]:
    """Median and best seconds of ``runs`` decodes, and the last result's mask, x, y."""
    decode_gray(images, spec, robust=robust)  # warm caches and allocator
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        res = decode_gray(images, spec, robust=robust)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), res.mask, res.proj_x, res.proj_y


def time_opencv(images: list[np.ndarray], step: int
                ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Seconds for OpenCV's per-pixel decode of the step grid, its valid mask, x and y."""
    gcp = cv2.structured_light.GrayCodePattern.create(1024, 768)
    gcp.setWhiteThreshold(WHITE_THRESHOLD)
    gcp.setBlackThreshold(BLACK_THRESHOLD)
    patterns = images[:40]
    h, w = images[0].shape[:2]
    vs, us = range(0, h, step), range(0, w, step)
    valid = np.zeros((len(vs), len(us)), bool)
    x = np.zeros((len(vs), len(us)), np.int32)
    y = np.zeros_like(x)
    t0 = time.perf_counter()
    for i, v in enumerate(vs):
        for j, u in enumerate(us):
            err, (px, py) = gcp.getProjPixel(patterns, u, v)
            valid[i, j] = not err
            x[i, j], y[i, j] = px, py
    white, black = images[40].astype(np.int16), images[41].astype(np.int16)
    valid &= (white - black > BLACK_THRESHOLD)[::step, ::step]
    return time.perf_counter() - t0, valid, x, y


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capture", type=Path, default=DEFAULT_CAPTURE)
    ap.add_argument("--runs", type=int, default=7, help="decodes of ours to take the median of")
    ap.add_argument("--opencv-step", type=int, default=1,
                    help="decode every N-th pixel with OpenCV and scale the time by N**2")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    spec = GrayCodeSpec(1024, 768)
    images = read_capture(args.capture, spec)
    h, w = images[0].shape[:2]
    print(f"capture {args.capture.resolve()}: {len(images)} images {w}x{h}, "
          f"projector 1024x768; one core (cv2.setNumThreads(1))")

    rows = {}
    for robust in (True, False):
        med, best, mask, px, py = time_ours(images, spec, robust, args.runs)
        rows[robust] = (med, mask, px, py)
        name = "robust" if robust else "sign-only"
        print(f"  triscan decode_gray ({name:9s}): median {1e3 * med:7.1f} ms, best "
              f"{1e3 * best:7.1f} ms over {args.runs} runs; {mask.sum()} valid pixels")

    step = max(1, args.opencv_step)
    secs, cv_valid, cv_x, cv_y = time_opencv(images, step)
    n_calls = cv_valid.size
    full = secs * step * step
    scaled = f" (every {step}th pixel, {n_calls} calls, time x {step * step})" if step > 1 else ""
    print(f"  OpenCV getProjPixel per pixel  : {full:7.2f} s for the whole image{scaled}; "
          f"{1e6 * secs / n_calls:.1f} us per pixel")

    med, mask, px, py = rows[True]
    sub = (slice(None, None, step), slice(None, None, step))
    both = mask[sub] & cv_valid
    agree = np.mean((px[sub] == cv_x) & (py[sub] == cv_y), where=both) if both.any() else 0.0
    print(f"  ratio OpenCV / triscan (robust): {full / med:7.0f} x; "
          f"sign-only: {full / rows[False][0]:.0f} x")
    print(f"  valid pixels on the grid: triscan {mask[sub].sum()}, OpenCV {cv_valid.sum()} "
          f"(white threshold {WHITE_THRESHOLD}, black threshold {BLACK_THRESHOLD}); "
          f"both {both.sum()}, agreeing exactly {100 * agree:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
