"""Benchmark: one laser-on frame found by its colour against the laser-on/off pair.

Run ``python bench/bench_laser_colour.py`` from the repository root (about 2
minutes at the defaults).

The simulator's default rig (two lasers) renders the ``vase`` (``--object``)
under ``--realism`` (``webcam``: speckle, MJPG, vignetting, depth of field, the
semi-glossy table) at ``--resolution``, ``--angles`` table angles, with the
lasers red (650 nm, as built) and green (532 nm, :data:`sim.thirdparty.GREEN`,
at ``--green-power`` of the red one's power: a weak stripe, a few tens of
levels over the vase).  Per frame and laser, on the same laser-on frame:

* ``pair``: :func:`scanner.processing.laser.extract_line` on the laser-on and
  laser-off frames, the laser's channel (``channel_weights``);
* ``colour``: :func:`scanner.processing.laser_colour.extract_line_colour` on the
  laser-on frame alone;
* ``colour+bg``: the same with a frame of the empty scene (laser on) as ``background``.

Each method's stripe pixels are triangulated with the exact calibration into
the object frame (points with z >= 0.5 mm within 100 mm of the axis) and each
point's error is its distance from the true mesh.  Printed: medians over the
frames of the per-frame RMS and 95th percentile (mm), the points per frame and
the share of points more than 0.5 mm off.

Measured (2026-12-22, defaults: 640x480, webcam, 8 angles x 2 lasers, seed 3, green
at 0.15 of the red power; 30 s on 2 cores):

===== ========== ============= ============ ==========
laser method     RMS / p95 mm  points/frame > 0.5 mm
===== ========== ============= ============ ==========
red   pair       0.061 / 0.081 266          0.1 %
red   colour     0.081 / 0.082 267          0.4 %
red   colour+bg  0.081 / 0.082 267          0.4 %
green pair       0.043 / 0.076 266          0.0 %
green colour     0.057 / 0.114 215          0.3 %
green colour+bg  0.057 / 0.115 214          0.3 %
===== ========== ============= ============ ==========

The single frame keeps as many points as the pair for a red laser (its p95 is
the pair's; a few more outliers raise the RMS); for the weak green stripe it
loses a fifth of the rows, mostly as ambiguous where the vase's colour bands,
foreshortened at its silhouette, make a narrow green peak as high as 0.6 of
the stripe in the same row (the laser-off frame of the pair removes them).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scanner.processing.laser import LineParams, extract_line
from scanner.processing.laser_colour import extract_line_colour
from scanner.processing.triangulate import camera_to_object, triangulate_laser
from sim.objects import SimObject, load_object
from sim.realism import apply_realism
from sim.render import Renderer
from sim.rig import default_rig
from sim.thirdparty import GREEN
from sim.truth import surface_distances

_WEIGHTS = {"red": (0.0, 0.0, 1.0), "green": (0.0, 1.0, 0.0)}


def _rig(colour: str, width: int, height: int, realism: str, green_power: float):
    rig = apply_realism(default_rig(width=width, height=height), realism)
    if colour == "green":
        rig = replace(rig, lasers=tuple(
            replace(las, color=GREEN.copy(), wavelength_nm=532.0, power=las.power * green_power)
            for las in rig.lasers))
    return rig


def _empty() -> SimObject:
    v = np.array([[0.0, 0.0, -5000.0], [1.0, 0.0, -5000.0], [0.0, 1.0, -5000.0]])
    return SimObject("nothing", v, np.array([[0, 1, 2]], np.int32))


def run(colour: str, args: argparse.Namespace) -> dict[str, list[np.ndarray]]:
    """Per-frame point errors (mm) of each method for one laser colour."""
    rig = _rig(colour, args.width, args.height, args.realism, args.green_power)
    obj = load_object(args.object)
    cal = rig.calibration()
    renderer = Renderer(rig, obj, seed=args.seed)
    angles = np.linspace(0.0, 360.0, args.angles, endpoint=False) + 7.0
    frames = []
    for angle in angles:
        off = renderer.render(angle, (False, False))
        ons = [renderer.render(angle, tuple(k == i for k in range(2))) for i in range(2)]
        frames.append((angle, off, ons))
    renderer.set_object(_empty())
    backgrounds = [renderer.render(0.0, tuple(k == i for k in range(2))) for i in range(2)]
    params = LineParams(channel_weights=_WEIGHTS[colour])
    methods = {
        "pair": lambda on, off, bg: extract_line(on, off, params),
        "colour": lambda on, off, bg: extract_line_colour(on, colour),
        "colour+bg": lambda on, off, bg: extract_line_colour(on, colour, bg),
    }
    out: dict[str, list[np.ndarray]] = {m: [] for m in methods}
    for angle, off, ons in frames:
        for i, (on, las) in enumerate(zip(ons, cal.lasers, strict=True)):
            for name, fn in methods.items():
                line = fn(on, off, backgrounds[i])
                pts = camera_to_object(triangulate_laser(line.pixels, cal.camera, las.plane),
                                       cal.table_to_camera, angle)
                keep = (np.isfinite(pts).all(axis=1) & (pts[:, 2] >= 0.5)
                        & (np.hypot(pts[:, 0], pts[:, 1]) <= 100.0))
                out[name].append(surface_distances(obj, pts[keep]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--realism", default="webcam", choices=("webcam", "ideal"))
    parser.add_argument("--object", default="vase")
    parser.add_argument("--resolution", default="640x480", help="WxH")
    parser.add_argument("--angles", type=int, default=8)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--green-power", type=float, default=0.15,
                        help="green laser power relative to the red one")
    args = parser.parse_args()
    args.width, args.height = (int(x) for x in args.resolution.lower().split("x"))
    print(f"{args.object}, {args.realism}, {args.resolution}, {args.angles} angles x 2 lasers; "
          "median over frames of the per-frame RMS / p95 point error (mm), points per frame, "
          "% of points > 0.5 mm")
    print("| laser | method | RMS / p95 mm | points/frame | > 0.5 mm |")
    print("|---|---|---|---|---|")
    for colour in ("red", "green"):
        for name, per_frame in run(colour, args).items():
            full = [e for e in per_frame if e.size >= 20]
            rms = np.median([np.sqrt(np.mean(e ** 2)) for e in full]) if full else np.nan
            p95 = np.median([np.percentile(e, 95) for e in full]) if full else np.nan
            pts = np.mean([e.size for e in per_frame])
            allp = np.concatenate(per_frame) if per_frame else np.zeros(0)
            bad = 100.0 * float(np.mean(allp > 0.5)) if allp.size else np.nan
            print(f"| {colour} | {name} | {rms:.3f} / {p95:.3f} | {pts:.0f} | {bad:.1f} % |",
                  flush=True)


if __name__ == "__main__":
    main()
