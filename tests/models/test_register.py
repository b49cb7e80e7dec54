"""Registration of two simulated scans of one object in two poses (scanner.models.register).

The object is asymmetric (a block with a boss on top and a knob on one side),
so its pose is unique.  It is scanned standing, and again turned 90 degrees
about the x axis and placed back on the table by the simulator's rule (bounding
box centred on the axis, lowest point on the table); the relative pose follows
from that rule exactly.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from scanner.cli.merge import add_parser
from scanner.devices.controller import Controller
from scanner.errors import InputError
from scanner.io.ply import read_ply, write_ply
from scanner.models.cloud import PointCloud, clean
from scanner.models.register import merge_poses, register, rotation_angle_deg, transform_cloud
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from sim.backend import create_rig
from sim.objects import SimObject, load_object, parse_pose, turn_object
from sim.truth import surface_distances


def _scan(pose: str, seed: int) -> tuple[SimObject, PointCloud]:
    # 640 x 480: at 320 x 240 the scans' own systematic error is near the 0.2 degree bar.
    rig = create_rig(object="block", pose=pose, width=640, height=480, seed=seed)
    try:
        with Controller(rig.port) as ctl:
            ctl.set_setting("speed", 36000)  # the table's real-time motion is not under test
            ctl.set_setting("accel", 1000000)
            result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=60))
        return rig.obj, result.cloud
    finally:
        rig.close()


@pytest.fixture(scope="module")
def two_poses(tmp_path_factory):
    """Scans upright (A) and turned (B), and the true transform from B's frame to A's."""
    folder = tmp_path_factory.mktemp("poses")
    obj_a, cloud_a = _scan("", seed=1)
    obj_b, cloud_b = _scan("x90", seed=2)
    # The simulator re-places B: p_B = T p_A, so B's frame to A's is T^-1.
    _, a_to_b = turn_object(obj_a, parse_pose("x90"))
    assert np.allclose(obj_b.vertices, obj_a.vertices @ a_to_b[:3, :3].T + a_to_b[:3, 3])
    return {"a": clean(cloud_a)[0], "b": clean(cloud_b)[0], "obj_a": obj_a,
            "truth": np.linalg.inv(a_to_b), "folder": folder}


def _pose_error(found: np.ndarray, truth: np.ndarray, points: np.ndarray) -> tuple[float, float]:
    """Rotation error (degrees) and the largest displacement error over ``points`` (mm)."""
    err = np.linalg.inv(truth) @ found
    moved = points @ (found[:3, :3] - truth[:3, :3]).T + (found[:3, 3] - truth[:3, 3])
    return rotation_angle_deg(err), float(np.linalg.norm(moved, axis=1).max())


def test_the_relative_pose_of_two_scans_is_recovered(two_poses) -> None:
    r = register(two_poses["b"], two_poses["a"])
    print(r.summary())
    assert r.ok, r.reason
    rot, shift = _pose_error(r.transform, two_poses["truth"], two_poses["b"].points)
    print(f"pose error: {rot:.4f} deg, at most {shift:.4f} mm over the object")
    # The bar; measured 0.044 deg and 0.037 mm.
    assert rot < 0.2
    assert shift < 0.2
    assert abs(r.rotation_deg - 90.0) < 0.2
    assert r.fitness > 0.6 and r.inlier_rmse_mm < 0.4  # measured 0.74 and 0.25 mm
    assert r.source_points == len(two_poses["b"]) and r.target_points == len(two_poses["a"])


def test_registration_is_reproducible(two_poses) -> None:
    first = register(two_poses["b"], two_poses["a"], seed=3, tries=2)
    again = register(two_poses["b"], two_poses["a"], seed=3, tries=2)
    assert first.ok and again.ok
    # The same RANSAC draw; ICP's parallel sums may differ in the last bits.
    assert first.global_fitness == again.global_fitness
    assert np.allclose(first.transform, again.transform, rtol=0.0, atol=1e-9)


def test_merged_poses_lie_on_the_object(two_poses) -> None:
    merged, regs = merge_poses([two_poses["a"], two_poses["b"]])
    assert len(regs) == 1 and regs[0].ok
    assert len(merged) == len(two_poses["a"]) + len(two_poses["b"])
    err = surface_distances(two_poses["obj_a"], merged.points)
    # In A's frame the turned scan fills in the block's underside (never seen standing).
    underside = merged.points[:, 2] < 1.0
    assert underside.sum() > 500
    assert np.percentile(err, 95) < 0.3
    assert np.percentile(err[underside], 95) < 0.3
    # Normals and viewpoints turned with the points: still toward the camera that saw each.
    facing = np.einsum("ij,ij->i", merged.normals, merged.viewpoints - merged.points)
    assert np.all(facing >= 0)


def test_unrelated_clouds_fail_and_say_why(two_poses) -> None:
    vase = load_object("vase")
    pts, normals = vase.sample_surface(8000, np.random.default_rng(0))
    n = len(pts)
    other = PointCloud(points=pts, colors=np.zeros((n, 3), np.uint8), normals=normals,
                       viewpoints=np.zeros((n, 3)), laser=np.zeros(n, np.int8),
                       step=np.zeros(n, np.int32))
    r = register(other, two_poses["a"])
    print(r.summary())
    assert not r.ok
    assert "fitness" in r.reason or "do not fit" in r.reason or "no consistent match" in r.reason
    assert np.array_equal(r.transform, np.eye(4))
    assert r.summary().startswith("registration failed: ")
    with pytest.raises(InputError, match="cloud 1: registration failed"):
        merge_poses([two_poses["a"], other], tries=1)
    merged, regs = merge_poses([two_poses["a"], other], strict=False, tries=1)
    assert len(merged) == len(two_poses["a"]) and not regs[0].ok


def test_too_few_points_fail() -> None:
    rng = np.random.default_rng(1)
    few = PointCloud(points=rng.uniform(0, 50, (20, 3)), colors=np.zeros((20, 3), np.uint8),
                     normals=None, viewpoints=np.zeros((20, 3)), laser=np.zeros(20, np.int8),
                     step=np.zeros(20, np.int32))
    r = register(few, few)
    assert not r.ok and "too few points" in r.reason and "source" in r.reason
    with pytest.raises(InputError, match="no clouds"):
        merge_poses([])


def test_transform_cloud_moves_points_normals_and_viewpoints() -> None:
    rng = np.random.default_rng(4)
    n = 10
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    cloud = PointCloud(points=rng.normal(size=(n, 3)), colors=np.zeros((n, 3), np.uint8),
                       normals=normals, viewpoints=rng.normal(size=(n, 3)),
                       laser=np.zeros(n, np.int8), step=np.arange(n, dtype=np.int32))
    t = np.eye(4)
    a = math.radians(30.0)
    t[:3, :3] = [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1]]
    t[:3, 3] = [1.0, 2.0, 3.0]
    moved = transform_cloud(cloud, t)
    assert np.allclose(moved.points, cloud.points @ t[:3, :3].T + t[:3, 3])
    assert np.allclose(moved.viewpoints, cloud.viewpoints @ t[:3, :3].T + t[:3, 3])
    assert np.allclose(moved.normals, cloud.normals @ t[:3, :3].T)
    assert np.array_equal(moved.step, cloud.step)
    # Unknown viewpoints (zeros, as read from PLY) stay unknown.
    blind = PointCloud(cloud.points, cloud.colors, None, np.zeros((n, 3)), cloud.laser,
                       cloud.step)
    assert not np.any(transform_cloud(blind, t).viewpoints)
    assert rotation_angle_deg(t) == pytest.approx(30.0)


def run_cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="triscan")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(list(argv))
    return args.func(args)


def test_merge_command(two_poses, capsys) -> None:
    folder = two_poses["folder"]
    a, b = folder / "a.ply", folder / "b.ply"
    write_ply(two_poses["a"], a)  # with normals, as `triscan scan` writes
    write_ply(two_poses["b"], b)
    out = folder / "both.ply"
    assert run_cli("merge", str(a), str(b), "--out", str(out)) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    assert lines[0].startswith(f"{b}: fitness ") and "RMSE" in lines[0]
    assert "points from 2 clouds written to" in lines[1]
    merged = read_ply(out)
    assert (folder / "both.png").is_file()
    assert np.percentile(surface_distances(two_poses["obj_a"], merged.points), 95) < 0.3

    # A cloud that cannot be registered: one clear error naming the file.
    rng = np.random.default_rng(6)
    other = folder / "speck.ply"
    write_ply(PointCloud(points=rng.uniform(0, 5, (30, 3)) + np.array([0.0, 0.0, 10.0]),
                         colors=np.zeros((30, 3), np.uint8), normals=None,
                         viewpoints=np.zeros((30, 3)), laser=np.zeros(30, np.int8),
                         step=np.zeros(30, np.int32)), other)
    with pytest.raises(InputError, match=r"speck\.ply: registration onto .*a\.ply failed: too few"
                       ) as e:
        run_cli("merge", str(a), str(other), "--out", str(folder / "bad.ply"))
    assert "\n" not in str(e.value)
    assert not (folder / "bad.ply").exists()
    with pytest.raises(InputError, match="at least two clouds"):
        run_cli("merge", str(a), "--out", str(out))
    with pytest.raises(InputError, match=r"--out .*both\.stl"):
        run_cli("merge", str(a), str(b), "--out", str(folder / "both.stl"))
