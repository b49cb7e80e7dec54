"""Laser-scan accuracy under physically honest image formation, against the speckle limit.

Default scene: the simulator's ``webcam`` realism (``--realism ideal`` for the
method's floor): a 3.7 mm f/2 webcam lens focused at 300 mm with depth of field
and vignetting, MJPG 4:2:2 at quality 85, a 650 nm single-mode diode line laser
forming fully developed speckle through the lens pupil, a semi-glossy table
mirroring the laser onto the object; 1280x960.  Each case is an object and
its material (``--cases vase:matte,vase:glossy,...``); each is scanned over a
full turn with :class:`scanner.ScanJob` and, against the simulator's truth,
printed:

* triscan's points: RMS, p95 of the distance from the true surface, coverage;
* the Dorsch-Haeusler speckle limit of laser triangulation for this rig and
  object, ``C lambda / (2 pi sin u_obs sin theta)``
  (:func:`sim.realism.dorsch_limit_mm`): per triscan point from its own
  distance to the camera centre (which sets ``sin u_obs``, the pupil radius
  over that distance) and its triangulation angle ``theta`` between the camera
  ray and the laser ray (from that laser's origin) to the point, combined as
  the RMS over the points; also the nominal value at 300 mm and 30 degrees.
  The ratio points / limit is the figure of merit (goal <= 1.3);
* from the same frames (a ``frame_hook``), Horus' method (and how many points
  it keeps: its threshold of 50 after the background subtraction drops dim
  stripes, so on a dark object its RMS is that of a few bright rows) as Horus runs it by
  default (:func:`scanner.processing.laser.extract_line_baseline` with the
  laser-off frame subtracted, centre of mass, no undistortion), triangulated
  and bounded as triscan's points are (as ``bench/bench_scan.py`` does), and
  the ratio Horus / triscan (goal >= 2); also Horus' 2-D points with triscan's
  lens model, to tell the line finder from the undistortion;
* the mesh: triscan's mesh step (:func:`scanner.pipeline.models.mesh_cloud`,
  lasers merged, cleaned, screened Poisson at depth 9, 2 % density trim), its
  distance to the true surface (mesh vertices plus area samples of the mesh,
  RMS and median) and its RMS over the limit (goal < 1: averaging over the
  surface beats the per-point limit); also the RMS over the part of the mesh
  within 1 mm of a scan point, which leaves out what Poisson filled in where
  no laser looked (the vase's mouth, the star's inner corners).

The translucent case is scanned with the stripe extraction's subsurface
correction on (``LineParams(subsurface=True)``, ``triscan scan --translucent``),
as a user who knows the object is translucent would; the others with the defaults.

The last lines are a markdown table for the README and the medians over the
cases of the three ratios.  Every figure comes from one process and one set
of frames per case.

Run: ``python bench/bench_realism.py [--cases vase:matte,star:dark] [--steps 180]
[--realism webcam|ideal]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

import scanner
from scanner.models.mesh import Mesh
from scanner.pipeline.models import mesh_cloud
from scanner.processing.geometry import CameraModel, rotation_z
from scanner.processing.laser import LineParams, extract_line_baseline
from scanner.processing.triangulate import camera_to_object, triangulate_laser
from sim.objects import SimObject
from sim.realism import REALISMS, dorsch_limit_mm
from sim.truth import evaluate, surface_distances

DEFAULT_CASES = "vase:matte,vase:glossy,vase:translucent,star:dark,cube:matte"
#: A mesh sample this close to a scan point (mm) is on surface the lasers saw.
SEEN_MM = 1.0


@dataclass(frozen=True)
class CaseResult:
    """Figures of one object and material (millimetres unless said)."""

    case: str
    points: int
    rms_mm: float
    p95_mm: float
    coverage: float
    limit_mm: float
    horus_points: int
    horus_rms_mm: float
    horus_p95_mm: float
    horus_undist_rms_mm: float
    mesh_rms_mm: float
    mesh_median_mm: float
    mesh_seen_rms_mm: float
    mesh_seen: float
    seconds: float

    @property
    def over_limit(self) -> float:
        """Point RMS over the speckle limit."""
        return self.rms_mm / self.limit_mm

    @property
    def horus_ratio(self) -> float:
        """Horus' point RMS over triscan's."""
        return self.horus_rms_mm / self.rms_mm

    @property
    def mesh_over_limit(self) -> float:
        """Mesh RMS over the speckle limit."""
        return self.mesh_rms_mm / self.limit_mm


def speckle_limit_mm(rig, cloud, angles: dict[int, float], outputs: dict[int, str], *,
                     samples: int = 20000, seed: int = 0) -> float:
    """RMS over the points of each one's Dorsch-Haeusler limit, mm.

    Parameters
    ----------
    rig : sim.rig.Rig
        The true rig (optics, laser origins, camera centre, turntable frame).
    cloud : PointCloud
        The scan (object frame, mm) with ``step`` and ``laser`` (firmware output).
    angles : dict of int to float
        Table angle of each step, degrees.
    outputs : dict of int to str
        Laser name of each firmware output.
    samples : int
        Points drawn (the limit varies slowly over the object).
    seed : int
        Seed of the draw.
    """
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(cloud), size=min(samples, len(cloud)), replace=False)
    optics = rig.optics
    eye = rig.camera_center
    limits = np.empty(len(idx))
    for k, i in enumerate(idx):
        las = rig.laser(outputs[int(cloud.laser[i])])
        # Object frame to the turntable frame at that step (the frame of eye and origin).
        p = rotation_z(angles[int(cloud.step[i])]) @ cloud.points[i]
        to_cam, to_las = eye - p, las.origin - p
        dist = float(np.linalg.norm(to_cam))
        cos_t = to_cam @ to_las / (dist * np.linalg.norm(to_las))
        theta = float(np.degrees(np.arccos(np.clip(cos_t, -1.0, 1.0))))
        # Under `ideal` there is no speckle: the limit is then what a coherent source would set.
        contrast = las.speckle_contrast if optics.speckle else 1.0
        limits[k] = dorsch_limit_mm(wavelength_nm=las.wavelength_nm, f_number=optics.f_number,
                                    focal_length_mm=optics.focal_length_mm, distance_mm=dist,
                                    triangulation_deg=theta, contrast=contrast)
    return float(np.sqrt(np.mean(limits ** 2)))


def mesh_errors(mesh: Mesh, obj: SimObject, scan: np.ndarray, samples: int, seed: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Distances (mm) from the mesh (vertices and area samples) to the true surface.

    Returns
    -------
    errors : (M,) array
        Every sample's distance, mm.
    seen : (M,) bool array
        Samples within :data:`SEEN_MM` of a scan point (``scan``, (N, 3) mm): the
        surface the lasers saw, as opposed to what Poisson filled in.
    """
    as_object = SimObject("mesh", mesh.vertices, mesh.triangles)
    pts = np.concatenate([mesh.vertices,
                          as_object.sample_surface(samples, np.random.default_rng(seed))[0]])
    dist, _ = cKDTree(scan).query(pts, k=1, distance_upper_bound=SEEN_MM)
    return surface_distances(obj, pts), np.isfinite(dist)


def _rms_p95(obj: SimObject, parts: list[np.ndarray]) -> tuple[int, float, float]:
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    err = surface_distances(obj, pts)
    if len(err) == 0:
        return 0, float("inf"), float("inf")
    return len(pts), float(np.sqrt(np.mean(err ** 2))), float(np.percentile(err, 95))


def bench_case(case: str, steps: int, realism: str, seed: int, size: tuple[int, int],
               mesh_samples: int) -> CaseResult:
    """Scan one ``object:material`` case and measure it (see the module docstring)."""
    name, _, material = case.partition(":")
    options = scanner.SimulatorOptions(object=name, material=material or "matte", seed=seed,
                                       realism=realism, width=size[0], height=size[1])
    t0 = time.perf_counter()
    rig = scanner.open_rig(options)
    cal = rig.exact_calibration()
    # A translucent object is scanned as a user would: `triscan scan --translucent`.
    settings = scanner.ScanSettings(
        steps=steps, line=LineParams(subsurface=material == "translucent"))
    pinhole = CameraModel(cal.camera.matrix, np.zeros(5), cal.camera.size)
    horus: list[np.ndarray] = []
    horus_undist: list[np.ndarray] = []
    angles: dict[int, float] = {}
    outputs = {las.output: las.name for las in cal.lasers}

    def keep(line, model, las, angle, sink):
        if len(line):
            pts = camera_to_object(triangulate_laser(line.pixels, model, las.plane),
                                   cal.table_to_camera, angle)
            # The same point-cloud bounds as triscan's scan (Horus has its own ROI).
            ok = (np.isfinite(pts).all(axis=1) & (pts[:, 2] >= settings.min_z_mm)
                  & (np.hypot(pts[:, 0], pts[:, 1]) <= settings.max_radius_mm))
            sink.append(pts[ok])

    def hook(step, angle, off, ons):
        angles[step] = angle
        for las, on in ons:
            line = extract_line_baseline(on.image, off.image)
            # Horus' default has no undistortion: the pinhole with the same intrinsics.
            keep(line, pinhole, las, angle, horus)
            keep(line, cal.camera, las, angle, horus_undist)

    result = scanner.ScanJob(rig, cal, settings, frame_hook=hook).run()
    if not result.complete:
        raise SystemExit(f"bench_realism: the scan of {case} stopped: {result.stopped_by}")
    truth_rig, obj = rig.rig, rig.obj
    rig.close()
    scan_s = time.perf_counter() - t0
    acc = evaluate(truth_rig, obj, result.cloud.points, samples=30000, seed=seed)
    limit = speckle_limit_mm(truth_rig, result.cloud, angles, outputs, seed=seed)
    h_n, h_rms, h_p95 = _rms_p95(obj, horus)
    _, hu_rms, _ = _rms_p95(obj, horus_undist)
    t1 = time.perf_counter()
    mesh, _ = mesh_cloud(result.cloud)
    mesh_s = time.perf_counter() - t1
    merr, seen = mesh_errors(mesh, obj, result.cloud.points, mesh_samples, seed)
    res = CaseResult(case=case, points=len(result.cloud), rms_mm=acc.rms_mm, p95_mm=acc.p95_mm,
                     coverage=acc.coverage, limit_mm=limit, horus_points=h_n,
                     horus_rms_mm=h_rms, horus_p95_mm=h_p95, horus_undist_rms_mm=hu_rms,
                     mesh_rms_mm=float(np.sqrt(np.mean(merr ** 2))),
                     mesh_median_mm=float(np.median(merr)),
                     mesh_seen_rms_mm=float(np.sqrt(np.mean(merr[seen] ** 2))) if seen.any()
                     else float("nan"), mesh_seen=float(seen.mean()),
                     seconds=time.perf_counter() - t0)

    print(f"\n== {case}: {realism} realism, {steps} steps, 2 lasers, {size[0]}x{size[1]} ==")
    print(f"triscan : {acc.summary()}")
    print(f"speckle limit (Dorsch-Haeusler, RMS over the points' own distance and angle): "
          f"{limit:.4f} mm; points / limit {res.over_limit:.2f} [goal <= 1.3]")
    print(f"Horus (off subtracted, defaults): {h_n} points: RMS {h_rms:.4f} mm, p95 "
          f"{h_p95:.4f} mm; Horus / triscan RMS {res.horus_ratio:.2f}x, p95 "
          f"{h_p95 / acc.p95_mm:.2f}x [goal >= 2]")
    print(f"Horus points + triscan undistortion: RMS {hu_rms:.4f} mm "
          f"({hu_rms / acc.rms_mm:.2f}x triscan)")
    print(f"mesh (Poisson, as `scan --mesh`): {len(mesh)} triangles in {mesh_s:.1f} s; "
          f"mesh -> true RMS {res.mesh_rms_mm:.4f} mm, median {res.mesh_median_mm:.4f} mm; "
          f"mesh / limit {res.mesh_over_limit:.2f} [goal < 1]; where scanned ("
          f"{100 * res.mesh_seen:.0f} % of the mesh within {SEEN_MM:g} mm of a point) RMS "
          f"{res.mesh_seen_rms_mm:.4f} mm, / limit {res.mesh_seen_rms_mm / limit:.2f}")
    print(f"{res.seconds:.0f} s (scan {scan_s:.0f} s)", flush=True)
    return res


def nominal_limit_mm(realism: str) -> float:
    """The rig's speckle limit at 300 mm and 30 degrees, mm (the first laser's source)."""
    rig = scanner.open_rig(scanner.SimulatorOptions(realism=realism, width=320, height=240))
    try:
        optics, las = rig.rig.optics, rig.rig.lasers[0]
        return dorsch_limit_mm(wavelength_nm=las.wavelength_nm, f_number=optics.f_number,
                               focal_length_mm=optics.focal_length_mm, distance_mm=300.0,
                               triangulation_deg=30.0,
                               contrast=las.speckle_contrast if optics.speckle else 1.0)
    finally:
        rig.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=DEFAULT_CASES,
                        help="object:material pairs, comma separated")
    parser.add_argument("--steps", type=int, default=180)
    parser.add_argument("--realism", choices=REALISMS, default="webcam")
    parser.add_argument("--size", default="1280x960", help="camera WIDTHxHEIGHT")
    parser.add_argument("--mesh-samples", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    nominal = nominal_limit_mm(args.realism)
    print(f"simulator realism {args.realism}; nominal speckle limit at 300 mm, 30 deg: "
          f"{nominal:.4f} mm" + ("" if args.realism == "webcam" else
                                 " (this realism has no speckle: for reference only)"))
    results = [bench_case(case, args.steps, args.realism, args.seed, size, args.mesh_samples)
               for case in filter(None, args.cases.split(","))]

    print(f"\n{args.realism} realism, {args.steps} steps, {size[0]}x{size[1]}; speckle limit "
          f"per case: RMS over the points' own distance and triangulation angle (nominal "
          f"300 mm / 30 deg: {nominal:.3f} mm)\n")
    print("| object:material | points | RMS | p95 | coverage | speckle limit | RMS / limit "
          "| Horus points | Horus RMS | Horus / triscan | Horus + undist. RMS | mesh RMS "
          "| mesh / limit | mesh RMS where scanned (share) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r.case} | {r.points / 1e3:.0f}k | {r.rms_mm:.3f} mm | {r.p95_mm:.3f} mm | "
              f"{100 * r.coverage:.1f} % | {r.limit_mm:.3f} mm | {r.over_limit:.2f} | "
              f"{r.horus_points / 1e3:.1f}k | {r.horus_rms_mm:.3f} mm | {r.horus_ratio:.1f}x | "
              f"{r.horus_undist_rms_mm:.3f} mm | {r.mesh_rms_mm:.3f} mm | "
              f"{r.mesh_over_limit:.2f} | {r.mesh_seen_rms_mm:.3f} mm "
              f"({100 * r.mesh_seen:.0f} %) |")
    med = {label: statistics.median(getattr(r, attr) for r in results) for label, attr in (
        ("points / limit", "over_limit"), ("Horus / triscan", "horus_ratio"),
        ("mesh / limit", "mesh_over_limit"))}
    print("\nmedians over the cases: " + "; ".join(f"{k} {v:.2f}" for k, v in med.items())
          + " [goals <= 1.3, >= 2, < 1]")
    ok = med["points / limit"] <= 1.3 and med["Horus / triscan"] >= 2 \
        and med["mesh / limit"] < 1
    print("goals", "met" if ok else "NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
