"""End-to-end simulated scans checked against the simulator's ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from scanner.devices.controller import Controller
from scanner.pipeline.laser_scan import ScanSettings, process_laser_frame, run_scan
from sim.backend import create_rig
from sim.truth import evaluate, stripe_coverage, stripe_truth, surface_distances


@pytest.fixture(scope="module")
def vase_scan():
    """A small full-resolution scan of the default object, with its frames' truth."""
    rig = create_rig(object="vase", seed=3)
    truths: list[np.ndarray] = []

    def hook(step, angle, off, ons):
        for las, _ in ons:
            truths.append(stripe_truth(rig.renderer, angle, las.name))

    with Controller(rig.port) as ctl:
        result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=12),
                          frame_hook=hook)
    yield rig, result, truths
    rig.close()


def test_scan_meets_accuracy_against_ground_truth(vase_scan) -> None:
    rig, result, _ = vase_scan
    assert result.complete and result.steps_done == 12
    acc = evaluate(rig.rig, rig.obj, result.cloud.points, samples=4000)
    print(acc.summary())
    assert acc.points > 12 * 2 * 300
    assert acc.rms_mm <= 0.10
    assert acc.p95_mm <= 0.25


def test_scan_covers_every_stripe(vase_scan) -> None:
    _, result, truths = vase_scan
    truth = np.concatenate(truths)
    # At the scanned angles, almost every point a perfect scanner reports is found.
    assert stripe_coverage(truth, result.cloud.points, 0.5) >= 0.95


def test_both_lasers_and_colours(vase_scan) -> None:
    _, result, _ = vase_scan
    cloud = result.cloud
    assert set(np.unique(cloud.laser)) == {0, 1}
    # Colours come from the laser-off frame: the object's bands, not laser red.
    red_dominant = (cloud.colors[:, 0] > 1.5 * cloud.colors[:, 1] + 30).mean()
    assert red_dominant < 0.2
    assert cloud.colors.std(axis=0).min() > 10  # the texture varies


def test_noise_free_triangulation_is_exact() -> None:
    """Noise-free render: the error is only the stripe centre's pixel sampling."""
    rig = create_rig(object="cube", seed=0, noise=False)
    cal = rig.ground_truth
    settings = ScanSettings(steps=1)
    try:
        for angle in (0.0, 30.0):
            off = rig.renderer.render(angle, (False, False))
            on = rig.renderer.render(angle, (True, False))
            pts, _ = process_laser_frame(on, off, cal, cal.laser("left"), angle, settings)
            err = surface_distances(rig.obj, pts)
            assert len(pts) > 300
            assert np.sqrt(np.mean(err ** 2)) < 0.03
            assert np.percentile(err, 99) < 0.08
    finally:
        rig.close()


def test_wrong_calibration_is_visible_in_accuracy() -> None:
    """The accuracy check can fail: a plane 1 mm off gives millimetre errors."""
    from dataclasses import replace

    from scanner.processing.geometry import Plane

    rig = create_rig(object="cylinder", seed=1, noise=False)
    cal = rig.ground_truth
    las = cal.laser("left")
    bad = replace(las, plane=Plane(las.plane.normal, las.plane.distance + 1.0))
    off = rig.renderer.render(0.0, (False, False))
    on = rig.renderer.render(0.0, (True, False))
    good_pts, _ = process_laser_frame(on, off, cal, las, 0.0, ScanSettings(steps=1))
    bad_pts, _ = process_laser_frame(on, off, cal, bad, 0.0, ScanSettings(steps=1))
    assert np.median(surface_distances(rig.obj, good_pts)) < 0.05
    assert np.median(surface_distances(rig.obj, bad_pts)) > 0.5
    rig.close()


def test_user_mesh_file_scans_accurately(tmp_path) -> None:
    """Any STL in millimetres: a standing torus (a through hole, saddle-shaped inner wall)."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_torus(torus_radius=32.0, tube_radius=11.0,
                                                  radial_resolution=120, tubular_resolution=60)
    mesh.rotate(mesh.get_rotation_matrix_from_xyz((np.pi / 2, 0.0, 0.0)), center=(0, 0, 0))
    mesh.translate((5.0, -3.0, 40.0))  # placement must not depend on where the file puts it
    mesh.compute_triangle_normals()
    path = tmp_path / "torus.stl"
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    rig = create_rig(object=str(path), seed=9)
    assert abs(rig.obj.vertices[:, 2].min()) < 1e-9
    assert np.abs(rig.obj.vertices[:, :2].max(axis=0) + rig.obj.vertices[:, :2].min(axis=0)).max() \
        < 1e-6
    with Controller(rig.port) as ctl:
        result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=6))
    err = surface_distances(rig.obj, result.cloud.points)
    rig.close()
    assert len(err) > 2000
    assert np.sqrt(np.mean(err ** 2)) <= 0.10
    assert np.percentile(err, 95) <= 0.25
