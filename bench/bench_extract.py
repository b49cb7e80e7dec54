"""Benchmark of laser stripe extraction on synthetic 1280x960 BGR frame pairs.

Run ``python bench/bench_extract.py`` from the repository root.  Prints, for
:func:`scanner.processing.laser.extract_line` and the Horus-style
:func:`scanner.processing.laser.extract_line_baseline`, the frames per second on one core
(median of several repetitions) and the sub-pixel error against the known
stripe centres, with the ratios.

Frames: a textured, unevenly lit scene (red channel up to ~90 levels, so some
of it is above the baseline's threshold, as on a real desk), a curved stripe
whose width (sigma 0.9-2.5 px) and brightness (50-220 levels) vary along it,
rows without laser (occlusions), a band of reflections, a saturated band, and
read + shot noise.  A second set on a black background shows the baseline at
its best.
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


def make_scene(seed: int, textured: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One laser-on / laser-off pair and the true stripe centres.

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


def time_fps(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1.0 / statistics.median(times)


def error_stats(line: LaserLine, truth: np.ndarray) -> tuple[np.ndarray, int]:
    """Errors (px) of rows with a true centre, and the count of rows reported without one."""
    t = truth[line.rows]
    known = np.isfinite(t)
    return line.cols[known] - t[known], int(np.count_nonzero(~known))


def report(name: str, pairs: list, repeats: int) -> None:
    ours_err, base_err, ours_false, base_false, n_truth = [], [], 0, 0, 0
    ours_fps, base_fps = [], []
    for on, off, truth in pairs:
        ours = extract_line(on, off)
        base = extract_line_baseline(on)
        e, f = error_stats(ours, truth)
        ours_err.append(e)
        ours_false += f
        e, f = error_stats(base, truth)
        base_err.append(e)
        base_false += f
        n_truth += int(np.count_nonzero(np.isfinite(truth)))
        if repeats:
            ours_fps.append(time_fps(lambda on=on, off=off: extract_line(on, off), repeats))
            base_fps.append(time_fps(lambda on=on: extract_line_baseline(on), repeats))
    eo, eb = np.concatenate(ours_err), np.concatenate(base_err)

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")

    print(f"\n== {name}: {len(pairs)} frame pairs {W}x{H} BGR uint8 ==")
    if repeats:
        fo, fb = statistics.median(ours_fps), statistics.median(base_fps)
        print(
            f"speed, 1 core   extract_line {fo:8.1f} frames/s   baseline {fb:8.1f} frames/s"
            f"   ratio {fo / fb:5.2f}"
        )
    ro, rb = rms(eo), rms(eb)
    io, ib = eo[np.abs(eo) < 2.0], eb[np.abs(eb) < 2.0]
    print(
        f"RMS error       extract_line {ro:8.4f} px         baseline {rb:8.4f} px"
        f"         ratio {rb / ro:6.1f}x"
    )
    print(
        f"RMS, |err|<2px  extract_line {rms(io):8.4f} px         baseline {rms(ib):8.4f} px"
        f"         ratio {rms(ib) / rms(io):6.1f}x"
    )
    print(
        f"rows found      extract_line {eo.size:5d} / {n_truth}"
        f"        baseline {eb.size:5d} / {n_truth}"
    )
    print(
        f"outliers >2 px  extract_line {eo.size - io.size:5d}"
        f"              baseline {eb.size - ib.size:5d}"
    )
    print(
        f"rows reported without laser or ambiguous: extract_line {ours_false}, "
        f"baseline {base_false}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=6, help="frame pairs per scene type")
    parser.add_argument("--repeats", type=int, default=15, help="timed runs per frame pair")
    args = parser.parse_args()

    cv2.setNumThreads(1)
    textured = [make_scene(seed, textured=True) for seed in range(args.pairs)]
    dark = [make_scene(100 + seed, textured=False) for seed in range(args.pairs)]
    report("textured scene (timed)", textured, args.repeats)
    report("black background (baseline at its best)", dark, 0)


if __name__ == "__main__":
    main()
