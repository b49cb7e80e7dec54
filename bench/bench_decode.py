"""Benchmark of Gray-code decoding on a real 42-image 1280x1024 capture.

Run ``python bench/bench_decode.py`` from the repository root.  On one core
(``cv2.setNumThreads(1)``, BLAS/OpenMP pools at one thread), images already in
memory, it prints:

* the time of :func:`scanner.processing.structured.decode_gray` (robust and
  sign-only), median and best of several runs; the same with the numpy path
  (what runs without numba, the decoder before its compiled passes);
* the incremental decoders
  (:class:`~scanner.processing.structured.incremental.IncrementalGrayDecoder` on
  the capture, ``IncrementalPhaseDecoder`` on a synthetic 1280x1024 phase
  capture), frames in ``capture_order`` (what a scan projects) and in pattern
  order: the time from the last frame to the maps (that frame's ``add()`` plus
  ``result()``), and of ``add()`` per frame;
* the anchor: OpenCV's whole-image C++ decoder
  ``cv2.structured_light.GrayCodePattern.decode()``, in the same process.  It
  only decodes stereo pairs (it returns a disparity map, not projector
  coordinates), so it is given the same capture as both cameras' views and its
  median time is halved.  As a cross-check, also the time with the second view
  all in shadow (its white image = its black image), which decodes one view and
  skips the matching;
* a check that ``decode()`` really decodes every pixel the per-pixel path does:
  with the second view a copy of the first moved right by one pixel, the
  disparity is 1 at exactly the first view's decoded pixels;
* OpenCV's per-pixel path, ``GrayCodePattern.getProjPixel`` called from Python
  for every camera pixel, plus ``decode()``'s shadow test (``|white - black| >
  black threshold``), vectorised.  By default every pixel once (about 10 s);
  ``--opencv-step N`` decodes every N-th pixel in x and y and scales the time
  by N**2, which the output says.  From it: how many pixels each decoder calls
  valid and how often they agree;
* the ratios OpenCV / triscan.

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
from scanner.processing.structured import GrayCodeSpec, decode_gray, gray_kernels  # noqa: E402
from scanner.processing.structured.incremental import (  # noqa: E402
    IncrementalGrayDecoder,
    capture_order,
)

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


def time_incremental(images: list[np.ndarray], spec: GrayCodeSpec, runs: int,
                     order: list[int]) -> tuple[float, float, float]:
    """IncrementalGrayDecoder fed in ``order``: median seconds from the last frame to the
    maps (its ``add()`` plus ``result()``), median and largest ``add()`` per frame."""
    lasts, adds = [], []
    for _ in range(runs + 1):  # the first warms the compiled code
        dec = IncrementalGrayDecoder(spec)
        for i in order[:-1]:
            t0 = time.perf_counter()
            dec.add(i, images[i])
            adds.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        dec.add(order[-1], images[order[-1]])
        dec.result()
        lasts.append(time.perf_counter() - t0)
    return statistics.median(lasts[1:]), statistics.median(adds), max(adds[len(order):])


def time_incremental_phase(runs: int, in_capture_order: bool) -> tuple[float, float, float]:
    """IncrementalPhaseDecoder on a synthetic 1280x1024 view of a 1024x768 Gray code +
    4-step phase capture, fed in ``capture_order`` or in pattern order: median seconds
    from the last frame to the maps (its ``add()`` plus ``result()``), of a whole
    ``decode_phase``; the valid share."""
    from scanner.processing.structured.incremental import IncrementalPhaseDecoder
    from scanner.processing.structured.phase import PhaseGraySpec, decode_phase

    spec = PhaseGraySpec(1024, 768, steps=4, period_px=16.0)
    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:1024, 0:1280]
    x = np.clip(np.rint(0.75 * u + 8.0 * np.sin(v / 90.0)), 0, 1023).astype(np.int32)
    y = np.clip(np.rint(0.72 * v + 10.0), 0, 767).astype(np.int32)
    images = [np.clip(20 + 0.75 * p[y, x] + rng.normal(0, 2, x.shape), 0, 255).astype(np.uint8)
              for p in spec.patterns()]
    order = capture_order(spec) if in_capture_order else list(range(spec.n_images))
    lasts, wholes = [], []
    valid = 0.0
    for _ in range(runs + 1):
        dec = IncrementalPhaseDecoder(spec)
        for i in order[:-1]:
            dec.add(i, images[i])
        t0 = time.perf_counter()
        dec.add(order[-1], images[order[-1]])
        res = dec.result()
        lasts.append(time.perf_counter() - t0)
        valid = float(res.mask.mean())
    for _ in range(max(1, runs // 2)):
        t0 = time.perf_counter()
        decode_phase(images, spec)
        wholes.append(time.perf_counter() - t0)
    return statistics.median(lasts[1:]), statistics.median(wholes), valid


def _opencv(white_threshold: int, black_threshold: int):
    gcp = cv2.structured_light.GrayCodePattern.create(1024, 768)
    gcp.setWhiteThreshold(white_threshold)
    gcp.setBlackThreshold(black_threshold)
    return gcp


def time_opencv_decode(images: list[np.ndarray], runs: int, white_threshold: int,
                       black_threshold: int) -> tuple[float, float, float, int]:
    """OpenCV decode() seconds: median of ``runs`` with the capture as both views (the
    stereo pair decode() needs), best of those, median with the second view shadowed,
    and the count of non-zero disparities the same-capture call returned."""
    gcp = _opencv(white_threshold, black_threshold)
    pats, white, black = images[:40], images[40], images[41]
    times, one_view, nonzero = [], [], 0
    for _ in range(runs):
        t0 = time.perf_counter()
        ok, disparity = gcp.decode([pats, pats], blackImages=[black, black],
                                   whiteImages=[white, white])
        times.append(time.perf_counter() - t0)
        if not ok:
            raise RuntimeError("OpenCV GrayCodePattern.decode() returned False")
        nonzero = int(np.count_nonzero(disparity))
        # The second view with white = black: every pixel of it is shadowed, so decode()
        # decodes the first view only and finds nothing to match.
        t0 = time.perf_counter()
        gcp.decode([pats, pats], blackImages=[black, black], whiteImages=[white, black])
        one_view.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), statistics.median(one_view), nonzero


def opencv_shifted_disparity(images: list[np.ndarray], white_threshold: int,
                             black_threshold: int) -> np.ndarray:
    """OpenCV decode()'s (H, W) float64 disparity map, the second view shifted by one pixel.

    The second view is the first moved right by one pixel (column 0 black, so shadowed):
    each decoded pixel's projector pixel is then seen one pixel to the right in the
    second view, and decode() writes disparity mean(x2) - mean(x1) = 1 at it; pixels it
    does not decode keep 0.  Pixels whose projector pixel is also seen in the last
    column (which has no shifted copy) get another value.
    """
    gcp = _opencv(white_threshold, black_threshold)

    def shifted(img: np.ndarray) -> np.ndarray:
        out = np.zeros_like(img)
        out[:, 1:] = img[:, :-1]
        return out

    moved = [shifted(img) for img in images]
    ok, disparity = gcp.decode([images[:40], moved[:40]], blackImages=[images[41], moved[41]],
                               whiteImages=[images[40], moved[40]])
    if not ok:
        raise RuntimeError("OpenCV GrayCodePattern.decode() returned False")
    return disparity


def time_opencv_per_pixel(images: list[np.ndarray], step: int
                          ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Seconds for OpenCV's per-pixel decode of the step grid, its valid mask, x and y."""
    gcp = _opencv(WHITE_THRESHOLD, BLACK_THRESHOLD)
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
    # decode()'s shadow mask, as its source has it: |white - black| > black threshold.
    white, black = images[40].astype(np.int16), images[41].astype(np.int16)
    valid &= (np.abs(white - black) > BLACK_THRESHOLD)[::step, ::step]
    return time.perf_counter() - t0, valid, x, y


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capture", type=Path, default=DEFAULT_CAPTURE)
    ap.add_argument("--runs", type=int, default=7, help="decodes of ours to take the median of")
    ap.add_argument("--opencv-runs", type=int, default=5,
                    help="OpenCV decode() calls to take the median of")
    ap.add_argument("--opencv-step", type=int, default=1,
                    help="decode every N-th pixel with getProjPixel and scale the time by N**2")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    spec = GrayCodeSpec(1024, 768)
    images = read_capture(args.capture, spec)
    h, w = images[0].shape[:2]
    print(f"capture {args.capture.resolve()}: {len(images)} images {w}x{h}, "
          f"projector 1024x768; one core (cv2.setNumThreads(1)); OpenCV {cv2.__version__}")

    rows = {}
    for robust in (True, False):
        med, best, mask, px, py = time_ours(images, spec, robust, args.runs)
        rows[robust] = (med, mask, px, py)
        name = "robust" if robust else "sign-only"
        print(f"  triscan decode_gray ({name:9s}): median {1e3 * med:7.1f} ms, best "
              f"{1e3 * best:7.1f} ms over {args.runs} runs; {mask.sum()} valid pixels")
    ours, ours_sign = rows[True][0], rows[False][0]
    if gray_kernels.AVAILABLE:
        # The numpy path (what runs without numba, and before the compiled passes).
        gray_kernels.AVAILABLE = False
        try:
            np_med, _, _, _, _ = time_ours(images, spec, True, args.runs)
        finally:
            gray_kernels.AVAILABLE = True
        print(f"  triscan decode_gray, numpy path (robust): median {1e3 * np_med:7.1f} ms "
              f"(compiled {np_med / ours:.1f}x faster)")
    for name, order in (("capture_order", capture_order(spec)),
                        ("pattern order", list(range(spec.n_images)))):
        last, add_med, add_max = time_incremental(images, spec, args.runs, order)
        print(f"  IncrementalGrayDecoder, frames in {name}: maps ready {1e3 * last:5.1f} ms "
              f"after the last frame (its add() + result(), median); add() median "
              f"{1e3 * add_med:4.1f} ms, largest {1e3 * add_max:4.1f} ms per frame")
    for in_order in (True, False):
        last, whole, valid = time_incremental_phase(args.runs, in_order)
        name = "capture_order" if in_order else "pattern order"
        print(f"  IncrementalPhaseDecoder (synthetic 1280x1024, 1024x768 Gray + 4-step phase, "
              f"{100 * valid:.0f} % valid), frames in {name}: maps ready {1e3 * last:5.1f} ms "
              f"after the last frame; decode_phase of the whole capture {1e3 * whole:6.1f} ms")

    thresholds = f"white threshold {WHITE_THRESHOLD}, black threshold {BLACK_THRESHOLD}"
    med2, best2, one, nonzero = time_opencv_decode(images, args.opencv_runs, WHITE_THRESHOLD,
                                          BLACK_THRESHOLD)
    half = med2 / 2.0
    print(f"  OpenCV decode(), same capture as both views: median {1e3 * med2:7.1f} ms, best "
          f"{1e3 * best2:7.1f} ms over {args.opencv_runs} runs; halved {1e3 * half:7.1f} ms "
          f"per view ({thresholds}); its disparity map has {nonzero} non-zero pixels")
    print(f"  OpenCV decode(), second view shadowed     : median {1e3 * one:7.1f} ms "
          "(one view decoded, nothing to match)")
    print(f"  ratio OpenCV decode() halved / triscan: robust {half / ours:.1f} x, "
          f"sign-only {half / ours_sign:.1f} x")
    disparity = opencv_shifted_disparity(images, WHITE_THRESHOLD, BLACK_THRESHOLD)
    cv_decoded = disparity != 0
    print(f"  decode() decodes {cv_decoded.sum()} pixels of the view (shifted-view check)")

    d_med, _, _, _ = time_opencv_decode(images, args.opencv_runs, 5, 40)
    d_decoded = opencv_shifted_disparity(images, 5, 40) != 0
    print(f"  at OpenCV's default thresholds (white 5, black 40): decode() halved "
          f"{1e3 * d_med / 2:7.1f} ms per view, {d_decoded.sum()} pixels; ratio to triscan "
          f"robust {d_med / 2 / ours:.1f} x")

    step = max(1, args.opencv_step)
    secs, cv_valid, cv_x, cv_y = time_opencv_per_pixel(images, step)
    n_calls = cv_valid.size
    full = secs * step * step
    scaled = f" (every {step}th pixel, {n_calls} calls, time x {step * step})" if step > 1 else ""
    print(f"  OpenCV getProjPixel per pixel (Python loop): {full:7.2f} s for the whole image"
          f"{scaled}; {1e6 * secs / n_calls:.1f} us per pixel; ratio to triscan robust "
          f"{full / ours:.0f} x, sign-only {full / ours_sign:.0f} x")

    sub = (slice(None, None, step), slice(None, None, step))
    if step == 1:
        # What the shifted-view decode() must give if it decodes exactly the pixels the
        # per-pixel path does: disparity 1, except where the projector pixel is also
        # seen in the last column (another value; 0 if seen only there).
        key = np.where(cv_valid, cv_y * 1024 + cv_x, -1)
        last = key[:, -1][key[:, -1] >= 0]
        touches = cv_valid & np.isin(key, last)
        expect_one = cv_valid & ~touches
        # A difference of two means in floating point: 1 to within rounding.
        bad = np.count_nonzero(np.abs(disparity[expect_one] - 1.0) > 1e-9)
        extra = np.count_nonzero(cv_decoded & ~cv_valid)
        print(f"  decode() vs getProjPixel + shadow test, every pixel: {expect_one.sum()} "
              f"pixels should have disparity 1, {bad} do not; {extra} pixels decoded by "
              f"decode() only; the other {touches.sum()} share a projector pixel with the "
              f"last column ({np.count_nonzero(touches & cv_decoded)} of them non-zero)")
    else:
        # Away from the last column the shifted-view check is exact (up to pixels sharing
        # a projector pixel with the last column).
        inner = np.ones_like(cv_valid)
        inner[:, -1] = False
        same = np.count_nonzero((cv_decoded[sub] != cv_valid) & inner)
        print(f"  decode() and getProjPixel + shadow test differ at {same} of {inner.sum()} "
              "grid pixels (last column left out)")

    med, mask, px, py = rows[True]
    both = mask[sub] & cv_valid
    agree = np.mean((px[sub] == cv_x) & (py[sub] == cv_y), where=both) if both.any() else 0.0
    print(f"  valid pixels on the grid: triscan {mask[sub].sum()}, OpenCV {cv_valid.sum()} "
          f"({thresholds}); both {both.sum()}, agreeing exactly {100 * agree:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
