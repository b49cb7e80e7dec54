"""The self-contained HTML scan report: offline, escaped, embedded arrays that decode back."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from scanner.errors import InputError
from scanner.models.cloud import PointCloud
from scanner.report.html import PNG_SIGNATURE, subsample_indices, write_html_report

# A valid 1x1 PNG, so these tests need no image library.
TINY_PNG = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mP8z8BQDwAEhQGAhKmMIQAAAABJRU5ErkJggg=="
)
EVIL = "<script>alert(1)</script>"


def make_cloud(n: int, seed: int = 0) -> PointCloud:
    """A cloud whose x coordinate is the point's index, so a decoded point says where it came from.

    Indices up to 2**24 are exact in float32.
    """
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-80.0, 80.0, (n, 3))
    pts[:, 0] = np.arange(n)
    return PointCloud(points=pts, colors=rng.integers(0, 256, (n, 3), dtype=np.uint8),
                      normals=None, viewpoints=np.zeros((n, 3)),
                      laser=(np.arange(n) % 3).astype(np.int8),
                      step=(np.arange(n) // 100).astype(np.int32))


def write(tmp_path: Path, name: str = "report.html", **kw) -> str:
    args = dict(title="Scan <1>", settings={"steps": 4}, calibration_quality=None,
                step_counts=[3, 1, 2, 5], preview_png=TINY_PNG)
    args.update(kw)
    return write_html_report(tmp_path / name, **args).read_text("utf-8")


def viewer_data(page: str) -> dict:
    m = re.search(r'<script type="application/json" id="triscan-data">(.*?)</script>', page, re.S)
    assert m, "no viewer data block"
    return json.loads(m.group(1))


def decode(blob: dict) -> np.ndarray:
    dtype = np.dtype(blob["dtype"]).newbyteorder("<")
    return np.frombuffer(base64.b64decode(blob["b64"]), dtype).reshape(blob["shape"])


def inline_script(page: str) -> str:
    scripts = re.findall(r"<script>(.*?)</script>", page, re.S)
    assert len(scripts) == 1
    return scripts[0]


def test_page_is_one_file_that_loads_nothing(tmp_path: Path) -> None:
    verts = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 5.0]])
    page = write(tmp_path, cloud=make_cloud(500), mesh=(verts, np.array([[0, 1, 2]]), None))
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]  # no temporary left over
    assert "http://" not in page.lower() and "https://" not in page.lower()
    assert "<script src" not in page.lower() and "<link" not in page.lower()
    assert "@import" not in page and "url(" not in page
    for attr, target in re.findall(r"""\b(src|href)\s*=\s*["']?([^"'\s>]*)""", page, re.I):
        assert target.startswith(("data:", "#")), f"{attr}={target[:60]} points outside the page"
    assert "default-src 'none'" in page  # the browser is told to fetch nothing


def test_settings_and_text_are_escaped(tmp_path: Path) -> None:
    settings = {"label": EVIL, "camera": {"exposure_us": 8000, "gain": {"red": 1.25}},
                "<b>key</b>": "x", "lasers": [0, 1], "empty": {}}
    page = write(tmp_path, settings=settings, notes=[EVIL], title=EVIL,
                 calibration_quality={"reprojection_rms_px": 0.2134567, "note": EVIL,
                                      "axis_residual_mm": float("nan")})
    assert "alert(1)" in page
    assert EVIL not in page and "<b>key" not in page
    assert page.count("&lt;script&gt;alert(1)&lt;/script&gt;") == 5  # title, h1, note, 2 tables
    assert "<th>camera.exposure_us</th><td class=\"v\">8000</td>" in page
    assert "<th>camera.gain.red</th><td class=\"v\">1.25</td>" in page
    assert "<th>lasers</th><td class=\"v\">[0, 1]</td>" in page
    assert "<th>empty</th><td class=\"v\">(empty)</td>" in page
    assert ">0.213457<" in page and "<th>axis_residual_mm</th><td class=\"v\">n/a" in page
    assert "no calibration figures" in write(tmp_path, "b.html", calibration_quality=None)


def test_preview_is_embedded_from_bytes_or_file(tmp_path: Path) -> None:
    m = re.search(r'src="data:image/png;base64,([^"]+)"', write(tmp_path, preview_png=TINY_PNG))
    assert m and base64.b64decode(m.group(1)) == TINY_PNG
    (tmp_path / "p.png").write_bytes(TINY_PNG)
    assert m.group(1) in write(tmp_path, "b.html", preview_png=tmp_path / "p.png")
    assert "no preview picture" in write(tmp_path, "c.html", preview_png=None)
    with pytest.raises(InputError, match=r"preview picture .*nope\.png: no such file"):
        write(tmp_path, "d.html", preview_png=tmp_path / "nope.png")
    with pytest.raises(ValueError, match="not a PNG"):
        write(tmp_path, "e.html", preview_png=b"GIF89a")
    assert TINY_PNG.startswith(PNG_SIGNATURE)


def test_embedded_cloud_decodes_to_the_subsample(tmp_path: Path) -> None:
    cloud = make_cloud(5000)
    page = write(tmp_path, cloud=cloud, max_points=1200, rng=np.random.default_rng(3))
    data = viewer_data(page)["cloud"]
    assert (data["count"], data["total"]) == (1200, 5000)
    pos, rgb, laser = (decode(data[k]) for k in ("positions", "colors", "laser"))
    assert (pos.shape, rgb.shape, laser.shape) == ((1200, 3), (1200, 3), (1200,))
    assert (pos.dtype, rgb.dtype, laser.dtype) == (np.float32, np.uint8, np.int8)
    # x is the source index: the points are distinct, in capture order, and match their source.
    idx = pos[:, 0].astype(np.int64)
    assert np.array_equal(idx, np.unique(idx))
    np.testing.assert_allclose(pos, cloud.points[idx], rtol=1e-6, atol=1e-5)
    assert np.array_equal(rgb, cloud.colors[idx]) and np.array_equal(laser, cloud.laser[idx])
    assert np.array_equal(idx, subsample_indices(5000, 1200, np.random.default_rng(3)))
    assert data["lasers"] == [0, 1, 2] and data["has_color"] is True
    assert "1,200 of 5,000 points" in page


def test_subsampling_is_deterministic_and_capped(tmp_path: Path) -> None:
    cloud = make_cloud(3000)
    a = write(tmp_path, "a.html", cloud=cloud, max_points=500, rng=np.random.default_rng(7))
    b = write(tmp_path, "b.html", cloud=cloud, max_points=500, rng=np.random.default_rng(7))
    c = write(tmp_path, "c.html", cloud=cloud, max_points=500, rng=np.random.default_rng(8))
    assert a == b and a != c
    assert write(tmp_path, "d.html", cloud=cloud, max_points=500) == \
        write(tmp_path, "e.html", cloud=cloud, max_points=500)  # rng=None is seeded too
    whole = decode(viewer_data(write(tmp_path, "f.html", cloud=cloud))["cloud"]["positions"])
    np.testing.assert_array_equal(whole[:, 0], np.arange(3000))  # small cloud: all, in order
    for n, cap in [(10, 3), (10, 10), (0, 5), (100_000, 99_999)]:
        idx = subsample_indices(n, cap, np.random.default_rng(1))
        assert len(idx) == min(n, cap) and len(np.unique(idx)) == len(idx)
        assert np.all(np.diff(idx) > 0) and (n == 0 or idx.max() < n)
    with pytest.raises(ValueError, match="max_points"):
        write(tmp_path, "g.html", cloud=cloud, max_points=0)


def test_mesh_is_embedded_and_checked(tmp_path: Path) -> None:
    verts = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10.0]])
    tris = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3]])
    cols = np.full((4, 3), 200, np.uint8)
    data = viewer_data(write(tmp_path, mesh=(verts, tris, cols)))["mesh"]
    np.testing.assert_allclose(decode(data["vertices"]), verts)
    assert np.array_equal(decode(data["triangles"]), tris)
    assert np.array_equal(decode(data["colors"]), cols)
    assert decode(data["triangles"]).dtype == np.uint32
    assert viewer_data(write(tmp_path, "b.html", mesh=(verts, tris, None)))["mesh"]["colors"] \
        is None
    with pytest.raises(ValueError, match="outside"):
        write(tmp_path, "c.html", mesh=(verts, np.array([[0, 1, 4]]), None))
    with pytest.raises(ValueError, match="vertex_colors"):
        write(tmp_path, "d.html", mesh=(verts, tris, cols[:2]))
    assert "no point cloud or mesh" in write(tmp_path, "e.html")


def test_step_chart_has_one_bar_per_step_and_marks_empty_ones(tmp_path: Path) -> None:
    counts = [5, 0, 7, 0, 3, 9]
    page = write(tmp_path, step_counts=counts)
    svg = ET.fromstring(re.search(r'<svg class="steps".*?</svg>', page, re.S).group(0))
    bars = [r for r in svg.iter("rect") if "bar" in r.get("class").split()]
    assert [int(r.get("data-count")) for r in bars] == counts
    assert [int(r.get("data-step")) for r in bars] == list(range(len(counts)))
    assert [int(r.get("data-step")) for r in bars if "empty" in r.get("class")] == [1, 3]
    assert len([r for r in svg.iter("rect") if r.get("class") == "band"]) == 2
    heights = [float(r.get("height")) for r in bars]
    assert heights.index(max(heights)) == 5 and heights[1] == heights[3] == 0
    assert "min 0, median 4, max 9 per step" in page
    assert "2 steps with no points: 1, 3" in page
    assert "no steps recorded" in write(tmp_path, "b.html", step_counts=[])
    with pytest.raises(ValueError, match="negative"):
        write(tmp_path, "c.html", step_counts=[1, -1])


def test_300k_point_page_is_well_under_10_mb(tmp_path: Path) -> None:
    big = make_cloud(400_000)
    write(tmp_path, cloud=big, rng=np.random.default_rng(0))  # default max_points=300_000
    size = (tmp_path / "report.html").stat().st_size
    assert size < 7.5e6, f"{size / 1e6:.2f} MB"
    assert viewer_data((tmp_path / "report.html").read_text())["cloud"]["count"] == 300_000


def test_unwritable_destination_is_an_input_error(tmp_path: Path) -> None:
    missing = tmp_path / "no" / "such" / "report.html"
    with pytest.raises(InputError) as exc:
        write_html_report(missing, title="t", settings={}, calibration_quality=None,
                          step_counts=[], preview_png=None)
    msg = str(exc.value)
    assert str(missing) in msg and "does not exist" in msg and "\n" not in msg
    (tmp_path / "dir.html").mkdir()
    with pytest.raises(InputError, match=r"dir\.html"):
        write(tmp_path, "dir.html")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.html"]  # nothing left behind


NODE = shutil.which("node")


@pytest.mark.skipif(NODE is None, reason="node is not installed, so viewer.js is not parsed")
def test_viewer_script_parses(tmp_path: Path) -> None:
    js = tmp_path / "viewer.js"
    js.write_text(inline_script(write(tmp_path, cloud=make_cloud(50))))
    run = subprocess.run([NODE, "--check", str(js)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, run.stderr


# Minimal DOM: enough for the viewer to read its data and find no WebGL.
NO_WEBGL_HARNESS = """
const fs = require('fs');
const els = {};
for (const id of ['viewer-msg', 'viewer', 'viewer-canvas']) els[id] = {
  id: id, hidden: id === 'viewer-msg', textContent: '', getContext: () => null,
  addEventListener: () => {} };
els['triscan-data'] = { textContent: fs.readFileSync(process.argv[2], 'utf8') };
global.document = { getElementById: (id) => els[id] || null };
global.window = { devicePixelRatio: 1, addEventListener: () => {} };
eval(fs.readFileSync(process.argv[3], 'utf8'));
console.log(JSON.stringify({ msg: els['viewer-msg'].textContent,
  msgHidden: els['viewer-msg'].hidden, viewerHidden: els['viewer'].hidden }));
"""


@pytest.mark.skipif(NODE is None, reason="node is not installed, so viewer.js is not run")
def test_viewer_says_so_without_webgl(tmp_path: Path) -> None:
    page = write(tmp_path, cloud=make_cloud(50))
    (tmp_path / "data.json").write_text(json.dumps(viewer_data(page)))
    (tmp_path / "viewer.js").write_text(inline_script(page))
    (tmp_path / "harness.js").write_text(NO_WEBGL_HARNESS)
    run = subprocess.run([NODE, str(tmp_path / "harness.js"), str(tmp_path / "data.json"),
                          str(tmp_path / "viewer.js")], capture_output=True, text=True,
                         timeout=30)
    assert run.returncode == 0, run.stderr
    state = json.loads(run.stdout)
    assert "WebGL is not available" in state["msg"]
    assert state["msgHidden"] is False and state["viewerHidden"] is True
