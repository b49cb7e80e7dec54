"""Damaged point clouds and meshes: PLY (triscan's own reader, both byte orders,
ASCII), STL and OBJ through ``read_ply``, ``read_mesh`` and ``triscan mesh``."""

from __future__ import annotations

import numpy as np
import pytest
from fuzzkit import assert_cli_refused, count, mutated, refused_or_valid, run_cli
from hypothesis import given
from hypothesis import strategies as st

from scanner.io.mesh_files import read_mesh, write_mesh
from scanner.io.ply import MAX_COORDINATE_MM, read_ply, write_ply
from scanner.models.cloud import PointCloud
from scanner.models.mesh import Mesh


def _cloud(n: int, normals: bool) -> PointCloud:
    rng = np.random.default_rng(n)
    nrm = rng.normal(size=(n, 3)) if normals else None
    if nrm is not None:
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return PointCloud(points=rng.uniform(-50, 50, (n, 3)),
                      colors=rng.integers(0, 256, (n, 3), dtype=np.uint8), normals=nrm,
                      viewpoints=np.zeros((n, 3)), laser=rng.integers(0, 2, n).astype(np.int8),
                      step=rng.integers(0, 200, n).astype(np.int32))


def _ascii_ply(cloud: PointCloud) -> bytes:
    head = ["ply", "format ascii 1.0", f"element vertex {len(cloud.points)}",
            "property float x", "property float y", "property float z",
            "property uchar red", "property uchar green", "property uchar blue",
            "element face 0", "property list uchar int vertex_indices", "end_header"]
    rows = [f"{x:.4f} {y:.4f} {z:.4f} {r} {g} {b}" for (x, y, z), (r, g, b)
            in zip(cloud.points, cloud.colors, strict=True)]
    return ("\n".join(head + rows) + "\n").encode()


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """Valid files to damage: triscan's PLY with and without normals, ASCII PLY, and a
    mesh as PLY, STL and OBJ."""
    d = tmp_path_factory.mktemp("fuzz-seeds")
    out: dict[str, bytes] = {}
    for name, cloud in (("plain.ply", _cloud(60, False)), ("normals.ply", _cloud(40, True))):
        write_ply(cloud, d / name)
        out[name] = (d / name).read_bytes()
    out["ascii.ply"] = _ascii_ply(_cloud(30, False))
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float)
    mesh = Mesh(vertices=v, triangles=np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]))
    for suffix in ("ply", "stl", "obj"):
        write_mesh(mesh, d / f"mesh.{suffix}")
        out[f"mesh.{suffix}"] = (d / f"mesh.{suffix}").read_bytes()
    return out


def _valid_cloud(cloud: PointCloud) -> None:
    assert np.isfinite(cloud.points).all()
    assert len(cloud.points) == 0 or np.abs(cloud.points).max() <= MAX_COORDINATE_MM
    assert cloud.colors.shape == cloud.points.shape and cloud.colors.dtype == np.uint8


def _header_damage(data: bytes, draw: st.DrawFn) -> bytes:
    """A plausible header lie: another format, a count larger or smaller, a type changed."""
    end = data.find(b"end_header")
    head, body = data[:end], data[end:]
    lie = draw(st.sampled_from([
        (b"binary_little_endian", b"binary_big_endian"), (b"binary_little_endian", b"ascii"),
        (b"ascii", b"binary_little_endian"), (b"property float", b"property double"),
        (b"property double", b"property float"), (b"property uchar", b"property int"),
        (b"element vertex ", b"element vertex 9"), (b"element vertex ", b"element vertex -"),
        (b"format", b"formt"), (b"property", b"property list uchar int"),
    ]))
    return head.replace(*lie) + body


@given(data=st.data())
def test_damaged_ply_is_read_or_refused_naming_the_file(
        seeds: dict[str, bytes], tmp_path_factory: pytest.TempPathFactory,
        data: st.DataObject) -> None:
    name = data.draw(st.sampled_from(["plain.ply", "normals.ply", "ascii.ply"]))
    raw = seeds[name]
    if data.draw(st.booleans()):
        raw = _header_damage(raw, data.draw)
    if data.draw(st.booleans()) or raw == seeds[name]:
        raw = data.draw(mutated(raw))
    path = tmp_path_factory.mktemp("ply") / "damaged.ply"
    path.write_bytes(raw)
    count("ply")
    refused_or_valid(lambda: read_ply(path), str(path), _valid_cloud)


@given(data=st.data())
def test_damaged_mesh_is_read_or_refused_naming_the_file(
        seeds: dict[str, bytes], tmp_path_factory: pytest.TempPathFactory,
        data: st.DataObject) -> None:
    suffix = data.draw(st.sampled_from(["ply", "stl", "obj"]))
    path = tmp_path_factory.mktemp("mesh") / f"damaged.{suffix}"
    path.write_bytes(data.draw(mutated(seeds[f"mesh.{suffix}"])))
    count("mesh")

    def valid(mesh: Mesh) -> None:
        assert np.isfinite(mesh.vertices).all()
        assert mesh.triangles.min() >= 0 and mesh.triangles.max() < len(mesh.vertices)

    refused_or_valid(lambda: read_mesh(path), str(path), valid)


@given(data=st.data())
def test_triscan_mesh_of_a_damaged_cloud_fails_in_one_line_writing_nothing(
        seeds: dict[str, bytes], tmp_path_factory: pytest.TempPathFactory,
        data: st.DataObject) -> None:
    d = tmp_path_factory.mktemp("cli")
    path = d / "damaged.ply"
    raw = seeds[data.draw(st.sampled_from(["plain.ply", "normals.ply"]))]
    path.write_bytes(_header_damage(raw, data.draw) if data.draw(st.booleans())
                     else data.draw(mutated(raw)))
    if refused_or_valid(lambda: read_ply(path), str(path), _valid_cloud) is None:
        return  # readable: meshing it is not this test's business (and slow)
    count("triscan mesh")
    out = d / "mesh.ply"
    code, err = run_cli("mesh", str(path), "--out", str(out))
    assert_cli_refused(code, err, str(path), (out, out.with_suffix(".png")))
