"""Full-size benchmark of meshing and registration on the simulator.

For each object: a full-size laser scan (1280x960 camera, noise on, ``--steps``
table positions; the table turned fast, since motion is not under test), then

* the two lasers' agreement (:func:`scanner.models.lasers.merge_lasers`);
* cleaning (:func:`scanner.models.cloud.clean`), with what each stage removed;
* screened Poisson at each ``--depths`` and ball pivoting on the cloud thinned
  to ``--ball-voxel`` mm: points, triangles, watertight, time, and the
  distance between the mesh and the true one in both directions: samples of
  the reconstructed surface to the true mesh, and samples of the true surface
  to the reconstruction (also without the base on the table, which no laser
  sees); max (the two maxima give the Hausdorff distance), mean, RMS, p95.

Then the two-pose registration: the asymmetric built-in ``block`` scanned standing
and turned 90 degrees about x (``pose="x90"``, re-placed on the table by the
simulator's rule), registered (:func:`scanner.models.register.register`); the error of
the recovered relative pose; then the finished model, Poisson meshes of both
poses joined (closed, ``trim 0``, and trimmed), measured like the above against
the block's outer surface (underside included, now that it was seen).

The scans go through the public API (``scanner.open_rig``, ``scanner.ScanJob``);
the truth they are measured against is the simulator's (``rig.obj``).

Run: ``python bench/bench_mesh.py [--objects vase,star] [--steps 200] [--depths 8,9]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import scanner
from scanner.models.cloud import PointCloud, clean, voxel_down
from scanner.models.lasers import merge_lasers
from scanner.models.mesh import Mesh, ball_pivot_mesh, poisson_mesh
from scanner.models.register import register, rotation_angle_deg, transform_cloud
from sim.objects import SimObject, parse_pose, turn_object
from sim.truth import outer_surface_samples, surface_distances


def scan(obj: str, steps: int, seed: int, size: tuple[int, int], pose: str = ""
         ) -> tuple[SimObject, PointCloud, float]:
    options = scanner.SimulatorOptions(object=obj, pose=pose, width=size[0], height=size[1],
                                       seed=seed)
    with scanner.open_rig(options) as rig:
        t0 = time.perf_counter()
        rig.controller.set_setting("speed", 36000)
        rig.controller.set_setting("accel", 1000000)
        result = scanner.ScanJob(rig, rig.exact_calibration(),
                                 scanner.ScanSettings(steps=steps)).run()
        if result.error is not None:
            raise SystemExit(f"the {obj} scan stopped: {result.stopped_by}")
        return rig.obj, result.cloud, time.perf_counter() - t0


def figures(d: np.ndarray) -> str:
    return (f"max {d.max():.3f}  mean {d.mean():.3f}  RMS {np.sqrt(np.mean(d ** 2)):.3f}  "
            f"p95 {np.percentile(d, 95):.3f} mm")


def hausdorff_report(mesh: Mesh, obj: SimObject, samples: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    as_object = SimObject("mesh", mesh.vertices, mesh.triangles)
    recon = np.concatenate([mesh.vertices, as_object.sample_surface(samples, rng)[0]])
    to_true = surface_distances(obj, recon)
    truth, _ = outer_surface_samples(obj, samples, rng)
    to_recon = surface_distances(as_object, truth)
    above = truth[:, 2] > 0.6  # the base on the table is seen by no laser
    print(f"      mesh -> true:       {figures(to_true)}")
    print(f"      true -> mesh:       {figures(to_recon)}")
    print(f"      true -> mesh, no base: {figures(to_recon[above])}")
    print(f"      Hausdorff {max(to_true.max(), to_recon.max()):.3f} mm")


def report_mesh(name: str, mesh: Mesh, seconds: float, obj: SimObject, samples: int) -> None:
    t0 = time.perf_counter()
    watertight = mesh.is_watertight()
    check = time.perf_counter() - t0
    vol = f", volume {mesh.volume_mm3:,.0f} mm^3" if watertight else ""
    print(f"    {name}: {len(mesh.vertices):,} vertices, {len(mesh):,} triangles, watertight "
          f"{'yes' if watertight else 'no'} ({mesh.boundary_edges()} open edges){vol}; "
          f"{seconds:.1f} s (+{check:.1f} s watertight check)")
    hausdorff_report(mesh, obj, samples, seed=1)


def bench_object(name: str, args: argparse.Namespace) -> None:
    obj, cloud, scan_s = scan(name, args.steps, args.seed, (1280, 960))
    print(f"{name}: {len(cloud):,} points from {args.steps} steps in {scan_s:.1f} s "
          f"(true volume {Mesh(obj.vertices, obj.triangles).volume_mm3:,.0f} mm^3)")
    t0 = time.perf_counter()
    _, agreement = merge_lasers(cloud)
    print(f"  {agreement.summary()}; point noise "
          f"{agreement.pairs[0].noise_mm if agreement.pairs else float('nan'):.3f} mm "
          f"({time.perf_counter() - t0:.1f} s)")
    cleaned, report = clean(cloud)
    print(f"  clean: {report.summary()} ({report.seconds:.1f} s)")
    for depth in args.depths:
        t0 = time.perf_counter()
        mesh = poisson_mesh(cleaned, depth=depth)
        report_mesh(f"Poisson depth {depth}", mesh, time.perf_counter() - t0, obj, args.samples)
    t0 = time.perf_counter()
    thin = voxel_down(cleaned, args.ball_voxel)
    mesh = ball_pivot_mesh(thin)
    report_mesh(f"ball pivoting on {len(thin):,} points ({args.ball_voxel} mm voxels)", mesh,
                time.perf_counter() - t0, obj, args.samples)


def bench_registration(args: argparse.Namespace) -> None:
    clouds, objs = [], []
    for label, pose in (("standing", ""), ("turned", "x90")):
        obj, cloud, scan_s = scan("block", args.reg_steps, args.seed + len(clouds), (1280, 960),
                                  pose=pose)
        clouds.append(clean(cloud)[0])
        objs.append(obj)
        print(f"registration: block {label} scan, {len(cloud):,} points in {scan_s:.1f} s")
    # The simulator re-placed it: p_turned = T p_standing, so turned to standing is T^-1.
    truth = np.linalg.inv(turn_object(objs[0], parse_pose("x90"))[1])
    r = register(clouds[1], clouds[0], seed=args.seed)
    print(f"  {r.summary()}")
    if r.ok:
        err = np.linalg.inv(truth) @ r.transform
        moved = clouds[1].points @ (r.transform[:3, :3] - truth[:3, :3]).T + (
            r.transform[:3, 3] - truth[:3, 3])
        print(f"  pose error: rotation {rotation_angle_deg(err):.4f} deg, translation "
              f"{np.linalg.norm(err[:3, 3]):.4f} mm, largest displacement over the object "
              f"{np.linalg.norm(moved, axis=1).max():.4f} mm (bar: 0.2 deg, 0.2 mm)")
        # The finished model: both poses joined in the standing frame (the tables were cleaned
        # off before registration, so the underside stays), meshed closed and trimmed.
        merged = PointCloud.concatenate([clouds[0], transform_cloud(clouds[1], r.transform)])
        merged, report = clean(merged, table_mm=None)
        print(f"  merged: {report.summary()}")
        for depth in args.depths:
            for trim in (0.0, 0.02):
                t0 = time.perf_counter()
                mesh = poisson_mesh(merged, depth=depth, density_quantile=trim)
                report_mesh(f"both poses, Poisson depth {depth}, trim {trim:g}", mesh,
                            time.perf_counter() - t0, objs[0], args.samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--objects", default="vase,star")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--depths", default="8,9", help="Poisson octree depths, comma separated")
    parser.add_argument("--ball-voxel", type=float, default=0.5)
    parser.add_argument("--samples", type=int, default=200_000)
    parser.add_argument("--reg-steps", type=int, default=120)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.depths = [int(d) for d in args.depths.split(",") if d]
    for name in filter(None, args.objects.split(",")):
        bench_object(name, args)
    bench_registration(args)


if __name__ == "__main__":
    main()
