"""Projector gamma on the real kamino410 capture: the estimate, the ripple before and after.

The capture ``shared/realdata/phaseshift/object1`` (32 frames 1936x1216, 3-step
fringes of 200/3 and 100 display pixels on both axes, written through a wrong
gamma) is decoded by ``decode_sequence_gamma`` without compensation
(``gamma=None``), with each first estimate alone (``"phase"``, ``"flats"``, no
refinement), with one refined gamma for all pixels (``by_contrast=False``) and
with the default (``"auto"``: the phase-spread estimate refined once by the
ripple it leaves, a gamma per fringe-contrast class where that fits better).

For each: the gamma, the valid share of the frame, its unwrap failures, and per
axis the ripple of the decoded coordinate on every smooth valid pixel that both
the plain and the default decode keep (``measure_ripple``: residual of a local
quadratic fit over about 2.5 ripple periods, the default decode's window for
all; its amplitude at 3x the fine fringe frequency and its RMS), in projector
pixels and as fine-fringe phase (radians); then the same split at the median
fringe contrast.  Times: median of ``--repeats`` runs, frames in memory.

Run: ``python bench/bench_gamma.py [--capture DIR] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from scanner.processing.structured.gamma import measure_ripple
from scanner.processing.structured.generic import decode_sequence_gamma
from scanner.processing.structured.sequence import PhaseBlock, load_sequence

CAPTURE = Path(__file__).resolve().parents[1] / ".." / "shared" / "realdata" / "phaseshift" \
    / "object1"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capture", type=Path, default=CAPTURE)
    ap.add_argument("--sequence", default="kamino410")
    ap.add_argument("--frames", default="pat*.png")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    files = sorted(args.capture.glob(args.frames))
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in files]
    seq = load_sequence(args.sequence)
    fine = {axis: min((b for b in seq.frames if isinstance(b, PhaseBlock) and b.axis == axis),
                      key=lambda b: b.period_px)
            for axis in ("x", "y")
            if any(isinstance(b, PhaseBlock) and b.axis == axis for b in seq.frames)}
    print(f"{args.capture}: {len(images)} frames {images[0].shape[1]}x{images[0].shape[0]}, "
          f"sequence {seq.name}; fine periods "
          + ", ".join(f"{a} {b.period_px:.2f} px ({b.steps} steps)" for a, b in fine.items()))
    runs = {"none": dict(gamma=None), "phase only": dict(gamma="phase", refine=0),
            "flats only": dict(gamma="flats", refine=0),
            "auto, one gamma": dict(gamma="auto", by_contrast=False),
            "auto (default)": dict(gamma="auto")}
    results = {}
    for name, kw in runs.items():
        times = []
        for _ in range(max(1, args.repeats)):
            t0 = time.perf_counter()
            res, est = decode_sequence_gamma(images, seq, **kw)
            times.append(time.perf_counter() - t0)
        results[name] = (res, est, statistics.median(times))
    both = results["none"][0].mask & results["auto (default)"][0].mask
    print(f"ripple measured on the {int(both.sum())} pixels both the plain and the default "
          f"decode keep ({100 * both.mean():.1f} % of the frame)")
    # One fitting window per axis for every decode: the default's (chosen from its maps).
    auto = results["auto (default)"][0]
    windows = {axis: measure_ripple(auto.proj_x if axis == "x" else auto.proj_y, both,
                                    b.period_px, b.steps).window for axis, b in fine.items()}
    print("fitting windows " + ", ".join(f"{a} {w} px" for a, w in windows.items()))
    print(f"{'decode':<16} {'gamma':>16} {'valid':>7} {'unwrap':>7} {'time':>7}  "
          + "  ".join(f"{a}: ripple px (rad) / RMS px (rad)" for a in fine))
    for name, (res, est, dt) in results.items():
        gamma = (f"{est.gamma:.3f} {est.method}" if est.ok else "-")
        cells = []
        for axis, b in fine.items():
            coord = res.proj_x if axis == "x" else res.proj_y
            r = measure_ripple(coord, both, b.period_px, b.steps, window=windows[axis])
            cells.append(f"{r.harmonic_px:.3f} ({r.harmonic_rad:.4f}) / {r.rms_px:.3f} "
                         f"({r.rms_rad:.4f}) on {r.pixels}")
        print(f"{name:<16} {gamma:>16} {100 * res.mask.mean():6.1f}% "
              f"{100 * res.invalid_reasons['unwrap'].mean():6.2f}% {dt:6.2f}s  "
              + "  ".join(cells))
    # The same, split at the median fringe contrast of the measured pixels (the sponges
    # scatter light: low contrast).
    grey = np.stack([im.astype(np.float32) for im in images])
    lit = np.maximum(grey[-2] - grey[-1], 1.0) if seq.roles()[-1].kind == "black" else None
    if lit is not None:
        b = fine["x"]
        k = next(i for i, blk in enumerate(seq.frames) if blk is b)
        frames = grey[seq.frames_of(k)]
        off = b.offsets_rad()
        mod = (2.0 / b.steps) * np.hypot(np.tensordot(np.sin(off), frames, 1),
                                         np.tensordot(np.cos(off), frames, 1))
        w = windows["x"] | 1
        contrast = cv2.boxFilter(mod, -1, (w, w)) / cv2.boxFilter(lit, -1, (w, w))
        cut = float(np.median(contrast[both]))
        for label, part in ((f"contrast > {cut:.2f}", contrast > cut),
                            (f"contrast <= {cut:.2f}", contrast <= cut)):
            cells = []
            for name in ("none", "auto, one gamma", "auto (default)"):
                res = results[name][0]
                r = [measure_ripple(res.proj_x if a == "x" else res.proj_y, both & part,
                                    fb.period_px, fb.steps, window=windows[a])
                     for a, fb in fine.items()]
                cells.append(f"{name}: " + ", ".join(
                    f"{a} {q.harmonic_px:.3f}/{q.rms_px:.3f}" for a, q in zip(fine, r,
                                                                              strict=True)))
            print(f"{label} (ripple/RMS px): " + "; ".join(cells))
    t = []
    for _ in range(max(1, args.repeats)):
        t0 = time.perf_counter()
        measure_ripple(results["auto (default)"][0].proj_x, both, fine["x"].period_px, 3)
        t.append(time.perf_counter() - t0)
    print(f"measure_ripple of one map: {statistics.median(t):.2f} s (median of {len(t)}); "
          f"decode times are medians of {max(1, args.repeats)}")


if __name__ == "__main__":
    main()
