"""Benchmark of laser stripe extraction: per-point errors on rendered frames, and synthetic frames.

Run ``python bench/bench_extract.py`` from the repository root (about 3 minutes).

Rendered frames (the default)
-----------------------------
The simulator renders the ``vase`` (``--object``) in each material of
``--materials`` under ``--realism`` (``webcam``: speckle, MJPG 4:2:2, vignetting,
depth of field, the semi-glossy table; ``ideal``: the method's floor) at
``--angles`` table angles, both lasers: a laser-off frame and one laser-on frame
per laser.  Each method's stripe pixels are triangulated with the exact
calibration into the object frame (points in the working volume, z >= 0.5 mm),
and each point's error is its distance from the true mesh.  Per frame: RMS and
95th percentile of the points' errors; printed: their medians over the frames,
the points per frame, and the speckle limit of Dorsch, Haeusler & Herrmann
(:func:`sim.realism.dorsch_limit_mm`) for the rig's lens, wavelength, distance
and triangulation angle at the frame's points.  Methods:

* ``old``: :func:`extract_line` as before 2026-12-16, one independent centre per
  image row (``LineParams(along_sigma=0)``);
* ``new``: :func:`extract_line` with the defaults: centres smoothed along the
  stripe by a local linear fit over ``along_sigma = 3`` rows, the 1.5-row fit
  kept where the two differ by more than 0.2 px (edges, corners);
* ``new+subsurface``: with ``LineParams(subsurface=True)``, the correction for
  translucent materials (opt-in);
* ``Horus``: Horus' scanning defaults (:func:`extract_line_baseline`: laser-off
  frame subtracted, threshold 50, centre of mass, its Savitzky-Golay smoothing);
  its pixels are triangulated with triscan's lens model like the others, so the
  columns compare line finders alone (Horus itself does not undistort: see
  ``bench/bench_realism.py`` for Horus as it scans).

The table also gives Horus against ``new`` on the rows both report (Horus
drops dim and slanted rows), and the share of points more than 0.3 mm off.

Measured (2026-12-16, vase, 12 angles x 2 lasers, seed 3, about 1 minute per
realism; median over the 24 frames of the per-frame RMS / p95 point error, mm;
the Dorsch limit at the frames' points is 0.057 mm, 0.069 mm at the table
centre):

============ ============= ============= ============= ============= ========= =========
webcam       old           new           new+subsurf.  Horus         new/limit Horus/new
============ ============= ============= ============= ============= ========= =========
matte        0.051 / 0.100 0.032 / 0.062 0.129 / 0.168 0.039 / 0.078 0.56      1.23
glossy       0.054 / 0.104 0.035 / 0.067 0.131 / 0.176 0.044 / 0.085 0.62      1.24
translucent  0.309 / 0.442 0.302 / 0.378 0.133 / 0.198 0.241 / 0.350 (2.3)     (1.8)
dark         0.067 / 0.131 0.038 / 0.075 0.132 / 0.195 0.069 / 0.126 0.66      1.83
============ ============= ============= ============= ============= ========= =========

(translucent: new+subsurface over the limit, and Horus over it; re-measured after the
simulator stopped counting the subsurface light twice under speckle, which had
made the raw shift 0.44 mm and the corrected 0.10 mm.)

============ ============= ============= ============= =============
ideal        old           new           new+subsurf.  Horus
============ ============= ============= ============= =============
matte        0.016 / 0.033 0.015 / 0.029 0.102 / 0.116 0.026 / 0.057
glossy       0.021 / 0.042 0.020 / 0.043 0.102 / 0.119 0.029 / 0.063
translucent  0.266 / 0.314 0.266 / 0.305 0.149 / 0.183 0.198 / 0.287
dark         0.023 / 0.045 0.014 / 0.027 0.102 / 0.126 0.032 / 0.058
============ ============= ============= ============= =============

Star (sharp edges), matte: webcam 0.060 / 0.117 -> 0.048 / 0.090 (Horus 0.048 /
0.080 on 189 of 309 points per frame; 1.17x ``new`` on the same rows, 6
angles); ideal 0.034 / 0.063 -> 0.030 / 0.044 (Horus 0.028 / 0.032 on 188 of
327).  Horus finds 9-14 of the dark vase's ~530 points per frame (its
threshold of 50 levels).  Errors are distances to the surface, along its
normal, so a per-row centre can be under the per-point limit, which is along
the line of sight.  Synthetic frames (``--synthetic``): 0.082 -> 0.043 px
(textured), 0.057 -> 0.040 px (black); with ``--jitter`` 0.36 px (no surface
jitters per row; use ``LineParams(along_sigma=0)`` there).  The smoothing costs
0.1 ms of 4.2 ms per frame.

What helped, what did not (webcam matte vase unless said; * = 6 angles):

* Smoothing the centres along the stripe, a local linear fit (unlike a moving
  average, straight slanted stripes stay unbiased, also at run ends): 0.054 ->
  0.046 / 0.041 / 0.038 / 0.036 mm for sigma 1 / 1.5 / 2 / 3 rows; dark 0.067
  -> 0.050 (1.5); glossy cube 0.042 -> 0.032 (1.5).  But the ideal star 0.034
  -> 0.029 / 0.030 / 0.033 / 0.042: wide fits round its edges off.
* Hence two fits, the wide one replaced by the narrow one where they differ by
  more than a tolerance (*): sigma 3 / 1.5 / 0.2 px: 0.033 (dark 0.041, glossy
  cube 0.027, webcam star 0.050, ideal star 0.030 / p95 0.043); 4 / 1.5 / 0.2:
  0.031 but ideal star 0.031 / 0.046; 3 / 1.5 / 0.3: ideal star 0.033; 2.5 /
  1.5 / 0.2: 0.035; 2.5 / 1.0 / 0.1: 0.039.  The cost: curvature bias
  ``u'' sigma**2 / 2``, 0.03 px on a stripe bending 6 px over 30 rows.
* Subsurface correction (centroid minus the exponential tail's mean from the
  third moment, the median of each run): translucent 0.44 -> 0.10 mm (0.30 ->
  0.13 mm once the simulator's double-counted subsurface light was fixed).  The
  frame's median instead: 0.127; per row, no median: 0.24; rows with a
  saturated peak left uncorrected: 0.22.  A plain centroid is no better than
  the Gaussian fit (0.43-0.50).  On opaque materials the cube root of a
  small third moment gives a false 0.3-0.8 px shift (matte 0.032 -> 0.129,
  ideal 0.015 -> 0.102), and neither the skewness (0.04-0.12 translucent,
  0.00-0.07 matte) nor the tail (|tau| 1.0-1.5 px against 0.2-0.8) separates
  the two safely: opt-in.
* Centroid across the stripe instead of the log-parabola fit (*): 0.054 ->
  0.049 (+-5 px), 0.054 (+-8 px), 0.050 (+-FWHM), 0.053 (+-1.5 FWHM), but ideal
  vase 0.016 -> 0.022, ideal star 0.034 -> 0.046: not taken.  A floor at 20 %
  of the peak: 0.052.
* Channels (*): luma weights (0.114, 0.587, 0.299) 0.065 (dark 0.121); R + 0.5
  G 0.053 (dark 0.081); red alone 0.054 (dark 0.078): red kept.  MJPG's
  chroma is at half horizontal resolution, but the laser's signal is mostly
  in Cr; luma carries 0.3 of it with all of Y's quantisation noise.
* Blurring the difference image along the columns (sigma 2 rows) before the
  fit: 0.036, like smoothing the centres, but it widens slanted stripes;
  smoothing the centres is cheaper.
* Secondary stripes from the glossy table: none of the glossy vase's points is
  0.3 mm off (p95 0.067 against matte's 0.062); the reflection test
  (``secondary_ratio``) and run filter already keep them out: nothing added.

Synthetic frames (``--synthetic``)
----------------------------------
Prints, for :func:`scanner.processing.laser.extract_line` and for Horus' own method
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
2026-12-16): no real surface does that, and it penalises every smoothing along
the stripe (Horus' row-averaging blur and SGF, and ``extract_line``'s
``along_sigma``), which assume a continuous stripe.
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

from scanner.processing.laser import (  # noqa: E402
    LaserLine,
    LineParams,
    extract_line,
    extract_line_baseline,
)

Extractor = Callable[[np.ndarray, np.ndarray], LaserLine]


def rendered_methods() -> list[tuple[str, Extractor]]:
    """(name, extractor(on, off)) compared on rendered frames; ``new`` is the anchor."""
    per_row = LineParams(along_sigma=0.0)
    subsurface = LineParams(subsurface=True)
    return [
        ("old", lambda on, off: extract_line(on, off, per_row)),
        ("new", extract_line),
        ("new+subsurface", lambda on, off: extract_line(on, off, subsurface)),
        ("Horus", lambda on, off: extract_line_baseline(on, off)),
    ]


def frame_errors(realism: str, obj: str, material: str, angles: int, seed: int,
                 methods: list[tuple[str, Extractor]]
                 ) -> tuple[list[list[np.ndarray]], list[list[np.ndarray]], list[float]]:
    """Per-point errors of each method on each rendered frame, and the speckle limit.

    Returns
    -------
    errors : list (per method) of list (per frame) of (N,) float64 arrays
        Distances of the frame's points from the true surface, mm.
    rows : list (per method) of list (per frame) of (N,) int64 arrays
        Image row of each of those points.
    limits : list of float
        Dorsch's speckle limit per frame (at the frame's points), mm.
    """
    import scanner
    from scanner.processing.triangulate import camera_to_object, triangulate_laser
    from sim.realism import dorsch_limit_mm
    from sim.truth import surface_distances

    rig = scanner.open_rig(scanner.SimulatorOptions(
        object=obj, realism=realism, material=material, seed=seed))
    try:
        cal = rig.exact_calibration()
        truth = rig.rig
        optics = truth.optics
        errors: list[list[np.ndarray]] = [[] for _ in methods]
        rows: list[list[np.ndarray]] = [[] for _ in methods]
        limits: list[float] = []
        for angle in np.linspace(0.0, 360.0, angles, endpoint=False) + 7.0:
            off = rig.renderer.render(angle, (False, False))
            ons = [rig.renderer.render(angle, tuple(k == i for k in range(2))) for i in range(2)]
            for on, las, spec in zip(ons, cal.lasers, truth.lasers, strict=True):
                pts_all = []
                for m, (_, fn) in enumerate(methods):
                    line = fn(on, off)
                    cam = triangulate_laser(line.pixels, cal.camera, las.plane)
                    pts = camera_to_object(cam, cal.table_to_camera, angle)
                    keep = (np.isfinite(pts).all(axis=1) & (pts[:, 2] >= 0.5)
                            & (np.hypot(pts[:, 0], pts[:, 1]) <= 100.0))
                    errors[m].append(surface_distances(rig.obj, pts[keep]))
                    rows[m].append(line.rows[keep])
                    pts_all.append(cam[keep])
                # The limit at the frame's points (new method's): distance and the angle
                # between the lines of sight of camera and laser.
                p = pts_all[1] if len(pts_all[1]) else np.array([[0.0, 0.0, 300.0]])
                p_table = cal.table_to_camera.inverse().apply(p).mean(axis=0)
                to_cam = truth.camera_center - p_table
                to_las = spec.origin - p_table
                cos_t = to_cam @ to_las / np.linalg.norm(to_cam) / np.linalg.norm(to_las)
                limits.append(dorsch_limit_mm(
                    wavelength_nm=spec.wavelength_nm, f_number=optics.f_number,
                    focal_length_mm=optics.focal_length_mm,
                    distance_mm=float(np.linalg.norm(to_cam)),
                    triangulation_deg=float(np.degrees(np.arccos(cos_t)))))
    finally:
        rig.release()
    return errors, rows, limits


def rendered_report(realism: str, obj: str, materials: list[str], angles: int,
                    seed: int) -> None:
    """Print the per-material table of per-frame RMS / p95 point errors and the ratios."""
    methods = rendered_methods()
    names = [n for n, _ in methods]
    print(f"\n== {obj}, realism {realism}: {angles} angles x 2 lasers per material; "
          "median over frames of per-frame RMS / p95 of point errors, mm ==")
    head = ("| material | " + " | ".join(names) + " | Dorsch limit | new/limit | "
            "old/new | Horus/new | Horus/new on Horus' rows | points/frame "
            + " / ".join(names) + " | outliers > 0.3 mm, % " + " / ".join(names) + " |")
    print(head)
    print("|---" * (head.count("|") - 1) + "|")
    for material in materials:
        errors, rows, limits = frame_errors(realism, obj, material, angles, seed, methods)
        rms, p95, npts = [], [], []
        for per_frame in errors:
            full = [e for e in per_frame if e.size >= 20]
            rms.append(float(np.median([np.sqrt(np.mean(e ** 2)) for e in full]))
                       if full else float("nan"))
            p95.append(float(np.median([np.percentile(e, 95) for e in full]))
                       if full else float("nan"))
            npts.append(float(np.mean([e.size for e in per_frame])))
        limit = float(np.median(limits))
        k_new, k_old, k_horus = names.index("new"), names.index("old"), names.index("Horus")
        # Horus drops the hard rows (dim, slanted): compare on the rows both report.
        same_new, same_horus = [], []
        for e_n, r_n, e_h, r_h in zip(errors[k_new], rows[k_new], errors[k_horus],
                                      rows[k_horus], strict=True):
            common, i_n, i_h = np.intersect1d(r_n, r_h, return_indices=True)
            if common.size >= 20:
                same_new.append(np.sqrt(np.mean(e_n[i_n] ** 2)))
                same_horus.append(np.sqrt(np.mean(e_h[i_h] ** 2)))
        same = (float(np.median(same_horus)) / float(np.median(same_new))
                if same_new else float("nan"))
        outliers = [100.0 * sum(int(np.count_nonzero(e > 0.3)) for e in per_frame)
                    / max(1, sum(e.size for e in per_frame)) for per_frame in errors]
        cells = " | ".join(f"{r:.4f} / {p:.4f}" for r, p in zip(rms, p95, strict=True))
        print(f"| {material} | {cells} | {limit:.4f} | {rms[k_new] / limit:.2f} | "
              f"{rms[k_old] / rms[k_new]:.2f} | {rms[k_horus] / rms[k_new]:.2f} | {same:.2f} | "
              + " / ".join(f"{n:.0f}" for n in npts) + " | "
              + " / ".join(f"{o:.1f}" for o in outliers) + " |", flush=True)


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
    parser.add_argument("--realism", default="webcam", choices=("webcam", "ideal"),
                        help="image formation of the rendered frames")
    parser.add_argument("--materials", default="matte,glossy,translucent,dark",
                        help="comma-separated object materials")
    parser.add_argument("--object", default="vase", help="simulator object")
    parser.add_argument("--angles", type=int, default=12, help="table angles per material")
    parser.add_argument("--seed", type=int, default=3, help="simulator seed")
    parser.add_argument("--synthetic", action="store_true",
                        help="the synthetic frame pairs (speed and sub-pixel error) instead")
    parser.add_argument("--pairs", type=int, default=6, help="synthetic: frame pairs per scene")
    parser.add_argument("--repeats", type=int, default=15, help="synthetic: timed runs per pair")
    parser.add_argument("--jitter", action="store_true",
                        help="synthetic: random sub-pixel offset per row in the true centres")
    args = parser.parse_args()

    cv2.setNumThreads(1)
    if not args.synthetic:
        rendered_report(args.realism, args.object,
                        [m.strip() for m in args.materials.split(",") if m.strip()],
                        args.angles, args.seed)
        return
    textured = [make_scene(seed, True, args.jitter) for seed in range(args.pairs)]
    dark = [make_scene(100 + seed, False, args.jitter) for seed in range(args.pairs)]
    jit = ", per-row jitter" if args.jitter else ""
    report(f"textured scene (timed){jit}", textured, args.repeats)
    report(f"black background (baseline at its best){jit}", dark, 0)


if __name__ == "__main__":
    main()
