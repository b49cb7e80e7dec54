"""Projector gamma: its phase distortion, the estimates, the compensation and the ripple left.

Synthetic captures have known truth (a smooth warp from camera to projector) and a known
gamma; the real kamino410 capture has fringes written through a wrong gamma.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from scanner.errors import InputError
from scanner.processing.structured.gamma import (
    compensate_phase,
    estimate_gamma_flats,
    estimate_gamma_phase,
    measure_ripple,
    peak_phase_error,
    phase_response,
    refine_gamma,
)
from scanner.processing.structured.generic import (
    decode_sequence,
    decode_sequence_gamma,
    estimate_sequence_gamma,
)
from scanner.processing.structured.sequence import (
    FlatBlock,
    GrayBlock,
    PatternSequence,
    PhaseBlock,
    load_sequence,
)

REALDATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "realdata"
ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
THIRD = np.deg2rad([120.0, 0.0, -120.0])


def _sequence(gamma: float, step: int = 120) -> PatternSequence:
    """kamino410's order on a 640x400 projector, the fringes written through ``gamma``."""
    third = (120.0, 0.0, -120.0)
    return PatternSequence("k", (640, 400), (
        PhaseBlock("x", 3, step / 3, third, gamma=gamma),
        PhaseBlock("x", 3, step / 2, third, gamma=gamma),
        PhaseBlock("y", 3, step / 3, third, gamma=gamma),
        PhaseBlock("y", 3, step / 2, third, gamma=gamma),
        GrayBlock("x", cell_px=step // 2), GrayBlock("y", cell_px=step // 2),
        FlatBlock("white"), FlatBlock("black")))


def _capture(seq: PatternSequence, shape: tuple[int, int] = (300, 440), seed: int = 0
             ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """A camera looking at a curved surface: ambient, gain, noise, 8 bits; and the truth."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    u = 40.0 + 1.2 * x + 2e-4 * (x - w / 2) ** 2 + 0.05 * y
    v = 30.0 + 1.1 * y + 2e-4 * (y - h / 2) ** 2 + 0.03 * x
    rng = np.random.default_rng(seed)
    out = []
    for p in seq.patterns():
        img = cv2.remap(p.astype(np.float32), u.astype(np.float32), v.astype(np.float32),
                        cv2.INTER_LINEAR)
        img = 15.0 + 0.8 * img + rng.normal(0.0, 1.0, img.shape)
        out.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    return out, u, v


def test_compensation_inverts_the_distortion_of_a_gamma() -> None:
    for g in (0.5, 2.2, 3.0):
        phi, psi = phase_response(g, THIRD)
        back = compensate_phase(psi, g, THIRD)
        err = np.angle(np.exp(1j * (back - phi)))
        assert np.abs(err).max() < 1e-4  # two tables of 4096: 2e-5 rad at most
        # The error is periodic with a third of a turn (3 steps): a ripple at 3x.
        phi, psi = phase_response(g, THIRD, 3072)
        d = np.angle(np.exp(1j * (psi - phi)))
        assert np.abs(np.roll(d, d.size // 3) - d).max() < 1e-9
    assert peak_phase_error(1.0, THIRD) < 1e-12 < peak_phase_error(1.1, THIRD)
    np.testing.assert_allclose(compensate_phase(np.array([-1.0, 7.0]), 1.0, THIRD),
                               np.mod([-1.0, 7.0], 2 * np.pi))
    assert np.isnan(compensate_phase(np.array([np.nan]), 2.0, THIRD)).all()
    with pytest.raises(ValueError, match="3 finite"):
        compensate_phase(np.zeros(3), 2.0, THIRD[:2])
    with pytest.raises(ValueError, match="gamma"):
        compensate_phase(np.zeros(3), 0.0, THIRD)


def test_estimators_find_a_known_gamma_and_say_why_not() -> None:
    rng = np.random.default_rng(1)
    phi = rng.uniform(0, 2 * np.pi, 20000)
    for g in (2.2, 0.6):
        frames = ((1 + np.cos(phi[None, :] - THIRD[:, None])) / 2) ** g
        noisy = frames + rng.normal(0, 0.005, frames.shape)
        flats = estimate_gamma_flats([noisy], [THIRD])
        assert flats.ok and abs(flats.gamma / g - 1) < 0.02, flats
        psi = np.arctan2(np.sin(THIRD) @ noisy, np.cos(THIRD) @ noisy)
        spread = estimate_gamma_phase([psi], [THIRD])
        assert spread.ok and abs(spread.gamma / g - 1) < 0.03, spread
        # Residuals of a map decoded with gamma 1: the whole phase error, in pixels.
        err = (np.angle(np.exp(1j * (psi - phi)))) * 40.0 / (2 * np.pi)
        ref = refine_gamma([err], [psi], [THIRD], [40.0], 1.0)
        assert ref.ok and abs(ref.gamma / g - 1) < 0.03, ref
    few = estimate_gamma_phase([phi[:100]], [THIRD])
    assert not few.ok and "only 100" in few.reason and "not estimated" in few.describe()
    with pytest.raises(ValueError, match="one offsets"):
        estimate_gamma_flats([], [])


def test_ripple_measure_sees_a_known_ripple_and_not_the_surface() -> None:
    y, x = np.mgrid[0:240, 0:320].astype(np.float64)
    smooth = 10 + 1.3 * x + 3e-3 * (x - 160) ** 2 + 0.2 * y
    period = 30.0
    ripple = smooth + 0.4 * np.sin(3 * 2 * np.pi * smooth / period)
    mask = np.ones(x.shape, bool)
    mask[100:140, 100:180] = False  # a hole: its border is not measured
    flat = measure_ripple(smooth, mask, period, 3)
    wavy = measure_ripple(ripple, mask, period, 3)
    assert flat.harmonic_px < 0.01 and flat.rms_px < 0.01
    assert abs(wavy.harmonic_px - 0.4) < 0.06
    assert wavy.harmonic_rad == pytest.approx(wavy.harmonic_px * 2 * np.pi / period)
    none = measure_ripple(smooth, np.zeros(x.shape, bool), period, 3)
    assert np.isnan(none.rms_px) and none.reason and "not measured" in none.describe()
    with pytest.raises(ValueError, match="same"):
        measure_ripple(smooth, mask[:10], period, 3)


@pytest.mark.parametrize("gamma", [2.2, 0.6])
def test_a_known_gamma_is_estimated_and_its_ripple_removed(gamma: float) -> None:
    seq = _sequence(gamma)
    images, u, v = _capture(seq)
    before, off = decode_sequence_gamma(images, seq, gamma=None)
    after, est = decode_sequence_gamma(images, seq)
    assert not off.ok and off.reason == "off"
    assert est.ok and est.method == "ripple" and abs(est.gamma / gamma - 1) < 0.03, est
    assert after.mask.mean() >= before.mask.mean() - 0.002
    m = after.mask & before.mask
    for res in (before, after):
        assert np.isfinite(res.proj_x[m]).all() and np.isfinite(res.proj_y[m]).all()
    err_before = np.sqrt(np.mean((before.proj_x[m] - u[m]) ** 2))
    err_after = np.sqrt(np.mean((after.proj_x[m] - u[m]) ** 2))
    assert err_after < 0.12 and err_after < err_before / 4  # measured 0.08 vs 0.6-1.3
    rip_after = measure_ripple(after.proj_x, m, 40.0, 3)
    rip_before = measure_ripple(before.proj_x, m, 40.0, 3, window=rip_after.window)
    assert rip_after.harmonic_px < 0.05 < 0.5 < rip_before.harmonic_px
    err_y = np.sqrt(np.mean((after.proj_y[m] - v[m]) ** 2))
    assert err_y < 0.12


def test_blurred_fringes_get_their_own_gamma_by_contrast() -> None:
    # The right half sees the fringes blurred (light scattered in a material): lower
    # contrast and less distortion, so one gamma cannot fit both halves.
    seq = _sequence(2.2)
    h, w = 300, 440
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    u = 40.0 + 1.2 * x + 2e-4 * (x - w / 2) ** 2 + 0.05 * y
    v = 30.0 + 1.1 * y + 2e-4 * (y - h / 2) ** 2 + 0.03 * x
    rng = np.random.default_rng(0)
    images = []
    for p, role in zip(seq.patterns(), seq.roles(), strict=True):
        p = p.astype(np.float32)
        seen = cv2.remap(p, u, v, cv2.INTER_LINEAR)
        if role.kind == "phase":
            soft = cv2.remap(cv2.GaussianBlur(p, (0, 0), 5.0), u, v, cv2.INTER_LINEAR)
            seen = np.where(x > w / 2, soft, seen)
        img = 15.0 + 0.8 * seen + rng.normal(0.0, 1.0, seen.shape)
        images.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    one, single = decode_sequence_gamma(images, seq, by_contrast=False)
    two, est = decode_sequence_gamma(images, seq)
    assert not single.by_contrast and len(est.by_contrast) >= 2
    gammas = [g for _, g in est.by_contrast]
    assert gammas[0] < 1.6 and gammas[-1] > 2.0  # measured 1.35 (blurred), 2.24 (sharp)
    assert "by fringe contrast" in est.describe()
    for half in (x < w / 2 - 20, x > w / 2 + 20):
        m1, m2 = one.mask & half, two.mask & half
        e1 = np.sqrt(np.mean((one.proj_x[m1] - u[m1]) ** 2))
        e2 = np.sqrt(np.mean((two.proj_x[m2] - u[m2]) ** 2))
        assert e2 < 0.15 and e2 < 0.5 * e1  # measured 0.09 against 0.44 on both halves


@pytest.mark.parametrize("steps", [3, 4])
def test_without_flat_frames_the_gamma_comes_from_the_phase(steps: int) -> None:
    # SLStudio-like: 16 periods then one, on both axes; no white or black frame.
    seq = PatternSequence("s", (640, 400), tuple(
        PhaseBlock(axis, steps, period, gamma=2.2)
        for axis, size in (("x", 640), ("y", 400)) for period in (40.0, float(size))))
    images, u, _ = _capture(seq)
    before, _ = decode_sequence_gamma(images, seq, gamma=None)
    after, est = decode_sequence_gamma(images, seq)
    assert est.ok and abs(est.gamma / 2.2 - 1) < 0.05, est  # measured 2.19 (3), 2.28 (4)
    m = after.mask
    assert m.mean() > 0.99  # 3 steps: the distorted single period unwraps 32 % only
    assert np.sqrt(np.mean((after.proj_x[m] - u[m]) ** 2)) < 0.1  # measured 0.08, 0.05
    if steps == 4:  # the plain decode unwraps too: its 4x ripple is small, and goes
        ra = measure_ripple(after.proj_x, m & before.mask, 40.0, 4)
        rb = measure_ripple(before.proj_x, m & before.mask, 40.0, 4, window=ra.window)
        assert ra.harmonic_px < 0.04 < 0.07 < rb.harmonic_px  # measured 0.016, 0.097
    else:
        assert before.mask.mean() < 0.5


def test_a_sinusoidal_capture_decodes_as_without_compensation() -> None:
    seq = _sequence(1.0)
    images, _, _ = _capture(seq, seed=2)
    auto, est = decode_sequence_gamma(images, seq)
    assert not est.ok and "too close to 1" in est.reason
    plain = decode_sequence(images, seq, gamma="none")
    np.testing.assert_array_equal(auto.proj_x, plain.proj_x)
    np.testing.assert_array_equal(auto.mask, plain.mask)
    given = decode_sequence_gamma(images, seq, gamma=1.0)[1]
    assert not given.ok and given.method == "given"
    assert estimate_sequence_gamma(images, seq, method="flats").gamma == pytest.approx(1, 0.02)
    with pytest.raises(InputError, match="gamma"):
        decode_sequence(images, seq, gamma="zebra")
    with pytest.raises(InputError, match=r"0\.1-10"):
        decode_sequence(images, seq, gamma=50.0)
    gray = load_sequence("opencv-graycode", (64, 32))
    frames = [p for p in gray.patterns()]
    assert "no phase block" in estimate_sequence_gamma(frames, gray).reason


def test_decode_command_takes_a_gamma(tmp_path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from cliutil import assert_one_line_error, triscan

    seq = _sequence(2.2)
    images, _, _ = _capture(seq, shape=(200, 280))
    folder = tmp_path / "cap"
    folder.mkdir()
    for k, img in enumerate(images):
        cv2.imwrite(str(folder / f"pat{k:02d}.png"), img)
    (tmp_path / "seq.json").write_text(json.dumps(seq.to_dict()))
    proc = triscan("decode", "cap", "--sequence", "seq.json", "--out", "m.npz", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "compensated" in proc.stderr + proc.stdout and (tmp_path / "m.npz").is_file()
    assert_one_line_error(triscan("decode", "cap", "--sequence", "seq.json", "--gamma", "x",
                                  cwd=tmp_path), "--gamma must be")


def test_real_kamino410_capture_gamma_estimated_and_ripple_removed() -> None:
    where = REALDATA / "phaseshift" / "object1"
    if not where.is_dir():
        if ON_CI:
            pytest.fail(f"real data missing: {where}")
        pytest.skip(f"real data missing: {where}")
    # Every other pixel: a quarter of the work, the ripple (about 30 camera pixels) intact.
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)[::2, ::2]
              for p in sorted(where.glob("pat*.png"))]
    seq = load_sequence("kamino410")
    before, _ = decode_sequence_gamma(images, seq, gamma=None)
    after, est = decode_sequence_gamma(images, seq)
    # Measured at full resolution: 2.41, by contrast 1.91-2.58 (the phase spread alone
    # says 2.21, the flat frames 2.79: the model is not exact on a real rig, the ripple
    # decides).
    assert est.ok and 2.2 < est.gamma < 2.65, est
    # The sponges scatter light inside: low contrast, blurred fringes, a lower gamma.
    assert est.by_contrast and est.by_contrast[0][1] < est.by_contrast[-1][1]
    assert after.mask.mean() >= before.mask.mean()  # measured 0.549 -> 0.557
    assert after.invalid_reasons["unwrap"].mean() < before.invalid_reasons["unwrap"].mean()
    m = before.mask & after.mask
    period = 200 / 3
    for axis in ("proj_x", "proj_y"):
        ra = measure_ripple(getattr(after, axis), m, period, 3)
        rb = measure_ripple(getattr(before, axis), m, period, 3, window=ra.window)
        # Measured (every other pixel): 3.4 -> 0.12 px (x), 4.2 -> 0.10 px (y); RMS 3.3 -> 0.67,
        # 3.4 -> 0.50 px.
        assert rb.harmonic_px > 2.0 and ra.harmonic_px < 0.3, (axis, rb, ra)
        assert ra.rms_px < 0.5 * rb.rms_px
