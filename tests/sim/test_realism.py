"""The physical image formation (``webcam`` realism) checked against optics, not against itself.

* speckle: contrast 1 and the Airy-squared correlation of a circular pupil at
  the sensor; contrast after pixel integration as the theory predicts;
* a flat white plate under a speckled laser line: the per-row depth noise of a
  plain centre of mass is the Dorsch-Haeusler limit of the rig;
* the webcam pipeline (MJPG 4:2:2, YUYV), vignetting and depth of field by
  their formulas; the materials do what they are for.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.special import j1

from scanner.errors import InputError
from scanner.processing.triangulate import triangulate_laser
from sim import speckle, webcam
from sim.materials import MATERIALS, Material
from sim.objects import SimObject, load_object
from sim.realism import apply_realism, dorsch_limit_mm, laser_power_scale
from sim.render import Renderer
from sim.rig import default_rig

WAVELENGTH, F_NUMBER = 650.0, 2.0


def _airy2(r: np.ndarray, wavelength_um: float, f_number: float) -> np.ndarray:
    """Intensity correlation ``(2 J1(v) / v)^2`` of speckle through a circular pupil, r in um."""
    v = np.pi * np.asarray(r, np.float64) / (wavelength_um * f_number)
    out = np.ones_like(v)
    nz = v > 1e-9
    out[nz] = (2.0 * j1(v[nz]) / v[nz]) ** 2
    return out


def _fine_speckle(pitch_um: float, size: int = 512, key: int = 11) -> np.ndarray:
    """Speckle of a uniformly lit patch sampled at ``pitch_um`` with no pixel integration."""
    cutoff = speckle.pupil_cutoff(WAVELENGTH, F_NUMBER, pitch_um, 1)
    return speckle.coherent_image(np.ones((size, size), np.float32), oversample=1,
                                  cutoff=cutoff, contrast=1.0, key=key)


def test_speckle_contrast_and_grain_follow_the_pupil() -> None:
    pitch = 0.25  # um: ~10 samples across a grain
    img = _fine_speckle(pitch).astype(np.float64)
    # Fully developed speckle: exponential intensity statistics, contrast 1.
    assert img.mean() == pytest.approx(1.0, rel=0.05)
    assert img.std() / img.mean() == pytest.approx(1.0, abs=0.06)
    # Normalised autocovariance against the Airy-squared law of a circular pupil.
    d = img - img.mean()
    ac = np.fft.ifft2(np.abs(np.fft.fft2(d)) ** 2).real
    ac /= ac[0, 0]
    lags = np.arange(0, 12)
    measured = 0.5 * (ac[0, lags] + ac[lags, 0])
    expected = _airy2(lags * pitch, WAVELENGTH * 1e-3, F_NUMBER)
    assert np.abs(measured - expected).max() < 0.06, (measured.round(3), expected.round(3))
    # The grain (first zero at 1.22 lambda N) in the helper's units.
    assert speckle.grain_px(WAVELENGTH, F_NUMBER, 2.74) == pytest.approx(0.65 * 2 / 2.74)


def test_pixel_integration_lowers_the_contrast_as_predicted() -> None:
    pitch = 2.74  # um: the default 1280x960 webcam's pixels
    os_ = speckle.oversampling(WAVELENGTH, F_NUMBER, pitch)
    cutoff = speckle.pupil_cutoff(WAVELENGTH, F_NUMBER, pitch, os_)
    img = speckle.coherent_image(np.ones((256 * os_, 256 * os_), np.float32), oversample=os_,
                                 cutoff=cutoff, contrast=1.0, key=5).astype(np.float64)
    measured = img.std() / img.mean()
    # Theory: C^2 = integral of the pixel's box autocorrelation times the intensity
    # correlation, over all lags (Goodman, Speckle Phenomena, ch. 4).
    n = 64
    lag = (np.arange(-n, n + 1) / n) * pitch  # -pitch .. pitch, um
    tri = 1.0 - np.abs(lag) / pitch
    lx, ly = np.meshgrid(lag, lag)
    weight = np.outer(tri, tri) / n ** 2
    predicted = math.sqrt(float((weight * _airy2(np.hypot(lx, ly), 0.65, F_NUMBER)).sum()))
    assert 0.2 < predicted < 0.6
    assert measured == pytest.approx(predicted, rel=0.12)
    # A partially coherent source: the contrast scales with it.
    half = speckle.coherent_image(np.ones((256 * os_, 256 * os_), np.float32), oversample=os_,
                                  cutoff=cutoff, contrast=0.5, key=5).astype(np.float64)
    assert half.std() / half.mean() == pytest.approx(0.5 * measured, rel=0.1)


def test_speckle_is_a_function_of_the_view() -> None:
    a = _fine_speckle(0.5, 256, key=1)
    assert np.array_equal(a, _fine_speckle(0.5, 256, key=1))  # resume: the same frame
    b = _fine_speckle(0.5, 256, key=2)  # the table stepped: a new pattern
    assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.05
    # A patch's speckle does not depend on where the patch was cut or how it was tiled
    # (away from its edge, where the light beyond it is missing).
    whole = speckle.coherent_image(np.ones((256, 256), np.float32), oversample=1,
                                   cutoff=0.2, contrast=1.0, key=9)
    part = speckle.coherent_image(np.ones((128, 128), np.float32), oversample=1, cutoff=0.2,
                                  contrast=1.0, key=9, origin=(64, 64))
    a, b = part[32:96, 32:96], whole[96:160, 96:160]
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.999
    assert np.abs(a - b).max() < 0.05 * b.max()


def _plate() -> SimObject:
    """A flat white plate through the axis, facing the camera (both windings)."""
    v = np.array([[-45.0, 0, 5], [45, 0, 5], [45, 0, 95], [-45, 0, 95]])
    t = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], np.int32)
    return SimObject("plate", v, t, texture=lambda p, f: np.full((len(p), 3), 0.7))


def test_flat_plate_depth_noise_is_the_dorsch_haeusler_limit() -> None:
    """Speckle alone (no shot noise, raw frames) on a plate, a plain centre of mass per row.

    Dorsch et al. derive ``C lambda / (2 pi sin u sin theta)`` for a spot; a
    row of a line sees about two grains along the line at this resolution, and
    the centroid is taken over a finite window, so agreement within a factor
    1.5 either way is what the formula promises (measured here: about 1.1).
    """
    rig = apply_realism(default_rig(width=640, height=480, noise=False), "webcam")
    rig = rig.with_optics(encoding="raw", defocus=False, vignetting=False)
    cal = rig.calibration()
    renderer = Renderer(rig, _plate(), seed=1)
    las = rig.lasers[0]
    to_table = cal.table_to_camera.inverse()
    noise, geometry = [], None
    for angle in np.arange(0.0, 12.0, 2.0):
        off = renderer.render(float(angle), (False, False))[..., 2].astype(np.float32)
        on = renderer.render(float(angle), (True, False))[..., 2].astype(np.float32)
        d = np.clip(on - off, 0.0, None)
        rows = np.arange(100, 380)
        peak = d[rows].argmax(axis=1)
        cols = np.clip(peak[:, None] + np.arange(-6, 7)[None, :], 0, d.shape[1] - 1)
        w = d[rows[:, None], cols]
        com = (w * cols).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-9)
        ok = d[rows, peak] > 20
        pts = triangulate_laser(np.stack([com[ok], rows[ok].astype(float)], 1), cal.camera,
                                cal.lasers[0].plane)
        table = to_table.apply(pts)
        on_plate = (table[:, 2] > 15) & (table[:, 2] < 85) & (np.abs(table[:, 1]) < 5)
        pts = pts[on_plate]
        assert len(pts) > 100
        # The points lie on the laser plane; their scatter about the plate's line is depth noise.
        c = pts.mean(axis=0)
        direction = np.linalg.svd(pts - c, full_matrices=False)[2][0]
        perp = (pts - c) - np.outer((pts - c) @ direction, direction)
        noise.append(float(np.sqrt(np.mean(np.sum(perp ** 2, axis=1)))))
        if geometry is None:
            p = to_table.apply(c[None])[0]
            to_cam = rig.camera_center - p
            to_las = las.origin - p
            cos_t = to_cam @ to_las / np.linalg.norm(to_cam) / np.linalg.norm(to_las)
            geometry = (float(np.linalg.norm(c)), math.degrees(math.acos(cos_t)))
    limit = dorsch_limit_mm(wavelength_nm=las.wavelength_nm, f_number=rig.optics.f_number,
                            focal_length_mm=rig.optics.focal_length_mm, distance_mm=geometry[0],
                            triangulation_deg=geometry[1])
    measured = float(np.median(noise))
    assert limit == pytest.approx(0.069, abs=0.005)
    assert limit / 1.5 < measured < 1.5 * limit, (measured, limit)


def test_without_speckle_the_plate_is_far_below_the_limit() -> None:
    rig = default_rig(width=640, height=480, noise=False)
    renderer = Renderer(rig, _plate(), seed=1)
    on = renderer.render(0.0, (True, False))[..., 2].astype(np.float32)
    off = renderer.render(0.0, (False, False))[..., 2].astype(np.float32)
    d = np.clip(on - off, 0, None)[150:330]
    peak = d.argmax(axis=1)
    cols = peak[:, None] + np.arange(-6, 7)[None, :]
    w = np.take_along_axis(d, cols, axis=1)
    com = (w * cols).sum(axis=1) / w.sum(axis=1)
    # A straight stripe on a plate: its centre moves smoothly (no speckle jitter).
    resid = com - np.polyval(np.polyfit(np.arange(len(com)), com, 2), np.arange(len(com)))
    assert resid.std() < 0.02


def test_mjpg_halves_the_colour_resolution_and_yuyv_keeps_grey() -> None:
    frame = np.full((64, 64, 3), 40, np.uint8)
    frame[:, 31, 2] = 250  # one red column: colour, almost no luma
    jpg = webcam.mjpg(frame, 95).astype(int)
    # Chroma at half the horizontal resolution: the red spreads to the pair's neighbour
    # and loses its peak; the row above and below (same column) are alike.
    assert jpg[32, 30, 2] > 70 and jpg[32, 31, 2] < 200
    assert abs(jpg[10, 31, 2] - jpg[50, 31, 2]) < 8
    grey = np.full((8, 16, 3), 128, np.uint8)
    assert np.abs(webcam.yuyv(grey).astype(int) - 128).max() <= 1
    with pytest.raises(ValueError, match="even width"):
        webcam.yuyv(np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(ValueError, match="unknown webcam encoding"):
        webcam.encode(frame, "h264")


def test_vignetting_and_depth_of_field_follow_their_formulas() -> None:
    rig = default_rig(width=640, height=480)
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    rays = rig.camera.pixel_to_ray(np.stack([u.ravel(), v.ravel()], 1))
    vig = webcam.vignetting(rays, (480, 640))
    assert vig.max() == pytest.approx(1.0, abs=1e-3)
    corner = vig[0, 0]
    half_diag = math.hypot(320, 240) / rig.camera.matrix[0, 0]
    assert corner == pytest.approx(math.cos(math.atan(half_diag)) ** 4, rel=0.1)  # distortion
    sigma = webcam.defocus_sigma_px(np.array([300.0, 250.0, 400.0]), focal_length_mm=3.7,
                                    f_number=2.0, focus_mm=300.0, pixel_pitch_um=2.74)
    # Blur circle c = (f/N) f |z - s| / (z (s - f)), sigma = c / 4.
    c250 = (3.7 / 2.0) * 3.7 * 50.0 / (250.0 * 296.3) * 1e3 / 2.74
    c400 = (3.7 / 2.0) * 3.7 * 100.0 / (400.0 * 296.3) * 1e3 / 2.74
    assert sigma[0] == 0.0 and sigma[1] == pytest.approx(c250 / 4.0, rel=1e-3)
    assert sigma[2] == pytest.approx(c400 / 4.0, rel=1e-3)
    img = np.zeros((21, 21), np.float32)
    img[10, 10] = 1.0
    out = webcam.defocus(img, np.full((21, 21), 1.4, np.float32))  # on a level: exact
    assert out.sum() == pytest.approx(1.0, rel=1e-3)
    assert np.allclose(out, cv2.GaussianBlur(img, (0, 0), 1.4), atol=1e-5)
    between = webcam.defocus(img, np.full((21, 21), 1.5, np.float32))
    assert between[10, 10] == pytest.approx(cv2.GaussianBlur(img, (0, 0), 1.5)[10, 10],
                                            rel=0.05)


def test_radiometry_of_the_webcam_preset() -> None:
    # 5 mW, 60 degree fan, 1.2 mm line, 1 ms at f/2 on 2.74 um pixels: about 2.5 full wells
    # per unit albedo, what the ideal simulator always assumed (2.2).
    scale = laser_power_scale(power_mw=5.0, fan_deg=60.0, line_width_mm=1.2, exposure_ms=1.0,
                              f_number=2.0, pixel_pitch_um=2.74, wavelength_nm=650.0,
                              quantum_efficiency=0.5, full_well=6000.0)
    assert scale == pytest.approx(2.46, rel=0.02)
    rig = apply_realism(default_rig(), "webcam")
    assert rig.optics.pixel_pitch_um * rig.camera.matrix[0, 0] == pytest.approx(3700.0)
    assert rig.optics.speckle and rig.optics.encoding == "mjpg"
    assert rig.table_material.glossy
    ideal = default_rig()
    assert apply_realism(ideal, "ideal") is ideal
    with pytest.raises(InputError, match="unknown simulator realism"):
        apply_realism(default_rig(), "film")


def _stripe_profile(material: str, realism: str = "ideal") -> tuple[np.ndarray, float]:
    """The laser-on minus laser-off red channel on the vase at 640x480, and its peak."""
    obj = load_object("vase")
    if material != "matte":
        obj = SimObject(obj.name, obj.vertices, obj.triangles, obj.texture,
                        (MATERIALS[material],))
    rig = apply_realism(default_rig(width=640, height=480, noise=False), realism)
    renderer = Renderer(rig, obj, seed=2)
    on = renderer.render(0.0, (True, False)).astype(np.float32)
    off = renderer.render(0.0, (False, False)).astype(np.float32)
    d = np.clip(on[..., 2] - off[..., 2], 0, None)
    return d, float(d[150:330].max())


def test_materials_change_the_stripe_as_they_should() -> None:
    matte, peak_matte = _stripe_profile("matte")
    _, peak_dark = _stripe_profile("dark")
    assert peak_dark < 0.6 * peak_matte  # gamma 2.2 of an albedo 0.12 times the light
    glow, _ = _stripe_profile("translucent")

    def moments(d: np.ndarray) -> tuple[float, float]:
        rows = d[150:330]
        x = np.arange(d.shape[1])
        s = rows.sum(axis=1)
        keep = s > 0
        c = (rows * x).sum(axis=1) / np.maximum(s, 1e-9)
        w = np.sqrt((rows * (x - c[:, None]) ** 2).sum(axis=1) / np.maximum(s, 1e-9))
        return float(np.median(w[keep])), float(np.median(c[keep]))

    (w_matte, c_matte), (w_glow, c_glow) = moments(matte), moments(glow)
    assert w_glow > 1.4 * w_matte  # light spread under the surface
    assert 0.2 < c_glow - c_matte < 1.5  # and seen deeper: toward where the beam goes
    with pytest.raises(InputError, match="scatter_mm"):
        Material("bad", subsurface=0.5)
    with pytest.raises(InputError, match="albedo_scale"):
        Material("bad", albedo_scale=0.0)


def test_a_glossy_table_mirrors_the_laser_onto_the_object() -> None:
    rig = apply_realism(default_rig(width=640, height=480, noise=False), "webcam")
    renderer = Renderer(rig, load_object("vase"), seed=0)
    geom = renderer.geometry(0.0)
    sel, irr = renderer.mirror_irradiance(geom, 0)
    assert sel.size > 50 and (irr > 0).all()
    assert (geom.material[sel] > 0).all()  # on the object only, never on the mirror itself
    direct_sel, direct = renderer.laser_irradiance(geom, 0)
    # About the table's reflectance (4 %) of the direct light.  A fan that contains the
    # vertical mirrors into itself, so the secondary stripe lies on or beside the direct one.
    assert irr.max() < 0.1 * direct.max()
    assert np.intersect1d(sel, direct_sel).size > 0.5 * sel.size


def test_scan_and_resume_under_webcam_realism(tmp_path) -> None:
    """``--sim-realism`` and ``--sim-material`` reach the simulator; the session keeps them."""
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from cliutil import triscan

    small = ("--resolution", "320x240", "--steps", "8", "--lasers", "left", "--no-progress")
    proc = triscan("scan", "--sim", *small, "--sim-realism", "webcam", "--sim-material",
                   "translucent", "--session", "s", "--keep-frames", "--out", "w.ply",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    info = json.loads((tmp_path / "s" / "session.json").read_text())
    assert info["rig"]["realism"] == "webcam" and info["rig"]["material"] == "translucent"
    assert info["settings"]["line"]["subsurface"] is False
    assert (tmp_path / "w.ply").stat().st_size > 1000
    # The subsurface correction, from the kept frames: other centres, as many points.
    proc = triscan("reconstruct", "s", "--translucent", "--out", "t.ply", "--no-progress",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "t.ply").read_bytes() != (tmp_path / "w.ply").read_bytes()
    bad = triscan("scan", "--sim", *small, "--sim-realism", "film", cwd=tmp_path)
    assert bad.returncode == 2 and "invalid choice: 'film'" in bad.stderr
    proc = triscan("calibrate", "--help", cwd=tmp_path)
    assert "--sim-realism" in proc.stdout
