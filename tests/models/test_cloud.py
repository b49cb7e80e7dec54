"""Tests of scanner.models.cloud: the container, normals, PLY round trip and the preview."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from scanner.errors import InputError
from scanner.io.ply import read_ply, write_ply
from scanner.models.cloud import PointCloud, estimate_normals
from scanner.report.preview import PREVIEW_BACKGROUND_RGB, render_preview

CENTRE = np.array([0.0, 0.0, 30.0])  # sphere centre above the table, mm
RADIUS = 25.0  # mm
RED = (220, 40, 40)
BLUE = (40, 60, 220)


def sphere_cloud(n: int = 20000, seed: int = 0) -> tuple[PointCloud, np.ndarray]:
    """Sphere, red where x > 0 and blue where x < 0, each point seen from outside.

    Returns the cloud and the (n, 3) true outward unit normals.
    """
    rng = np.random.default_rng(seed)
    radial = rng.normal(size=(n, 3))
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    points = CENTRE + RADIUS * radial
    # Cameras 250 mm out, off the radial direction but still on the visible side.
    jitter = rng.normal(size=(n, 3)) * 0.4
    view_dir = radial + jitter
    view_dir /= np.linalg.norm(view_dir, axis=1, keepdims=True)
    back = np.einsum("ij,ij->i", view_dir, radial) < 0.3
    view_dir[back] = radial[back]
    viewpoints = points + 250.0 * view_dir
    colors = np.where(points[:, :1] > 0, RED, BLUE).astype(np.uint8)
    cloud = PointCloud(
        points=points,
        colors=colors,
        normals=None,
        viewpoints=viewpoints,
        laser=(np.arange(n) % 2).astype(np.int8),
        step=(np.arange(n) // 100).astype(np.int32),
    )
    return cloud, radial


@pytest.fixture(scope="module")
def sphere() -> tuple[PointCloud, np.ndarray]:
    return sphere_cloud()


@pytest.fixture(scope="module")
def sphere_with_normals(sphere: tuple[PointCloud, np.ndarray]) -> PointCloud:
    return estimate_normals(sphere[0])


# ---------------------------------------------------------------- container


def test_len_select_concatenate(sphere: tuple[PointCloud, np.ndarray]) -> None:
    cloud, _ = sphere
    assert len(cloud) == 20000
    assert cloud.points.dtype == np.float64 and cloud.colors.dtype == np.uint8
    assert cloud.laser.dtype == np.int8 and cloud.step.dtype == np.int32

    left = cloud.select(cloud.points[:, 0] < 0)
    right = cloud.select(np.flatnonzero(cloud.points[:, 0] >= 0))
    assert len(left) + len(right) == len(cloud)
    assert np.all(left.colors == BLUE)

    joined = PointCloud.concatenate([left, right])
    assert len(joined) == len(cloud)
    assert joined.normals is None
    np.testing.assert_array_equal(joined.points[: len(left)], left.points)
    np.testing.assert_array_equal(joined.step[len(left):], right.step)

    assert len(PointCloud.concatenate([])) == 0
    assert len(cloud.select(np.array([], dtype=int))) == 0


def test_concatenate_keeps_normals_only_if_all_have_them(
    sphere_with_normals: PointCloud,
) -> None:
    a = sphere_with_normals.select(np.arange(10))
    b = sphere_with_normals.select(np.arange(10, 30))
    both = PointCloud.concatenate([a, PointCloud.empty(), b])
    assert both.normals is not None and both.normals.shape == (30, 3)
    no_normals = PointCloud(a.points, a.colors, None, a.viewpoints, a.laser, a.step)
    assert PointCloud.concatenate([b, no_normals]).normals is None


@pytest.mark.parametrize(
    ("field", "bad", "fragment"),
    [
        ("points", np.zeros((5, 2)), "points must have shape (N, 3), got (5, 2)"),
        ("colors", np.zeros((4, 3), np.uint8), "colors must have shape (5, 3)"),
        ("normals", np.zeros((5, 4)), "normals must have shape (N, 3) = (5, 3), got (5, 4)"),
        ("viewpoints", np.zeros((6, 3)), "viewpoints must have shape"),
        ("laser", np.zeros((5, 1), np.int8), "laser must have shape (5,)"),
        ("step", np.zeros(3, np.int32), "step must have shape (5,) to match points, got (3,)"),
        ("colors", np.full((5, 3), 0.5), "colors must be an integer array"),
        ("colors", np.full((5, 3), 300), "colors values must lie in [0, 255]"),
        ("points", np.full((5, 3), np.nan), "points contains NaN"),
    ],
)
def test_shape_validation(field: str, bad: np.ndarray, fragment: str) -> None:
    fields = {
        "points": np.zeros((5, 3)),
        "colors": np.zeros((5, 3), np.uint8),
        "normals": None,
        "viewpoints": np.zeros((5, 3)),
        "laser": np.zeros(5, np.int8),
        "step": np.zeros(5, np.int32),
    }
    fields[field] = bad
    with pytest.raises(ValueError) as info:
        PointCloud(**fields)
    assert fragment in str(info.value)


def test_select_rejects_wrong_mask_length(sphere: tuple[PointCloud, np.ndarray]) -> None:
    with pytest.raises(ValueError, match="mask must have shape"):
        sphere[0].select(np.ones(3, bool))


# ---------------------------------------------------------------- normals


def test_normals_point_outward(
    sphere: tuple[PointCloud, np.ndarray], sphere_with_normals: PointCloud
) -> None:
    cloud, radial = sphere
    assert cloud.normals is None  # input untouched
    normals = sphere_with_normals.normals
    assert normals is not None and normals.shape == (len(cloud), 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    outward = np.einsum("ij,ij->i", normals, radial)
    assert np.mean(outward > 0) > 0.99
    assert np.median(outward) > 0.98  # and they are actually close to the true normals


def test_isolated_point_gets_normal_toward_viewpoint() -> None:
    cloud = PointCloud(
        points=np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]),
        colors=np.zeros((2, 3), np.uint8),
        normals=None,
        viewpoints=np.array([[0.0, -10.0, 0.0], [100.0, 0.0, -5.0]]),
        laser=np.zeros(2, np.int8),
        step=np.zeros(2, np.int32),
    )
    normals = estimate_normals(cloud).normals
    np.testing.assert_allclose(normals, [[0, -1, 0], [0, 0, -1]], atol=1e-12)


def test_normals_of_empty_cloud() -> None:
    out = estimate_normals(PointCloud.empty())
    assert len(out) == 0 and out.normals is not None and out.normals.shape == (0, 3)


# ---------------------------------------------------------------- PLY


def test_ply_round_trip(sphere_with_normals: PointCloud, tmp_path: Path) -> None:
    path = tmp_path / "scan.ply"
    write_ply(sphere_with_normals, path)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian")
    back = read_ply(path)
    assert len(back) == len(sphere_with_normals)
    f32 = np.finfo(np.float32).eps
    np.testing.assert_allclose(back.points, sphere_with_normals.points, rtol=f32, atol=1e-4)
    np.testing.assert_array_equal(back.colors, sphere_with_normals.colors)
    assert back.normals is not None
    np.testing.assert_allclose(back.normals, sphere_with_normals.normals, atol=1e-6)
    np.testing.assert_array_equal(back.laser, sphere_with_normals.laser)
    np.testing.assert_array_equal(back.step, sphere_with_normals.step)
    assert not back.viewpoints.any()
    assert not list(tmp_path.glob(".tmp-*"))  # temporary file renamed away


def test_ply_keeps_laser_and_step_and_other_readers_still_read_it(tmp_path: Path) -> None:
    import open3d as o3d

    rng = np.random.default_rng(3)
    n = 500
    cloud = PointCloud(points=rng.normal(size=(n, 3)) * 20, colors=rng.integers(0, 256, (n, 3),
                       dtype=np.uint8), normals=None, viewpoints=np.zeros((n, 3)),
                       laser=rng.integers(0, 2, n).astype(np.int8),
                       step=rng.integers(0, 200, n).astype(np.int32))
    write_ply(cloud, tmp_path / "c.ply")
    back = read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(back.points, cloud.points)  # doubles: exact
    np.testing.assert_array_equal(back.laser, cloud.laser)
    np.testing.assert_array_equal(back.step, cloud.step)
    # A program that knows nothing of triscan's fields (Open3D here) reads the same points.
    pc = o3d.io.read_point_cloud(str(tmp_path / "c.ply"))
    np.testing.assert_array_equal(np.asarray(pc.points), cloud.points)
    np.testing.assert_allclose(np.asarray(pc.colors) * 255, cloud.colors, atol=1e-6)
    # And a PLY written by another program (Open3D, no triscan fields) reads with zeros there.
    o3d.io.write_point_cloud(str(tmp_path / "o.ply"), pc)
    other = read_ply(tmp_path / "o.ply")
    np.testing.assert_allclose(other.points, cloud.points)
    assert not other.laser.any() and not other.step.any()


def test_ply_round_trip_without_normals_and_empty(
    sphere: tuple[PointCloud, np.ndarray], tmp_path: Path
) -> None:
    write_ply(sphere[0], tmp_path / "a.ply")
    assert read_ply(tmp_path / "a.ply").normals is None
    write_ply(PointCloud.empty(), tmp_path / "empty.ply")
    assert len(read_ply(tmp_path / "empty.ply")) == 0


def test_write_ply_errors(sphere: tuple[PointCloud, np.ndarray], tmp_path: Path) -> None:
    missing = tmp_path / "no" / "such" / "dir" / "scan.ply"
    with pytest.raises(InputError, match=r"cannot write point cloud to .*scan\.ply: .*exist"):
        write_ply(sphere[0], missing)
    (tmp_path / "adir").mkdir()
    with pytest.raises(InputError, match="cannot write point cloud to"):
        write_ply(sphere[0], tmp_path / "adir")


def test_read_ply_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read_ply(tmp_path / "missing.ply")
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"this is not a point cloud")
    with pytest.raises(InputError, match="not a PLY file"):
        read_ply(garbage)
    truncated = tmp_path / "truncated.ply"
    cloud, _ = sphere_cloud(200)
    write_ply(cloud, truncated)
    truncated.write_bytes(truncated.read_bytes()[:-1000])
    with pytest.raises(InputError, match="truncated"):
        read_ply(truncated)


# ---------------------------------------------------------------- preview


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert bgr is not None, f"{path} is not a readable image"
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def test_preview_panels_show_object_and_colours(
    sphere_with_normals: PointCloud, tmp_path: Path
) -> None:
    path = tmp_path / "preview.png"
    render_preview(sphere_with_normals, path, size=(800, 600))
    img = _read_rgb(path)
    assert img.shape == (600, 800, 3)

    background = np.all(img == PREVIEW_BACKGROUND_RGB, axis=2)
    grid = img[: 600 - 40]  # leave out the footer
    panels = [grid[:280, :400], grid[:280, 400:], grid[280:, :400], grid[280:, 400:]]
    for panel, bg in zip(panels, [background[:280, :400], background[:280, 400:],
                                  background[280:560, :400], background[280:560, 400:]],
                         strict=True):
        covered = 1.0 - bg.mean()
        assert covered > 0.15, "panel shows almost nothing"
        assert covered < 0.8, "panel is not framed with background around the object"
        assert panel.shape[0] > 0

    # Front view looks along +y with +x to the right: blue half left, red half right.
    front = img[:280, :400].astype(int)
    reddish = (front[..., 0] > front[..., 2] + 60) & (front[..., 0] > 80)
    blueish = (front[..., 2] > front[..., 0] + 60) & (front[..., 2] > 80)
    assert reddish.sum() > 2000 and blueish.sum() > 2000
    cols = np.arange(400)
    assert cols[reddish.any(axis=0)].mean() > cols[blueish.any(axis=0)].mean()

    # Shading from normals: the red half is not one flat colour.
    assert np.ptp(front[..., 0][reddish]) > 60


def test_preview_without_normals_and_other_layout(
    sphere: tuple[PointCloud, np.ndarray], tmp_path: Path
) -> None:
    path = tmp_path / "one.png"
    render_preview(sphere[0], path, size=(320, 240), views=("top",))
    img = _read_rgb(path)
    assert img.shape == (240, 320, 3)
    assert (~np.all(img == PREVIEW_BACKGROUND_RGB, axis=2)).mean() > 0.1


def test_preview_ignores_outliers_for_framing(
    sphere_with_normals: PointCloud, tmp_path: Path
) -> None:
    outliers = sphere_with_normals.select(np.arange(20))
    outliers.points = outliers.points + np.array([5000.0, 5000.0, 5000.0])
    cloud = PointCloud.concatenate([sphere_with_normals, outliers])
    path = tmp_path / "outliers.png"
    render_preview(cloud, path, size=(400, 300), views=("front",))
    img = _read_rgb(path)
    assert (~np.all(img == PREVIEW_BACKGROUND_RGB, axis=2)).mean() > 0.15


def test_preview_empty_cloud(tmp_path: Path) -> None:
    path = tmp_path / "empty.png"
    render_preview(PointCloud.empty(), path, size=(400, 300))
    img = _read_rgb(path)
    assert img.shape == (300, 400, 3)
    assert (~np.all(img == PREVIEW_BACKGROUND_RGB, axis=2)).any()  # the "no points" text


def test_preview_errors(sphere: tuple[PointCloud, np.ndarray], tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"cannot write preview to .*p\.png: .*exist"):
        render_preview(sphere[0], tmp_path / "missing" / "p.png")
    with pytest.raises(InputError, match="cannot write preview to"):
        render_preview(sphere[0], tmp_path)  # a directory
    with pytest.raises(InputError, match="unknown preview view 'underneath'"):
        render_preview(sphere[0], tmp_path / "p.png", views=("front", "underneath"))
    with pytest.raises(InputError, match="at least 64 x 64"):
        render_preview(sphere[0], tmp_path / "p.png", size=(10, 10))


def test_written_cloud_has_ordinary_permissions(tmp_path: Path) -> None:
    import os
    import stat

    cloud, _ = sphere_cloud(100, seed=3)
    write_ply(cloud, tmp_path / "c.ply")
    umask = os.umask(0)
    os.umask(umask)
    mode = stat.S_IMODE((tmp_path / "c.ply").stat().st_mode)
    assert mode == 0o666 & ~umask
