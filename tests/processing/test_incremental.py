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
