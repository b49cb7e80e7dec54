"""Benchmark of laser stripe extraction on synthetic 1280x960 BGR frame pairs.

Run ``python bench/bench_extract.py`` from the repository root.  Prints, for
:func:`scanner.processing.laser.extract_line` and for Horus' own method
(:func:`scanner.processing.laser.extract_line_baseline`), the frames per second
on one core (median of several repetitions) and the sub-pixel error against the
known stripe centres, with the ratios to the Horus baseline run in the same
process.  Horus rows:

* ``Horus`` (the anchor): Horus' scanning defaults as Horus runs them, laser-off
  frame subtracted ("remove background" on), threshold 50, 5x5 box blur,
  window +-8 px, centre of mass, SGF refinement along the rows;
* ``Horus, no SGF``: the same with Horus' refinement "None";
* ``Horus, raw frame``: "remove background" off (the laser-on frame alone).

Frames: a textured, unevenly lit scene (red channel up to ~90 levels, so some
of it is above the baseline's threshold, as on a real desk), a smooth curved
stripe (a continuous surface) whose width (sigma 0.9-2.5 px) and brightness
(50-220 levels) vary along it, rows without laser (occlusions), a band of
reflections, a saturated band, and read + shot noise.  A second set on a black
background shows the baseline at its best.  ``--jitter`` adds an independent
random sub-pixel offset to each row's true centre (the benchmark before
2026-12-16): no real surface does that, and it penalises Horus' row-averaging
blur and SGF, which assume a continuous stripe.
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
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scanner.processing.laser import LaserLine, extract_line, extract_line_baseline  # noqa: E402

H, W = 960, 1280


def make_scene(seed: int, textured: bool, jitter: bool = False
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One laser-on / laser-off pair and the true stripe centres.

    ``jitter`` adds an independent uniform [-0.5, 0.5) px offset to each row's centre.

    Returns
    -------
    on, off : (960, 1280, 3) uint8 arrays
        BGR frames.
    centres : (960,) float64 array
        True stripe column per row, pixels; NaN where the laser is absent or a
        row is ambiguous by construction (a reflection as bright as the stripe).
    """
    rng = np.random.default_rng(seed)
    v = np.arange(H, dtype=np.float64)
    x = np.arange(W, dtype=np.float64)

    if textured:
        # Low-frequency shading times albedo blobs plus fine texture: a cluttered desk.
        blobs = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 25)
        blobs = (blobs - blobs.min()) / (blobs.max() - blobs.min())
        shade = 0.6 + 0.4 * np.cos((x[None, :] - 500.0) / 700.0) * np.cos((v[:, None] - 400) / 900)
        fine = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 1.2)
        red = shade * (15.0 + 60.0 * blobs + 25.0 * fine)
        bgr_off = np.stack([0.7 * red, 0.9 * red, red], axis=-1)
    else:
        bgr_off = np.full((H, W, 3), 3.0)

    # A curved object profile with a random sub-pixel part.
    centres = 640.0 + 90.0 * np.sin(v / 150.0 + seed) + 25.0 * np.cos(v / 47.0)
    if jitter:
        centres = np.round(centres) + rng.uniform(-0.5, 0.5, H)
    sigma = 0.9 + 1.6 * (0.5 + 0.5 * np.sin(v / 210.0 + 2 * seed))
    amp = 50.0 + 170.0 * (0.5 + 0.5 * np.cos(v / 90.0 + seed))
    present = np.ones(H, bool)
    present[:60] = False
    present[420:450] = False
    present[920:] = False
    amp[600:620] = 900.0  # specular highlight: saturated, flat-topped stripe

    laser = amp[:, None] * np.exp(-0.5 * ((x[None, :] - centres[:, None]) / sigma[:, None]) ** 2)
    laser[~present] = 0.0
    # Reflections off the turntable: weak ones (harmless) and strong ones (ambiguous rows).
    weak, strong = slice(300, 330), slice(700, 720)
    for rows, ratio in ((weak, 0.3), (strong, 0.9)):
        c2 = centres[rows] + 55.0
        laser[rows] += (ratio * amp[rows])[:, None] * np.exp(
            -0.5 * ((x[None, :] - c2[:, None]) / 2.5) ** 2
        )
    truth = np.where(present, centres, np.nan)
    truth[strong] = np.nan

    bgr_on = bgr_off.copy()
    bgr_on[..., 2] += laser
    bgr_on[..., 1] += 0.08 * laser

    def sensor(img: np.ndarray) -> np.ndarray:
        # Read noise 2 levels plus shot noise (variance proportional to signal).
        noisy = img + rng.standard_normal(img.shape, dtype=np.float32) * np.sqrt(4.0 + 0.1 * img)
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    return sensor(bgr_on), sensor(bgr_off), truth


def time_fps(fns: list[Callable[[], object]], repeats: int) -> list[float]:
    """Frames per second of each of ``fns``: 1 / median of ``repeats`` timed calls.

    The calls are interleaved (one of each per round), so a change in the machine's
    load during the run affects every method alike and the ratios stay fair.
    """
    for fn in fns:
        fn()  # warm-up
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return [1.0 / statistics.median(t) for t in times]


def error_stats(line: LaserLine, truth: np.ndarray) -> tuple[np.ndarray, int]:
    """Errors (px) of rows with a true centre, and the count of rows reported without one."""
    t = truth[line.rows]
    known = np.isfinite(t)
    return line.cols[known] - t[known], int(np.count_nonzero(~known))


def _methods() -> list[tuple[str, Callable[[np.ndarray, np.ndarray], LaserLine]]]:
    """(name, extractor(on, off)); the first Horus row is the anchor of the ratios."""
    return [
        ("triscan extract_line", extract_line),
        ("Horus (off subtracted, defaults)", lambda on, off: extract_line_baseline(on, off)),
        ("Horus, no SGF", lambda on, off: extract_line_baseline(on, off, refinement="none")),
        ("Horus, raw frame (no off)", lambda on, off: extract_line_baseline(on)),
    ]


def report(name: str, pairs: list, repeats: int) -> None:
    methods = _methods()
    errs: list[list[np.ndarray]] = [[] for _ in methods]
    false = [0] * len(methods)
    fps: list[list[float]] = [[] for _ in methods]
    n_truth = 0
    for on, off, truth in pairs:
        n_truth += int(np.count_nonzero(np.isfinite(truth)))
        for k, (_, fn) in enumerate(methods):
            e, f = error_stats(fn(on, off), truth)
            errs[k].append(e)
            false[k] += f
        if repeats:
            calls = [lambda fn=fn, on=on, off=off: fn(on, off) for _, fn in methods]
            for k, f in enumerate(time_fps(calls, repeats)):
                fps[k].append(f)

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")

    print(f"\n== {name}: {len(pairs)} frame pairs {W}x{H} BGR uint8 ==")
    head = "| method | RMS px | RMS, abs err < 2 px | rows found | outliers > 2 px | false rows |"
    if repeats:
        head += " frames/s (1 core) |"
    print(head)
    print("|---" * (head.count("|") - 1) + "|")
    stats = []
    for k, (label, _) in enumerate(methods):
        e = np.concatenate(errs[k])
        inl = e[np.abs(e) < 2.0]
        stats.append((rms(e), rms(inl), statistics.median(fps[k]) if repeats else None))
        line = (f"| {label} | {rms(e):.4f} | {rms(inl):.4f} | {e.size} / {n_truth} | "
                f"{e.size - inl.size} | {false[k]} |")
        if repeats:
            line += f" {stats[k][2]:.1f} |"
        print(line)
    (ro, rio, fo), (rb, rib, fb) = stats[0], stats[1]
    msg = f"ratio Horus / triscan: RMS {rb / ro:.1f}x, RMS of |err| < 2 px {rib / rio:.1f}x"
    if repeats:
        msg += f"; speed triscan / Horus {fo / fb:.2f}"
    print(msg)
    for k in (2, 3):
        print(f"ratio {methods[k][0]} / triscan: RMS {stats[k][0] / ro:.1f}x, "
              f"RMS of |err| < 2 px {stats[k][1] / rio:.1f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=6, help="frame pairs per scene type")
    parser.add_argument("--repeats", type=int, default=15, help="timed runs per frame pair")
    parser.add_argument("--jitter", action="store_true",
                        help="random sub-pixel offset per row in the true centres")
    args = parser.parse_args()

    cv2.setNumThreads(1)
    textured = [make_scene(seed, True, args.jitter) for seed in range(args.pairs)]
    dark = [make_scene(100 + seed, False, args.jitter) for seed in range(args.pairs)]
    jit = ", per-row jitter" if args.jitter else ""
    report(f"textured scene (timed){jit}", textured, args.repeats)
    report(f"black background (baseline at its best){jit}", dark, 0)


if __name__ == "__main__":
    main()
