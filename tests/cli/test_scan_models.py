"""Finished models from ``triscan scan`` and ``triscan reconstruct``: ``--merge-with``,
``--mesh`` and the simulator's second pose (``--sim-pose``), run as a user runs them.

The simulated object is the asymmetric built-in ``block``, scanned standing and
then laid on its side (``--sim-pose x90``), so the standing scan never sees the
underside and the merged model must have it; every check is against the mesh
the simulator rendered.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from cliutil import assert_one_line_error, triscan

from scanner.io.mesh_files import read_mesh
from scanner.io.ply import read_ply
from sim.objects import SimObject, load_object, parse_pose, turn_object
from sim.truth import outer_surface_samples, surface_distances

# 640 x 480 and 60 steps: enough for registration to work, small enough for the default run.
SCAN = ["--sim", "--object", "block", "--resolution", "640x480", "--steps", "60",
        "--no-progress"]


@pytest.fixture(scope="module")
def poses(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``a.ply`` standing; then the side pose merged onto it and meshed, in a session."""
    folder = tmp_path_factory.mktemp("poses")
    first = triscan("scan", *SCAN, "--seed", "1", "--out", "a.ply", cwd=folder)
    assert first.returncode == 0, first.stderr
    second = triscan("scan", *SCAN, "--seed", "2", "--sim-pose", "x90", "--out", "b.ply",
                     "--merge-with", "a.ply", "--mesh", "both.stl", "--mesh-depth", "8",
                     "--mesh-trim", "0", "--session", "sb", cwd=folder)
    assert second.returncode == 0, second.stderr
    (folder / "second.log").write_text(second.stderr)
    return folder


def _viewer_data(page: str) -> dict:
    m = re.search(r'<script type="application/json" id="triscan-data">(.*?)</script>', page, re.S)
    assert m, "no viewer data block"
    return json.loads(m.group(1))


def test_the_merged_scan_covers_the_underside(poses: Path) -> None:
    log = (poses / "second.log").read_text()
    assert "b.ply: fitness" in log and "turned 90.0" in log
    standing = load_object("block")
    a, b = read_ply(poses / "a.ply"), read_ply(poses / "b.ply")
    merged = read_ply(poses / "b.merged.ply")
    assert len(merged) > 0.9 * (len(a) + len(b))  # cleaning drops a few
    # In the standing frame: the side pose saw the underside, the standing scan never did.
    def underside(cloud):  # on the table plane, facing down
        return (cloud.points[:, 2] < 1.0) & (cloud.normals[:, 2] < -0.8)

    assert np.count_nonzero(underside(a)) < 10
    underside = underside(merged)
    assert underside.sum() > 300
    err = surface_distances(standing, merged.points)
    print(f"merged: {len(merged)} points, {underside.sum()} on the underside; to the truth "
          f"p95 {np.percentile(err, 95):.3f} mm, underside p95 "
          f"{np.percentile(err[underside], 95):.3f} mm")
    assert np.percentile(err, 95) < 0.4
    assert np.percentile(err[underside], 95) < 0.4
    assert (poses / "b.merged.png").is_file()


def test_the_mesh_of_both_poses_is_closed_and_on_the_object(poses: Path) -> None:
    mesh = read_mesh(poses / "both.stl")
    assert mesh.is_watertight()  # --mesh-trim 0: closed, and the whole surface was seen
    standing = load_object("block")
    rng = np.random.default_rng(0)
    tri = mesh.vertices[mesh.triangles]
    pick = rng.choice(len(tri), 20000)
    centres = tri[pick].mean(axis=1)
    err = surface_distances(standing, centres)
    # Poisson at depth 8 (0.3 mm cells) over two registered 640 x 480 scans.
    assert np.percentile(err, 95) < 0.5
    assert np.median(err) < 0.15
    # And the other way: the true surface, its underside included, is all in the mesh.
    as_object = SimObject("mesh", mesh.vertices, mesh.triangles)
    truth, _ = outer_surface_samples(standing, 20000, rng)
    back = surface_distances(as_object, truth)
    # Measured 0.45 mm (underside 0.36): Poisson rounds the box's sharp edges by a few cells.
    assert np.percentile(back, 95) < 0.6
    underside = truth[:, 2] < 0.01
    print(f"mesh: {len(mesh)} triangles; mesh to truth p95 {np.percentile(err, 95):.3f} / "
          f"median {np.median(err):.3f} mm; truth to mesh p95 {np.percentile(back, 95):.3f}, "
          f"max {back.max():.3f} mm, underside p95 {np.percentile(back[underside], 95):.3f} mm")
    assert underside.sum() > 1000
    assert np.percentile(back[underside], 95) < 0.5
    assert (poses / "both.mesh.png").is_file()


def test_the_session_report_shows_the_mesh(poses: Path) -> None:
    data = _viewer_data((poses / "sb" / "report.html").read_text())
    assert data["mesh"] is not None
    assert data["mesh"]["triangle_count"] == len(read_mesh(poses / "both.stl"))
    # The view shows the model's own cloud (both poses, in the mesh's frame); the chart
    # counts this scan's points per step.
    assert data["cloud"]["total"] == len(read_ply(poses / "b.merged.ply"))
    page = (poses / "sb" / "report.html").read_text()
    assert "joined with the other poses" in page
    assert page.count('class="bar') == 60


def test_reconstruct_merges_and_meshes_too(poses: Path) -> None:
    proc = triscan("reconstruct", "sb", "--out", "r.ply", "--merge-with", "a.ply",
                   "--mesh", "r.obj", "--mesh-method", "ball", "--mesh-voxel", "1",
                   "--no-progress", cwd=poses)
    assert proc.returncode == 0, proc.stderr
    assert "laser agreement" in proc.stderr and "clean-up:" in proc.stderr
    mesh = read_mesh(poses / "r.obj")
    assert len(mesh) > 1000 and mesh.vertex_colors is not None
    # The same steps and settings: the reconstructed cloud is the scanned one.
    assert np.array_equal(read_ply(poses / "r.ply").points, read_ply(poses / "b.ply").points)
    page = (poses / "r.html").read_text()
    assert _viewer_data(page)["mesh"]["triangle_count"] == len(mesh)


def test_model_mistakes_are_found_before_the_scan(tmp_path: Path) -> None:
    # Each of these would otherwise cost a whole scan: no cloud may be written.
    cases = [
        (["--mesh", "m.xyz"], ("--mesh", "m.xyz", ".stl")),
        (["--mesh", "no/such/m.stl"], ("--mesh", "does not exist")),
        (["--merge-with", "absent.ply"], ("absent.ply", "no such file")),
        (["--merge-with", "s.ply"], ("--merge-with", "s.ply", "--out")),
        (["--sim-pose", "q90"], ("pose", "q90")),
        (["--mesh-depth", "20"], ("depth",)),
    ]
    for extra, needles in cases:
        proc = triscan("scan", *SCAN, "--out", "s.ply", *extra, cwd=tmp_path)
        if extra[0] == "--mesh-depth":  # argparse's own usage error
            assert proc.returncode == 2 and "octree depth" in proc.stderr
        else:
            assert_one_line_error(proc, *needles)
        assert not (tmp_path / "s.ply").exists(), extra


def test_sim_pose_turns_the_object_and_its_colours() -> None:
    standing = load_object("block")
    rot = parse_pose("x90,z30")
    turned, transform = turn_object(standing, rot)
    np.testing.assert_allclose(turned.vertices,
                               standing.vertices @ transform[:3, :3].T + transform[:3, 3])
    assert turned.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    # The paint stays on the body: the same surface point has the same colour in both poses.
    pts, _ = standing.sample_surface(200, np.random.default_rng(1))
    moved = pts @ transform[:3, :3].T + transform[:3, 3]
    foot = np.full(len(pts), 0.2)
    np.testing.assert_allclose(turned.colour(moved, foot), standing.colour(pts, foot),
                               atol=1e-12)
    # x90: y -> z; a 90-degree turn about x, then 30 about z.
    np.testing.assert_allclose(parse_pose("x90") @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    assert np.allclose(parse_pose(""), np.eye(3))
