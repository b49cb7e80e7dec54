"""The simulated projector: where its light lands, how bright, and when (against exact geometry)."""

from __future__ import annotations

import time
from dataclasses import replace

import cv2
import numpy as np
import open3d as o3d
import pytest

from scanner.devices.projector import ProjectorError
from scanner.processing.geometry import rotation_z
from sim.backend import create_rig
from sim.objects import load_object
from sim.projector import ProjectorSpec, SimProjector
from sim.render import Renderer
from sim.rig import Rig, default_rig

W, H = 640, 480  # camera, small for speed
PW, PH = 1024, 768  # projector


def _rig(*, blur: float | None = None, defocus: float | None = None) -> Rig:
    rig = default_rig(width=W, height=H, noise=False, projector=True)
    if blur is not None:
        rig = rig.with_optics(blur_sigma_px=blur)
    if defocus is not None:
        rig = replace(rig, projector=replace(rig.projector, defocus_px=defocus))
    return rig


def _true_uv(spec: ProjectorSpec, points: np.ndarray) -> np.ndarray:
    """Projector pixels (N, 2) of world points (N, 3), from the spec alone (NaN behind it)."""
    return spec.model.project(spec.pose.inverse().apply(points.astype(np.float64)))


def _linear(img: np.ndarray, gamma: float = 2.2) -> np.ndarray:
    return (img.astype(np.float64) / 255.0) ** gamma


def _uniform(value: int) -> np.ndarray:
    return np.full((PH, PW), value, np.uint8)


def _table_top(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(H*W,) mask of pixels that see the top face of the table."""
    return (np.abs(points[:, 2]) < 1e-3) & (normals[:, 2] > 0.99) \
        & (np.hypot(points[:, 0], points[:, 1]) < 98.0)


@pytest.fixture(scope="module")
def vase() -> Renderer:
    """Noise-free 640x480 renderer of the vase with the default projector."""
    return Renderer(_rig(), load_object("vase"), seed=0)


def test_default_projector_lights_the_scene(vase: Renderer) -> None:
    spec = vase.projector
    assert spec is not None and spec.size == (PW, PH)
    # Beside the camera, at its height, the pattern's middle on the table's axis.
    offset = spec.center - vase.rig.camera_center
    assert 120.0 <= np.linalg.norm(offset) <= 150.0 and abs(offset[2]) < 1.0
    uv = _true_uv(spec, np.array([[0.0, 0.0, 40.0]]))[0]
    assert np.hypot(uv[0] - (PW - 1) / 2, uv[1] - (PH - 1) / 2) < 3.0
    geom = vase.geometry(0.0)
    lit = np.isfinite(vase.projector_coordinates(0.0)[..., 0]).ravel()
    on_vase = (geom.points[:, 2] > 0.5) & (geom.points[:, 2] < 200.0)
    assert on_vase.sum() > 20000 and lit[on_vase].mean() > 0.8  # all but its shaded flank
    assert lit[_table_top(geom.points, geom.normals)].mean() > 0.85  # all but the shadow


def test_truth_matches_the_exact_projection(vase: Renderer) -> None:
    geom = vase.geometry(0.0)
    coords = vase.projector_coordinates(0.0).reshape(-1, 2)
    lit = np.isfinite(coords[:, 0])
    assert np.allclose(coords[lit], _true_uv(vase.projector, geom.points[lit]), atol=1e-6)
    assert np.all((coords[lit] >= -0.5) & (coords[lit] <= np.array([PW, PH]) - 0.5))


def test_band_lights_only_its_columns(vase: Renderer) -> None:
    geom = vase.geometry(0.0)
    pattern = _uniform(0)
    pattern[:, 400:520] = 255
    dark = vase.render(0.0, (), pattern=_uniform(0)).astype(int).max(axis=2)
    band = vase.render(0.0, (), pattern=pattern).astype(int).max(axis=2)
    u = _true_uv(vase.projector, geom.points)[:, 0].reshape(H, W)
    lit = np.isfinite(vase.projector_coordinates(0.0)[..., 0])
    inside = lit & (u > 403) & (u < 516)
    # Well outside the band (in the pattern, and in the image beyond the camera's blur).
    near = cv2.dilate(((u > 396) & (u < 524)).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    outside = ~near
    assert inside.sum() > 2000 and outside.sum() > 50000
    assert np.all(band[inside] > dark[inside] + 5)
    assert np.array_equal(band[outside], dark[outside])


def _shadow_mask(renderer: Renderer, angle: float) -> np.ndarray:
    """(H, W) table-top pixels the vase hides from the projector, by a cast of our own."""
    geom = renderer.geometry(angle)
    spec = renderer.projector
    mesh = load_object("vase").legacy_mesh()
    mesh.rotate(rotation_z(angle), center=(0.0, 0.0, 0.0))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    top = _table_top(geom.points, geom.normals)
    uv = _true_uv(spec, geom.points)
    in_image = (uv[:, 0] > 5) & (uv[:, 0] < PW - 5) & (uv[:, 1] > 5) & (uv[:, 1] < PH - 5)
    idx = np.flatnonzero(top & in_image)
    p = geom.points[idx].astype(np.float64)
    d = spec.center - p
    r = np.linalg.norm(d, axis=1)
    rays = np.concatenate([p, d / r[:, None]], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    mask = np.zeros(H * W, bool)
    mask[idx[t < r - 1.0]] = True
    return mask.reshape(H, W)


def test_shadow_behind_the_object_stays_dark(vase: Renderer) -> None:
    shadow = _shadow_mask(vase, 0.0)
    # Away from its edge (camera blur).
    core = cv2.erode(shadow.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    assert core.sum() > 500
    off = vase.render(0.0, ())
    white = vase.render(0.0, (), pattern=_uniform(255))
    assert np.array_equal(white[core], off[core])
    # The table around it is lit.
    ring = (cv2.dilate(shadow.astype(np.uint8), np.ones((25, 25), np.uint8)) > 0) & ~cv2.dilate(
        shadow.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    geom = vase.geometry(0.0)
    ring &= _table_top(geom.points, geom.normals).reshape(H, W)
    ring &= np.isfinite(vase.projector_coordinates(0.0)[..., 0])
    assert ring.sum() > 300
    assert np.median(white[ring].astype(int) - off[ring]) > 10


def test_table_top_brightness_follows_the_model() -> None:
    """Absolute irradiance, gamma and black level on the flat table (no noise, no blur)."""
    renderer = Renderer(_rig(blur=0.0), load_object("vase"), seed=0)
    spec = renderer.projector
    geom = renderer.geometry(0.0)
    lit = np.isfinite(renderer.projector_coordinates(0.0)[..., 0]).ravel()
    sel = np.flatnonzero(_table_top(geom.points, geom.normals) & lit)
    assert sel.size > 10000
    p = geom.points[sel].astype(np.float64)
    to_proj = spec.center - p
    r = np.linalg.norm(to_proj, axis=1)
    irr = spec.brightness * (300.0 / r) ** 2 * to_proj[:, 2] / r  # table normal is +z
    albedo = geom.albedo[sel].astype(np.float64)[:, ::-1]  # BGR
    base = geom.base[sel].astype(np.float64)[:, ::-1]
    off = renderer.render(0.0, ()).reshape(-1, 3)[sel]
    assert np.abs(off.astype(int) - np.round(255 * base ** (1 / 2.2))).max() <= 1
    for value in (0, 64, 128, 200, 255):
        emitted = spec.black_level + (1 - spec.black_level) * (value / 255.0) ** spec.gamma
        expect = np.round(255 * np.clip(base + albedo * irr[:, None] * emitted, 0, 1) ** (1 / 2.2))
        img = renderer.render(0.0, (), pattern=_uniform(value)).reshape(-1, 3)[sel]
        assert np.abs(img.astype(int) - expect).max() <= 1, value


def test_gamma_and_black_level_as_ratios(vase: Renderer) -> None:
    """With camera blur on: the light a value adds is its fraction of white's (a flat region)."""
    spec = vase.projector
    geom = vase.geometry(0.0)
    lit = np.isfinite(vase.projector_coordinates(0.0)[..., 0]).ravel()
    top = cv2.erode((_table_top(geom.points, geom.normals) & lit).reshape(H, W).astype(np.uint8),
                    np.ones((5, 5), np.uint8)) > 0
    none = _linear(vase.render(0.0, ())[top])
    white = _linear(vase.render(0.0, (), pattern=_uniform(255))[top])
    assert white.max() < 0.97  # not saturated
    full = (white - none).mean()
    assert full > 0.05
    for value in (0, 32, 128, 220):
        gain = (_linear(vase.render(0.0, (), pattern=_uniform(value))[top]) - none).mean() / full
        expect = spec.black_level + (1 - spec.black_level) * (value / 255.0) ** spec.gamma
        assert gain == pytest.approx(expect, abs=0.004), value


def _gray_patterns(bits: range) -> list[tuple[int, np.ndarray, np.ndarray]]:
    code = np.arange(PW) ^ (np.arange(PW) >> 1)
    out = []
    for b in bits:
        row = (((code >> b) & 1) * 255).astype(np.uint8)
        img = np.repeat(row[None, :], PH, axis=0)
        out.append((b, img, 255 - img))
    return out


def _decode(renderer: Renderer, bits: range, pixels: np.ndarray) -> np.ndarray:
    """Gray code per pixel (N,) from pattern / inverse pairs, bits ``bits`` only."""
    code = np.zeros(pixels.size, np.int64)
    for b, img, inv in _gray_patterns(bits):
        pos = renderer.render(0.0, (), pattern=img).reshape(-1, 3)[pixels].astype(int).sum(1)
        neg = renderer.render(0.0, (), pattern=inv).reshape(-1, 3)[pixels].astype(int).sum(1)
        code |= (pos > neg).astype(np.int64) << b
    return code


def _edge_distance(u: np.ndarray, bits: range) -> np.ndarray:
    """Distance, pattern pixels, from ``u`` (N,) to the nearest transition of any bit."""
    code = np.arange(PW) ^ (np.arange(PW) >> 1)
    best = np.full(u.shape, np.inf)
    for b in bits:
        bit = (code >> b) & 1
        edges = np.flatnonzero(np.diff(bit)) + 0.5  # between pixel c and c + 1
        j = np.clip(np.searchsorted(edges, u), 1, len(edges) - 1)
        best = np.minimum(best, np.minimum(np.abs(u - edges[j - 1]), np.abs(u - edges[j])))
    return best


def test_gray_code_decodes_the_exact_column() -> None:
    """No noise, no blur, no defocus: every bit edge lies where the exact projection says."""
    renderer = Renderer(_rig(blur=0.0, defocus=0.0), load_object("vase"), seed=0)
    geom = renderer.geometry(0.0)
    coords = renderer.projector_coordinates(0.0).reshape(-1, 2)
    white = renderer.render(0.0, (), pattern=_uniform(255)).astype(int).sum(axis=2)
    black = renderer.render(0.0, (), pattern=_uniform(0)).astype(int).sum(axis=2)
    # Where white adds enough 8-bit levels to tell a pattern from its inverse near an edge
    # (grazing surfaces get too little light to decode to a hundredth of a pixel).
    pixels = np.flatnonzero(np.isfinite(coords[:, 0]) & ((white - black).ravel() > 60))
    u = _true_uv(renderer.projector, geom.points[pixels])[:, 0]
    bits = range(10)
    gray = _decode(renderer, bits, pixels)
    column = gray.copy()
    shift = gray >> 1
    while shift.any():  # Gray -> binary
        column ^= shift
        shift >>= 1
    wrong = column != np.floor(u + 0.5)
    assert pixels.size > 40000
    # cv2.remap's bilinear weights are quantised to 1/32 pixel, the frame to 8 bits.
    assert np.all(_edge_distance(u[wrong], bits) < 0.04)
    assert 0 < wrong.mean() < 0.01


def test_stripe_edges_on_the_table_with_blur() -> None:
    """Camera blur on: stripes' edges on the table are still within a fraction of a pixel."""
    renderer = Renderer(_rig(defocus=0.0), load_object("vase"), seed=0)
    geom = renderer.geometry(0.0)
    lit = np.isfinite(renderer.projector_coordinates(0.0)[..., 0]).ravel()
    top = cv2.erode((_table_top(geom.points, geom.normals) & lit).reshape(H, W).astype(np.uint8),
                    np.ones((5, 5), np.uint8)).ravel() > 0
    pixels = np.flatnonzero(top)
    u = _true_uv(renderer.projector, geom.points[pixels])[:, 0]
    bits = range(2, 10)  # stripes 4 pattern pixels wide and up (finer ones blur away)
    gray = _decode(renderer, bits, pixels)
    column = np.floor(u + 0.5).astype(np.int64)
    wrong = (gray ^ column ^ (column >> 1)) >> bits.start != 0
    assert pixels.size > 10000
    assert wrong.any()  # edges are crossed (else the check is empty)
    assert np.all(_edge_distance(u[wrong], bits) < 0.3)


def test_one_cast_of_shadow_rays_per_angle(vase: Renderer) -> None:
    vase.render(12.0, ())
    vase.render(12.0, (), pattern=_uniform(255))
    cast = vase.shadow_rays_cast
    for _, img, inv in _gray_patterns(range(6)):
        vase.render(12.0, (True, False), pattern=img)
        vase.render(12.0, (), pattern=inv)
    assert vase.shadow_rays_cast == cast
    vase.render(13.0, (), pattern=_uniform(255))
    assert vase.shadow_rays_cast > cast


def test_colour_pattern_and_bad_patterns(vase: Renderer) -> None:
    grey = vase.render(0.0, (), pattern=_uniform(255))
    bgr = vase.render(0.0, (), pattern=np.full((PH, PW, 3), 255, np.uint8))
    assert np.array_equal(grey, bgr)
    red = np.zeros((PH, PW, 3), np.uint8)
    red[..., 2] = 255
    img = vase.render(0.0, (), pattern=red).astype(int)
    off = vase.render(0.0, ()).astype(int)
    assert (img[..., 2] - off[..., 2]).mean() > 5 * (img[..., 0] - off[..., 0]).mean()
    with pytest.raises(ValueError):
        vase.render(0.0, (), pattern=np.zeros((PH, PW - 1), np.uint8))
    with pytest.raises(ValueError):
        vase.render(0.0, (), pattern=np.zeros((PH, PW), np.float32))
    plain = Renderer(default_rig(width=W, height=H), load_object("cube"))
    with pytest.raises(ValueError):
        plain.render(0.0, (), pattern=_uniform(255))


def test_without_pattern_is_bit_identical() -> None:
    """A rig with a projector renders as before when no pattern is given."""
    obj = load_object("vase")
    before = Renderer(default_rig(width=W, height=H), obj, seed=11)
    after = Renderer(default_rig(width=W, height=H, projector=True), obj, seed=11)
    for angle, lasers in ((0.0, (False, False)), (0.0, (True, False)), (40.0, (True, True))):
        assert np.array_equal(before.render(angle, lasers), after.render(angle, lasers))
    # A pattern frame in between leaves the angle's cached frames untouched.
    a = before.render(40.0, (False, True))
    lit = after.render(40.0, (False, True), pattern=_uniform(255))
    assert not np.array_equal(a, lit)
    assert np.array_equal(before.render(40.0, (True, False)),
                          after.render(40.0, (True, False), pattern=None))


def test_sim_projector_history() -> None:
    spec = _rig().projector
    proj = SimProjector(spec, latency_s=0.05)
    assert proj.size == (PW, PH)
    assert proj.pattern_at() is None
    pattern = _uniform(7)
    t_on = proj.show(pattern)
    pattern[:] = 9  # the shown copy is kept, not the caller's buffer
    assert proj.pattern_at(t_on - 0.06) is None
    assert proj.pattern_at(t_on)[0, 0] == 7
    time.sleep(0.1)
    t2 = proj.show(_uniform(8))
    assert proj.pattern_at(t2 - 0.051)[0, 0] == 7
    assert proj.pattern_at(t2)[0, 0] == 8
    with pytest.raises(ProjectorError):
        proj.show(np.zeros((PH, PW + 1), np.uint8))
    proj.close()
    with pytest.raises(ProjectorError):
        proj.show(pattern)


def test_camera_sees_the_pattern_on_screen_at_exposure() -> None:
    rig = create_rig(object="vase", width=W, height=H, noise=False, projector=True,
                     projector_latency_s=0.2)
    try:
        assert rig.projector is not None and rig.projector.latency_s == 0.2
        assert "projector" in rig.describe()
        black = rig.renderer.render(0.0, (False, False), pattern=_uniform(0))
        white = rig.renderer.render(0.0, (False, False), pattern=_uniform(255))
        assert not np.array_equal(black, white)
        time.sleep(rig.projector.show(_uniform(0)) - time.monotonic())
        t_on = rig.projector.show(_uniform(255))
        stale = rig.camera.capture()  # exposed before the white pattern is on screen
        assert stale.timestamp < t_on and np.array_equal(stale.image, black)
        fresh = rig.camera.capture(not_before=t_on)
        assert fresh.timestamp >= t_on and np.array_equal(fresh.image, white)
        model, cam_to_proj = rig.rig.projector_truth()
        assert model is rig.rig.projector.model
        # The camera centre lies a baseline away from the projector centre.
        assert np.linalg.norm(cam_to_proj.translation) == pytest.approx(130.0)
        p_table = np.array([[10.0, -20.0, 30.0]])
        p_cam = rig.rig.table_to_camera.apply(p_table)
        assert np.allclose(cam_to_proj.apply(p_cam), rig.rig.projector.pose.inverse().apply(
            p_table))
    finally:
        rig.close()
    with pytest.raises(ProjectorError):
        rig.projector.show(_uniform(0))
