"""Laser agreement, cleaning, meshing, mesh files and the mesh preview (scanner.models.mesh,
scanner.cli.mesh).

The scans are small simulated ones (320 x 240 camera, 120 steps, the table
turned fast) checked against the simulator's true mesh.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from scanner.cli.mesh import add_parser
from scanner.devices.controller import Controller
from scanner.errors import InputError
from scanner.io.mesh_files import read_mesh, write_mesh
from scanner.io.ply import write_ply
from scanner.models.cloud import PointCloud, clean, orient_normals, voxel_down
from scanner.models.lasers import merge_lasers
from scanner.models.mesh import Mesh, ball_pivot_mesh, poisson_mesh, simplify
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from scanner.report.preview import PREVIEW_BACKGROUND_RGB, render_mesh_preview
from sim.backend import create_rig
from sim.objects import SimObject
from sim.truth import surface_distances


def sim_scan(obj: str, *, width: int = 320, height: int = 240, steps: int = 120,
             seed: int = 1) -> tuple[SimObject, PointCloud]:
    """A simulated laser scan of ``obj``: its true mesh and the cloud."""
    rig = create_rig(object=obj, width=width, height=height, seed=seed)
    try:
        with Controller(rig.port) as ctl:
            # The table's real-time motion would dominate the test's time.
            ctl.set_setting("speed", 36000)
            ctl.set_setting("accel", 1000000)
            result = run_scan(ctl, rig.camera, rig.ground_truth, ScanSettings(steps=steps))
        assert result.complete
        return rig.obj, result.cloud
    finally:
        rig.close()


@pytest.fixture(scope="module")
def vase() -> tuple[SimObject, PointCloud]:
    return sim_scan("vase")


@pytest.fixture(scope="module")
def vase_clean(vase) -> PointCloud:
    return clean(vase[1])[0]


@pytest.fixture(scope="module")
def vase_mesh(vase_clean) -> Mesh:
    # Depth 7: a 1 mm cell, about the spacing of a 320 x 240 scan's points.
    return poisson_mesh(vase_clean, depth=7)


def _cloud(points: np.ndarray, **kw) -> PointCloud:
    n = len(points)
    fields = {"colors": np.full((n, 3), 200, np.uint8), "normals": None,
              "viewpoints": np.zeros((n, 3)), "laser": np.zeros(n, np.int8),
              "step": np.zeros(n, np.int32)}
    fields.update(kw)
    return PointCloud(points=points, **fields)


# --------------------------------------------------------------------------- lasers


def test_two_lasers_of_a_sim_scan_agree(vase) -> None:
    _, cloud = vase
    merged, agreement = merge_lasers(cloud)
    print(agreement.summary(), agreement.pairs)
    assert len(merged) == len(cloud)
    assert np.all(np.diff(merged.laser) >= 0)  # grouped by laser
    assert agreement.lasers == (0, 1) and sum(agreement.points) == len(cloud)
    assert agreement.note == ""
    assert agreement.overlap > 0.2
    # Measured 0.059 mm RMS, 0.12 mm p95, offset -0.003 mm, against 0.2 mm point noise.
    assert agreement.rms_mm < 0.1
    assert agreement.p95_mm < 0.2
    (pair,) = agreement.pairs
    assert abs(pair.mean_mm) < 0.03
    assert pair.noise_mm > agreement.rms_mm  # the local fit averages the noise out


def test_laser_offset_is_measured(vase) -> None:
    """Laser 1's points moved 0.3 mm away from the axis: a calibration error shows as a bias."""
    _, cloud = vase
    pts = cloud.points.copy()
    one = cloud.laser == 1
    r = np.hypot(pts[one, 0], pts[one, 1])
    pts[one, :2] *= (1.0 + 0.3 / r)[:, None]
    shifted = PointCloud(pts, cloud.colors, None, cloud.viewpoints, cloud.laser, cloud.step)
    _, agreement = merge_lasers(shifted)
    (pair,) = agreement.pairs
    print(agreement.summary())
    # The vase's surface leans by up to about 35 degrees, so 0.3 mm radially is 0.25-0.3 mm
    # along the normal.
    assert 0.2 < pair.mean_mm < 0.32
    assert agreement.rms_mm > 0.2


def test_one_laser_gives_nan_and_says_so(vase) -> None:
    _, cloud = vase
    merged, agreement = merge_lasers(cloud.select(cloud.laser == 0))
    assert len(merged) == np.count_nonzero(cloud.laser == 0)
    assert np.isnan(agreement.rms_mm) and np.isnan(agreement.p95_mm)
    assert agreement.overlap == 0.0 and agreement.pairs == ()
    assert "only laser 0" in agreement.note and "only laser 0" in agreement.summary()
    _, empty = merge_lasers(PointCloud.empty())
    assert "no points" in empty.note


# --------------------------------------------------------------------------- cleaning


def test_clean_removes_the_table_and_injected_outliers(vase) -> None:
    _, cloud = vase
    assert cloud.points[:, 2].min() >= 0.5  # the scan drops the table itself
    rng = np.random.default_rng(7)
    n_table = 300
    table = np.column_stack([rng.uniform(-60, 60, (n_table, 2)), rng.uniform(-0.2, 0.45, n_table)])
    # Isolated points in the air around the object, at least 8 mm from any scanned point.
    tree = cKDTree(cloud.points)
    cand = rng.uniform([-70, -70, 2], [70, 70, 130], (4000, 3))
    far = cand[tree.query(cand)[0] > 8.0]
    far = far[cKDTree(far).query(far, k=2)[0][:, 1] > 8.0][:60]  # and from each other
    assert len(far) == 60
    extra = np.concatenate([table, far])
    m = len(extra)
    dirty = PointCloud.concatenate([cloud, _cloud(extra, viewpoints=np.tile([0, -300, 110], (m, 1)),
                                                  laser=np.zeros(m, np.int8))])
    cleaned, report = clean(dirty)
    print(report.summary())
    assert report.input == len(cloud) + m
    assert report.table == n_table
    assert report.voxel == 0
    assert report.kept == len(cleaned) == report.input - report.table - report.statistical \
        - report.radius
    gone = cKDTree(cleaned.points).query(far)[0] > 0
    assert gone.all(), f"{np.count_nonzero(~gone)} injected outliers kept"
    # Few real points go (measured: none, the 60 injected outliers exactly).
    lost = len(cloud) - (cKDTree(far).query(cleaned.points)[0] > 0).sum()
    assert lost < 0.01 * len(cloud)
    # Normals: unit, toward the camera that saw each point.
    assert np.allclose(np.linalg.norm(cleaned.normals, axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", cleaned.normals,
                            cleaned.viewpoints - cleaned.points) >= 0)


def test_clean_stages_can_be_switched_off(vase) -> None:
    _, cloud = vase
    cleaned, report = clean(cloud, table_mm=None, statistical=None, radius=None)
    assert len(cleaned) == len(cloud) and report.kept == len(cloud)
    assert report.table == report.statistical == report.radius == report.voxel == 0
    with pytest.raises(ValueError):
        clean(cloud, voxel_mm=0.0)


def test_voxel_thinning_keeps_colours_and_fields(vase) -> None:
    _, cloud = vase
    thin, report = clean(cloud, voxel_mm=2.0)
    assert report.voxel > 0.5 * len(cloud)
    assert len(thin) == report.kept
    # No two points share a cube; each is within a cube's diagonal of a real point.
    assert cKDTree(cloud.points).query(thin.points)[0].max() < 2.0 * np.sqrt(3)
    assert thin.colors.std(axis=0).min() > 10  # averaged colours, still the object's bands
    assert set(np.unique(thin.laser)) <= {0, 1}
    assert np.all(np.einsum("ij,ij->i", thin.normals, thin.viewpoints - thin.points) >= 0)
    direct = voxel_down(cloud, 2.0)
    assert len(direct) >= len(thin)  # clean() also removed outliers before thinning


def test_normals_outward_without_viewpoints() -> None:
    """A cloud read from PLY has no viewpoints: orientation falls back on the surface itself."""
    rng = np.random.default_rng(3)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = 30.0 * d + [5.0, -2.0, 40.0]
    oriented = orient_normals(_cloud(pts), radius_mm=6.0)
    outward = np.einsum("ij,ij->i", oriented.normals, d)
    assert np.mean(outward > 0.9) > 0.99
    # With normals in the file (here: inward ones), the new normals follow them.
    inward = orient_normals(_cloud(pts, normals=-d), radius_mm=6.0)
    assert np.all(np.einsum("ij,ij->i", inward.normals, d) < 0)


def test_normals_of_a_scan_joined_with_a_cloud_read_from_ply() -> None:
    """Half the points have viewpoints (this scan), half only normals (a PLY): both halves
    end up outward (toward the origin would turn the PLY half inward)."""
    rng = np.random.default_rng(4)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = 30.0 * d
    viewpoints = np.where((np.arange(4000) % 2 == 0)[:, None], 300.0 * d, 0.0)
    joined = orient_normals(_cloud(pts, normals=d, viewpoints=viewpoints), radius_mm=6.0)
    assert np.all(np.einsum("ij,ij->i", joined.normals, d) > 0)


# --------------------------------------------------------------------------- meshing


def test_poisson_of_a_closed_object_is_watertight_and_on_the_surface(vase, vase_mesh) -> None:
    obj, _ = vase
    mesh = vase_mesh
    assert mesh.is_watertight()
    assert mesh.is_edge_manifold() and mesh.boundary_edges() == 0
    err = surface_distances(obj, mesh.vertices)
    rms = float(np.sqrt(np.mean(err ** 2)))
    print(f"{len(mesh)} triangles: RMS {rms:.3f}, p95 {np.percentile(err, 95):.3f}, max "
          f"{err.max():.3f} mm")
    # Measured: RMS 0.113 mm, p95 0.224 mm, max 0.435 mm (the base and rim edges).
    assert rms < 0.2
    assert np.percentile(err, 95) < 0.35
    assert err.max() < 0.8
    true = Mesh(obj.vertices, obj.triangles)
    # Measured +0.12 % (the true vase: 420 279 mm^3).
    assert mesh.volume_mm3 == pytest.approx(true.volume_mm3, rel=0.015)
    assert mesh.area_mm2 == pytest.approx(true.area_mm2, rel=0.03)
    assert mesh.vertex_colors is not None and mesh.vertex_colors.std(axis=0).min() > 10
    # Outward normals: pointing away from the axis on the vase's side.
    side = (mesh.vertices[:, 2] > 20) & (mesh.vertices[:, 2] < 90)
    radial = mesh.vertices[side, :2] / np.linalg.norm(mesh.vertices[side, :2], axis=1)[:, None]
    assert np.mean(np.einsum("ij,ij->i", mesh.normals[side, :2], radial) > 0) > 0.99


def test_trimming_opens_what_the_scan_never_saw() -> None:
    """A sphere with a window where no point was seen: trimmed, the window stays open."""
    rng = np.random.default_rng(5)
    d = rng.normal(size=(8000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # The window faces (1, -1, 1), so it is nowhere near the bounding box (no crop there).
    window = np.array([1.0, -1.0, 1.0]) / np.sqrt(3.0)
    d = d[d @ window < np.cos(np.radians(35.0))]
    pts = 40.0 * d + [0.0, 0.0, 50.0] + rng.normal(scale=0.05, size=d.shape)
    cloud = _cloud(pts, normals=d)
    trimmed = poisson_mesh(cloud, depth=6, floor_mm=None)
    closed = poisson_mesh(cloud, depth=6, floor_mm=None, density_quantile=0.0)

    def in_window(mesh: Mesh) -> int:
        u = mesh.vertices - [0.0, 0.0, 50.0]
        return int(np.sum(u @ window > 0.87 * np.linalg.norm(u, axis=1)))  # within 30 degrees

    assert closed.is_watertight()
    assert trimmed.boundary_edges() > 0 and not trimmed.is_watertight()
    assert np.isnan(trimmed.volume_mm3)
    # Measured: 315 extrapolated vertices in the window when closed, 21 left when trimmed.
    assert in_window(trimmed) < 0.2 * in_window(closed)
    r = np.linalg.norm(trimmed.vertices - [0.0, 0.0, 50.0], axis=1)
    assert np.percentile(np.abs(r - 40.0), 99) < 0.5  # measured 0.29 mm


def test_ball_pivoting_interpolates_the_points(vase, vase_clean) -> None:
    obj, _ = vase
    mesh = ball_pivot_mesh(vase_clean)
    assert len(mesh) > len(vase_clean)  # about two triangles per point
    assert mesh.is_edge_manifold()
    # Its vertices are the cleaned points themselves.
    assert cKDTree(vase_clean.points).query(mesh.vertices)[0].max() < 1e-9
    err = surface_distances(obj, mesh.vertices)
    assert np.percentile(err, 95) < 0.5  # the scan's own error (measured 0.36 mm)


def test_too_few_points_is_an_input_error() -> None:
    with pytest.raises(InputError, match="need at least 4"):
        poisson_mesh(_cloud(np.zeros((3, 3))))


def test_small_holes_are_closed_even_among_flipped_triangles() -> None:
    """A hole of two triangles whose neighbours disagree in orientation (what Open3D's own
    filler gives up on) is closed with a fan whose chords are not edges already."""
    import open3d as o3d

    from scanner.models.mesh.repair import fan_fill as _fan_fill

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=20.0, resolution=20)
    v, t = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
    # Two triangles sharing an edge: a four-edge hole; flip a neighbour of it.
    e0 = {frozenset(p) for p in ((t[100][0], t[100][1]), (t[100][1], t[100][2]),
                                 (t[100][2], t[100][0]))}
    other = next(i for i in range(len(t)) if i != 100 and any(
        frozenset(p) in e0 for p in ((t[i][0], t[i][1]), (t[i][1], t[i][2]), (t[i][2], t[i][0]))))
    holed = np.delete(t, [100, other], axis=0)
    holed[5] = holed[5][::-1]
    assert Mesh(v, holed).boundary_edges() == 4
    closed = _fan_fill(v, holed, np.inf)
    assert len(closed) == len(t) and Mesh(v, closed).boundary_edges() == 0
    assert Mesh(v, closed).is_edge_manifold()
    # A perimeter limit leaves a larger hole open.
    assert len(_fan_fill(v, holed, 1.0)) == len(holed)


def test_simplify_for_display_keeps_the_shape(vase, vase_mesh) -> None:
    obj, _ = vase
    small = simplify(vase_mesh, len(vase_mesh) // 10)
    assert 0 < len(small) <= len(vase_mesh) // 10
    assert small.vertex_colors is not None and small.normals is not None
    err = surface_distances(obj, small.vertices)
    assert np.percentile(err, 95) < 0.5  # a tenth of the triangles, still on the vase
    assert simplify(vase_mesh, len(vase_mesh)) is vase_mesh
    with pytest.raises(ValueError, match="max_triangles"):
        simplify(vase_mesh, 3)


def test_watertight_needs_no_self_intersection_and_one_orientation() -> None:
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=10.0, resolution=20)
    one = Mesh(np.asarray(sphere.vertices), np.asarray(sphere.triangles))
    assert one.is_watertight()
    assert one.volume_mm3 == pytest.approx(4 / 3 * np.pi * 1000, rel=0.02)
    # Two closed spheres passing through each other: closed and manifold, but not watertight.
    two = Mesh(np.concatenate([one.vertices, one.vertices + np.array([8.0, 0.0, 0.0])]),
               np.concatenate([one.triangles, one.triangles + len(one.vertices)]))
    assert two.boundary_edges() == 0 and two.is_edge_manifold()
    assert not two.is_watertight()
    flipped = Mesh(one.vertices, one.triangles.copy())
    flipped.triangles[0] = flipped.triangles[0, ::-1]
    assert not flipped.is_watertight()
    with pytest.raises(ValueError, match="triangle indices"):
        Mesh(one.vertices, one.triangles + len(one.vertices))


# --------------------------------------------------------------------------- files


@pytest.fixture
def coloured_mesh() -> Mesh:
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=25.0, resolution=16)
    sphere.compute_vertex_normals()
    v = np.asarray(sphere.vertices) + np.array([1.25, -3.5, 30.0])
    rng = np.random.default_rng(2)
    return Mesh(v, np.asarray(sphere.triangles), rng.integers(0, 256, (len(v), 3)),
                np.asarray(sphere.vertex_normals))


@pytest.mark.parametrize("suffix", [".ply", ".stl", ".obj"])
def test_mesh_file_round_trip(tmp_path, coloured_mesh, suffix) -> None:
    mesh = coloured_mesh
    path = tmp_path / f"model{suffix}"
    write_mesh(mesh, path)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left
    back = read_mesh(path)
    assert len(back) == len(mesh) and len(back.vertices) == len(mesh.vertices)
    tol = {".ply": 0.0, ".stl": 1e-5, ".obj": 1e-6}[suffix]  # STL is float32
    dist, idx = cKDTree(mesh.vertices).query(back.vertices)
    assert dist.max() <= tol * 100
    # The same triangles, up to the vertex order a format imposes.
    same = {tuple(sorted(t)) for t in idx[back.triangles]}
    assert same == {tuple(sorted(t)) for t in mesh.triangles}
    assert back.is_watertight()
    if suffix == ".stl":
        assert back.vertex_colors is None and back.normals is None
    else:
        assert np.array_equal(back.vertex_colors, mesh.vertex_colors[idx])
        assert np.allclose(back.normals, mesh.normals[idx], atol=1e-6)


def test_mesh_file_errors(tmp_path, coloured_mesh) -> None:
    with pytest.raises(InputError, match=r"cannot write mesh .*model\.xyz: unknown file type"):
        write_mesh(coloured_mesh, tmp_path / "model.xyz")
    missing = tmp_path / "no" / "model.stl"
    with pytest.raises(InputError, match=r"model\.stl: folder .* does not exist") as info:
        write_mesh(coloured_mesh, missing)
    assert "\n" not in str(info.value)
    folder = tmp_path / "dir.ply"
    folder.mkdir()
    with pytest.raises(InputError, match="it is a directory"):
        write_mesh(coloured_mesh, folder)
    with pytest.raises(InputError, match="no such file"):
        read_mesh(tmp_path / "absent.obj")
    junk = tmp_path / "junk.stl"
    junk.write_text("not a mesh\n")
    with pytest.raises(InputError, match="no triangles"):
        read_mesh(junk)
    with pytest.raises(InputError, match="unknown file type"):
        read_mesh(tmp_path / "model.dae")


# --------------------------------------------------------------------------- preview


def test_mesh_preview_shows_the_object(tmp_path, vase_mesh) -> None:
    path = tmp_path / "mesh.png"
    render_mesh_preview(vase_mesh, path, size=(480, 360))
    img = cv2.imread(str(path))
    assert img.shape == (360, 480, 3)
    rgb = img[..., ::-1].reshape(-1, 3)
    background = np.all(rgb == PREVIEW_BACKGROUND_RGB, axis=1)
    assert 0.15 < 1.0 - background.mean() < 0.8  # the object fills a good part of each panel
    assert len(np.unique(rgb, axis=0)) > 200  # shaded and coloured, not flat
    # Panels front, side / top, iso: the middle of each shows the vase.
    grid = background.reshape(360, 480)
    for y in (95, 265):
        for x in (120, 360):
            assert not grid[y - 3:y + 4, x - 3:x + 4].any(), (y, x)

    empty = tmp_path / "empty.png"
    render_mesh_preview(Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32)), empty, size=(200, 150))
    assert cv2.imread(str(empty)).shape == (150, 200, 3)
    with pytest.raises(InputError, match="unknown preview view"):
        render_mesh_preview(vase_mesh, path, views=("sideways",))
    with pytest.raises(InputError, match="does not exist"):
        render_mesh_preview(vase_mesh, tmp_path / "no" / "x.png")


# --------------------------------------------------------------------------- command line


def run_cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="triscan")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(list(argv))
    return args.func(args)


def test_mesh_command(tmp_path, vase, capsys) -> None:
    _, cloud = vase
    from scanner.models.cloud import estimate_normals

    src = tmp_path / "vase.ply"
    write_ply(estimate_normals(cloud), src)  # as `triscan scan` writes it
    out = tmp_path / "vase.stl"
    assert run_cli("mesh", str(src), "--out", str(out), "--depth", "6") == 0
    agreement, cleanup, line = capsys.readouterr().out.strip().splitlines()
    # The PLY keeps each point's laser, so the lasers' agreement is measured from the file.
    assert agreement.startswith("laser agreement over") and "RMS" in agreement
    assert cleanup.startswith(f"clean-up: {len(cloud)} points in")
    assert f"{len(cloud)} points in" in line and ", watertight;" in line
    mesh = read_mesh(out)
    assert mesh.is_watertight()
    assert (tmp_path / "vase.mesh.png").is_file()

    ball = tmp_path / "ball.obj"
    assert run_cli("mesh", str(src), "--out", str(ball), "--method", "ball", "--voxel", "2",
                   "--preview", str(tmp_path / "ball-preview.png")) == 0
    assert read_mesh(ball).vertex_colors is not None
    assert (tmp_path / "ball-preview.png").is_file()

    with pytest.raises(InputError, match=r"--out .*vase\.xyz"):
        run_cli("mesh", str(src), "--out", str(tmp_path / "vase.xyz"))
    with pytest.raises(InputError, match=r"folder .* does not exist"):
        run_cli("mesh", str(src), "--out", str(tmp_path / "no" / "vase.stl"))
    with pytest.raises(InputError, match="no such file"):
        run_cli("mesh", str(tmp_path / "absent.ply"), "--out", str(out))
