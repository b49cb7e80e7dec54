"""IncrementalGrayDecoder gives decode_gray's result, whatever the order of the frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scanner.errors import InputError
from scanner.io.capture import read_capture
from scanner.processing.structured import GrayCodeSpec, decode_gray, gray_kernels
from scanner.processing.structured.common import DecodeResult
from scanner.processing.structured.incremental import IncrementalGrayDecoder

REAL = Path(__file__).resolve().parents[2] / ".." / "shared" / "realdata" / "procam-graycode"


def capture(spec: GrayCodeSpec, dtype: type = np.uint8, seed: int = 0) -> list[np.ndarray]:
    """A (120, 160) camera's view of a warped plane under the spec's patterns.

    Ambient light, global light growing to the right (doubtful pixels there), a
    shadowed corner and noise, so that every invalid reason and the value tests occur.
    """
    rng = np.random.default_rng(seed)
    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w]
    x = np.clip(np.rint(5.0 + 0.2 * u + 3.0 * np.sin(v / 15.0)), 0, spec.width - 1).astype(int)
    y = np.clip(np.rint(4.0 + 0.3 * v), 0, spec.height - 1).astype(int)
    glob = np.linspace(0.0, 140.0, w)[None, :]
    direct = np.full((h, w), 100.0)
    direct[:20, :30] = 0.0
    out = []
    for pat in spec.patterns():
        lit = pat[y, x] / 255.0
        img = 10.0 + direct * lit + glob * pat.mean() / 255.0 + rng.normal(0.0, 1.5, (h, w))
        img = np.clip(np.rint(img), 0, 255)
        out.append((img * 257).astype(np.uint16) if dtype == np.uint16 else img.astype(dtype))
    return out


def assert_same(a: DecodeResult, b: DecodeResult) -> None:
    for name in ("proj_x", "proj_y", "mask", "confidence", "direct", "global_light"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.projector_size == b.projector_size
    assert list(a.invalid_reasons) == list(b.invalid_reasons)
    for name, m in a.invalid_reasons.items():
        np.testing.assert_array_equal(m, b.invalid_reasons[name], err_msg=name)


@pytest.mark.parametrize(("dtype", "order", "kwargs"), [
    (np.uint8, "forward", {}),
    (np.uint8, "shuffled", {}),
    (np.uint8, "backward", {"robust": False}),
    (np.uint16, "shuffled", {"black_ratio": 0.05}),
    (np.uint8, "forward", {"separation_levels": (0, 3), "contrast_threshold": 4.0}),
])
def test_same_as_decode_gray(dtype: type, order: str, kwargs: dict) -> None:
    spec = GrayCodeSpec(64, 40)
    imgs = capture(spec, dtype)
    ref = decode_gray(imgs, spec, **kwargs)
    assert (ref.invalid_reasons["indirect"].any() and ref.invalid_reasons["shadow"].any()) \
        or kwargs.get("robust") is False
    idx = list(range(spec.n_images))
    if order == "shuffled":
        np.random.default_rng(1).shuffle(idx)
    elif order == "backward":
        idx.reverse()
    dec = IncrementalGrayDecoder(spec, **kwargs)
    for i in idx:
        dec.add(i, imgs[i])
    assert_same(dec.result(), ref)
    assert_same(dec.result(), ref)  # repeatable


def test_errors() -> None:
    spec = GrayCodeSpec(64, 40)
    imgs = capture(spec)
    dec = IncrementalGrayDecoder(spec)
    dec.add(0, imgs[0])
    with pytest.raises(InputError, match="added already"):
        dec.add(0, imgs[0])
    with pytest.raises(InputError, match="index"):
        dec.add(spec.n_images, imgs[0])
    with pytest.raises(InputError, match="first frame"):
        dec.add(1, imgs[1][:-1])
    with pytest.raises(InputError, match="first frame"):
        dec.add(1, imgs[1].astype(np.uint16))
    with pytest.raises(InputError, match="missing"):
        dec.result()
    assert dec.missing == list(range(1, spec.n_images))
    with pytest.raises(InputError):
        IncrementalGrayDecoder(spec, contrast_threshold=-1.0)


def test_real_capture() -> None:
    folder = REAL / "capture_0"
    if not folder.is_dir():
        pytest.skip(f"real Gray-code capture not found at {folder.resolve()}")
    spec = GrayCodeSpec(1024, 768)
    imgs = read_capture(folder, spec)
    dec = IncrementalGrayDecoder(spec)
    for i, img in enumerate(imgs):
        dec.add(i, img)
    assert_same(dec.result(), decode_gray(imgs, spec))


@pytest.mark.parametrize(("dtype", "kwargs"), [
    (np.uint8, {}), (np.uint8, {"robust": False}), (np.uint16, {"black_ratio": 0.05}),
    (np.uint8, {"separation_levels": (0, 3), "contrast_threshold": 4.0}),
])
def test_compiled_decode_gray_is_the_numpy_one(dtype: type, kwargs: dict,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    spec = GrayCodeSpec(64, 40, centred=True)
    imgs = capture(spec, dtype, seed=2)
    fast = decode_gray(imgs, spec, **kwargs)
    monkeypatch.setattr(gray_kernels, "AVAILABLE", False)
    assert_same(fast, decode_gray(imgs, spec, **kwargs))


def test_numpy_path_of_the_incremental_decoder(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = GrayCodeSpec(64, 40)
    imgs = capture(spec, seed=3)
    ref = decode_gray(imgs, spec)
    monkeypatch.setattr(gray_kernels, "AVAILABLE", False)
    dec = IncrementalGrayDecoder(spec)
    for i in np.random.default_rng(4).permutation(spec.n_images):
        dec.add(int(i), imgs[i])
    assert_same(dec.result(), ref)


@pytest.mark.parametrize(("dtype", "order", "kwargs"), [
    (np.uint8, "forward", {}),
    (np.uint8, "shuffled", {"min_modulation": 6.0}),
    (np.uint16, "backward", {"black_ratio": 0.05, "robust": False}),
])
def test_phase_decoder_is_decode_phase(dtype: type, order: str, kwargs: dict) -> None:
    from scanner.processing.structured.incremental import IncrementalPhaseDecoder
    from scanner.processing.structured.phase import PhaseGraySpec, decode_phase

    spec = PhaseGraySpec(64, 48, steps=4, period_px=8.0)
    images = capture(spec, dtype, seed=5)
    want = decode_phase(images, spec, **kwargs)
    assert 0.3 < want.mask.mean() < 0.99 and (~want.mask).sum() > 100  # both kinds
    idx = list(range(len(images)))
    if order == "shuffled":
        np.random.default_rng(2).shuffle(idx)
    elif order == "backward":
        idx.reverse()
    dec = IncrementalPhaseDecoder(spec, **kwargs)
    for i in idx[:-1]:
        dec.add(i, images[i])
    with pytest.raises(InputError, match=f"frames \\[{idx[-1]}\\]"):
        dec.result()
    dec.add(idx[-1], images[idx[-1]])
    assert_same(dec.result(), want)
    with pytest.raises(InputError, match="added already"):
        dec.add(idx[0], images[idx[0]])


@pytest.mark.parametrize("spec", [GrayCodeSpec(64, 40), GrayCodeSpec(1024, 768),
                                  GrayCodeSpec(5, 3)])
def test_capture_order_is_a_permutation_ending_on_a_row_pair(spec: GrayCodeSpec) -> None:
    from scanner.processing.structured.gray import separation_images
    from scanner.processing.structured.incremental import capture_order
    from scanner.processing.structured.phase import PhaseGraySpec

    order = capture_order(spec)
    assert sorted(order) == list(range(spec.n_images))
    assert order[:2] == [spec.white_index, spec.black_index]
    if spec.row_bits > 4:  # a row bit the light model does not need: it goes last
        a, b = order[-2:]
        assert b == a + 1 and a >= 2 * spec.col_bits and a % 2 == 0
        assert a not in separation_images(spec, (1, 5))
    phase = PhaseGraySpec(spec.width, spec.height, period_px=8.0)
    order = capture_order(phase)
    assert sorted(order) == list(range(phase.n_images))
    fringes = list(range(phase.gray.n_images, phase.n_images))
    if spec.row_bits > 4:
        # The fringes come just before the last pair, a row bit the unwrapping uses.
        assert order[-2 - len(fringes):-2] == fringes
        k = (order[-2] - 2 * spec.col_bits) // 2
        assert k < spec.row_bits - phase.coarse_drop


@pytest.mark.parametrize(("dtype", "kwargs"), [
    (np.uint8, {}), (np.uint8, {"robust": False}), (np.uint16, {"black_ratio": 0.05}),
    (np.uint8, {"separation_levels": (0, 3), "contrast_threshold": 4.0}),
])
def test_capture_order_gives_decode_gray(dtype: type, kwargs: dict) -> None:
    from scanner.processing.structured.incremental import capture_order

    spec = GrayCodeSpec(64, 40, centred=True)
    imgs = capture(spec, dtype, seed=6)
    dec = IncrementalGrayDecoder(spec, **kwargs)
    for i in capture_order(spec, kwargs.get("separation_levels", (1, 5))):
        dec.add(i, imgs[i])
    assert_same(dec.result(), decode_gray(imgs, spec, **kwargs))


@pytest.mark.parametrize(("dtype", "kwargs", "compiled"), [
    (np.uint8, {}, True), (np.uint8, {"min_modulation": 6.0, "contrast_threshold": 3.0}, True),
    (np.uint16, {"black_ratio": 0.05, "robust": False}, True),
    (np.uint8, {}, False),
])
def test_phase_decoder_in_capture_order(dtype: type, kwargs: dict, compiled: bool,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from scanner.processing.structured import phase_kernels
    from scanner.processing.structured.incremental import IncrementalPhaseDecoder, capture_order
    from scanner.processing.structured.phase import PhaseGraySpec, decode_phase

    spec = PhaseGraySpec(64, 48, steps=4, period_px=8.0, centred=True)
    images = capture(spec, dtype, seed=7)
    rng, g, top = np.random.default_rng(8), spec.gray.n_images, np.iinfo(dtype).max
    for k in range(g, spec.n_images):  # fringes of noise: unwrap errors
        images[k][90:110, 100:140] = rng.integers(0, top, (20, 40))
    for k in range(g):  # a dim patch: low contrast
        images[k][60:80, 40:80] = images[k][60:80, 40:80] // 8 + top // 4
    images[0][20:40, 120:150] = top // 2  # a most significant bit undecided
    images[1][20:40, 120:150] = top // 2 + 1
    want = decode_phase(images, spec, **kwargs)
    # Several reasons at once, so that their precedence is checked.
    assert sum(m.any() for m in want.invalid_reasons.values()) >= 3 + kwargs.get("robust", 1)
    if not compiled:
        monkeypatch.setattr(phase_kernels, "AVAILABLE", False)
    dec = IncrementalPhaseDecoder(spec, **kwargs)
    order = capture_order(spec)
    for i in order:
        dec.add(i, images[i])
    # Before the last pair the result but its last axis was prepared (compiled path).
    assert (dec._last is not None) == (compiled and phase_kernels.AVAILABLE)
    assert_same(dec.result(), want)
    assert_same(dec.result(), want)  # repeatable
