"""Laser speckle: a coherent field on the lit surface, imaged through the lens pupil.

A laser lights an optically rough surface (roughness well above the
wavelength), so the field leaving each surface element has a random phase.
The lens passes only the spatial frequencies inside its pupil, so the image is
the random field low-passed by the pupil: ``I = |F^-1[P . F[sqrt(I0) e^(i phi)]]|^2``
with ``I0`` the geometric image of the lit surface and ``P`` a disc of radius
``NA / lambda`` (amplitude cut-off, ``NA = 1 / (2 N)`` for an f-number ``N``
focused far away).  This gives fully developed speckle (contrast 1) with a
grain of about ``lambda * N`` at the sensor, and -- what limits triangulation
-- a random shift of the stripe's centroid of about ``lambda / (2 pi sin u)``
(Dorsch, Haeusler and Herrmann, Appl. Opt. 33(7), 1994).  The pixels then
integrate the intensity over their area, which lowers the *measured* contrast
when the grain is smaller than a pixel but leaves the centroid's scatter as it
is.

A partially coherent source (``contrast < 1``) mixes the speckle image with
its ensemble mean ``I0 * |h|^2`` (the incoherent image).

The field is computed on a grid ``oversample`` times finer than the pixels, in
overlapping tiles only where there is light; the random phase of each fine
sample is a hash of its position and of the view ``key``, so the same view
gives the same speckle (a resumed scan sees the same frames) and each table
step a new one (the surface has moved).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
import scipy.fft

__all__ = ["coherent_image", "grain_px", "oversampling", "pupil_cutoff"]

_TILE = 128  # fine samples per tile side (FFT size)
_HALO = 24  # fine samples of overlap each side: the amplitude PSF's ring tails
_BANK = 1024  # side of the phase bank, fine samples


def pupil_cutoff(wavelength_nm: float, f_number: float, pixel_pitch_um: float,
                 oversample: int) -> float:
    """Amplitude cut-off of the pupil, cycles per fine sample: ``NA / lambda * pitch / os``."""
    na = 1.0 / (2.0 * f_number)
    return na / (wavelength_nm * 1e-3) * pixel_pitch_um / oversample


def oversampling(wavelength_nm: float, f_number: float, pixel_pitch_um: float) -> int:
    """Fine samples per pixel (each axis) that hold the speckle intensity without aliasing.

    The intensity's band reaches twice the amplitude cut-off; with ``os``
    samples per pixel that must stay near or below Nyquist (0.5 cycles per sample).
    """
    fc_px = pupil_cutoff(wavelength_nm, f_number, pixel_pitch_um, 1)  # cycles per pixel
    # At least the amplitude's Nyquist rate (a cut-off below 0.45 cycles per sample);
    # large pixels (a low resolution) need many samples each, which costs as much as a
    # high resolution's stripe.
    return int(max(2, math.ceil(4.0 * fc_px - 0.3), math.ceil(fc_px / 0.45)))


def grain_px(wavelength_nm: float, f_number: float, pixel_pitch_um: float) -> float:
    """Mean speckle grain at the sensor, pixels: the intensity's correlation width.

    For a circular pupil the intensity's autocorrelation falls to its first zero at
    ``1.22 * lambda * N``; this returns ``lambda * N / pitch``, the usual grain size.
    """
    return wavelength_nm * 1e-3 * f_number / pixel_pitch_um


@lru_cache(maxsize=8)
def _filters(cutoff: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Pupil mask, normalised optical transfer function (OTF) and pupil fill, for one tile."""
    f = scipy.fft.fftfreq(_TILE)
    rho = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2) / cutoff
    # A disc whose edge rolls off over the outer 15 % of its radius (a lens's pupil is
    # never a perfect knife edge): the PSF's rings then die within the tiles' halo.
    edge = np.clip((1.0 - rho) / 0.15 + 0.5, 0.0, 1.0)
    pupil = (0.5 - 0.5 * np.cos(np.pi * edge)).astype(np.complex64)
    fill = float((np.abs(pupil) ** 2).mean())
    # The incoherent image's transfer function: the pupil's autocorrelation.
    psf_intensity = np.abs(scipy.fft.ifft2(pupil)) ** 2
    otf = scipy.fft.fft2(psf_intensity / psf_intensity.sum()).astype(np.complex64)
    return pupil, otf, fill


@lru_cache(maxsize=1)
def _phase_bank() -> np.ndarray:
    """A fixed (1024, 1024) bank of random unit phasors, read at per-view offsets."""
    rng = np.random.default_rng(0x5EC)
    return np.exp(1j * rng.uniform(0.0, 2.0 * np.pi, (_BANK, _BANK))).astype(np.complex64)


def _phases(row0: int, col0: int, key: int) -> np.ndarray:
    """Unit phasors (_TILE, _TILE) of the fine samples from ``(row0, col0)`` in view ``key``.

    The bank is periodic (1024 fine samples, 256 pixels at 4x): a view's speckle
    repeats that far apart, which no stripe measurement can see, and each view
    reads it at its own offset and orientation.
    """
    bank = _phase_bank()
    # Mix the key (SplitMix64 finaliser) so that nearby keys read far-apart offsets.
    z = (key + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    z ^= z >> 31
    oy, ox, flip = z & 0x3FF, (z >> 10) & 0x3FF, (z >> 20) & 3
    rows = (row0 + oy + np.arange(_TILE)) % _BANK
    cols = (col0 + ox + np.arange(_TILE)) % _BANK
    if flip & 1:
        rows = (_BANK - 1) - rows
    if flip & 2:
        rows, cols = cols, rows
        return bank[np.ix_(rows, cols)].T
    return bank[np.ix_(rows, cols)]


def view_key(parts: Sequence[int | float]) -> int:
    """A 64-bit key from the numbers that identify a view (scene version, angle, laser)."""
    data = np.array([float(p) for p in parts], np.float64).tobytes()
    h = 0xCBF29CE484222325
    for byte in data:  # FNV-1a: short input, stable across runs and platforms
        h = ((h ^ byte) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def coherent_image(intensity: np.ndarray, *, oversample: int, cutoff: float, contrast: float,
                   key: int, origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Image of a laser-lit rough surface through a circular pupil, integrated over pixels.

    Parameters
    ----------
    intensity : (h * os, w * os) float32 array
        Geometric image ``I0`` of the laser light on the fine grid (what a
        perfect lens would form), any linear unit.
    oversample : int
        Fine samples per pixel along each axis (``os``).
    cutoff : float
        Amplitude cut-off of the pupil, cycles per fine sample (:func:`pupil_cutoff`),
        below 0.5.
    contrast : float
        Speckle contrast of the source in ``[0, 1]``: 1 for a coherent laser,
        0 for incoherent light (the image is then ``I0`` blurred by the
        diffraction-limited PSF).
    key : int
        Identifies the view (:func:`view_key`): same key, same speckle.
    origin : (int, int)
        Position ``(row, col)`` of the array's first sample on the camera's whole
        fine grid, so that a patch's speckle does not depend on its bounds.

    Returns
    -------
    (h, w) float32 array
        Mean intensity over each pixel; its ensemble mean is ``I0`` blurred by
        the PSF and integrated over the pixel (energy is conserved).

    Raises
    ------
    ValueError
        For a shape that is not a multiple of ``oversample``, a cut-off at or
        above 0.5 or a contrast outside ``[0, 1]``.
    """
    img = np.asarray(intensity, np.float32)
    if img.ndim != 2 or img.shape[0] % oversample or img.shape[1] % oversample:
        raise ValueError(f"intensity must be 2-D with sides multiple of {oversample}, "
                         f"got {img.shape}")
    if not 0.0 < cutoff < 0.5:
        raise ValueError(f"pupil cut-off {cutoff} cycles/sample must be in (0, 0.5)")
    if not 0.0 <= contrast <= 1.0:
        raise ValueError(f"speckle contrast {contrast} must be in [0, 1]")
    hf, wf = img.shape
    step = _TILE - 2 * _HALO
    pupil, otf, fill = _filters(round(cutoff, 9))
    out = np.zeros((hf, wf), np.float32)
    # Tile origins: cores of ``step`` samples, each with a halo read from its neighbours.
    padded = np.pad(img, ((_HALO, _TILE), (_HALO, _TILE)))
    # Which cores have light within a halo of them: block maxima, then their neighbours
    # (the halo is shorter than a core), instead of scanning every tile.
    nr, nc = -(-hf // step), -(-wf // step)
    blocks = np.zeros((nr * step, nc * step), np.float32)
    blocks[:hf, :wf] = img
    lit = blocks.reshape(nr, step, nc, step).max(axis=(1, 3)) > 0.0
    near = lit.copy()
    near[1:] |= lit[:-1]
    near[:-1] |= lit[1:]
    near[:, 1:] |= near[:, :-1].copy()
    near[:, :-1] |= near[:, 1:].copy()
    tiles = [(int(r) * step, int(c) * step) for r, c in zip(*np.nonzero(near), strict=True)]
    # Batches bound the memory (a few tiles of 128 x 128 complex at a time).
    batch = 64
    for b0 in range(0, len(tiles), batch):
        group = tiles[b0:b0 + batch]
        field = np.empty((len(group), _TILE, _TILE), np.complex64)
        for k, (r, c) in enumerate(group):
            amp = np.sqrt(np.maximum(padded[r:r + _TILE, c:c + _TILE], 0.0))
            field[k] = amp * _phases(origin[0] + r - _HALO,
                                                              origin[1] + c - _HALO, key)
        spectrum = scipy.fft.fft2(field, axes=(1, 2), workers=-1)
        speckled = np.abs(scipy.fft.ifft2(spectrum * pupil, axes=(1, 2), workers=-1)) ** 2
        speckled /= np.float32(fill)  # mean intensity = I0 blurred by |h|^2 (Parseval)
        if contrast < 1.0:
            inten = np.stack([padded[r:r + _TILE, c:c + _TILE] for r, c in group])
            mean = scipy.fft.ifft2(scipy.fft.fft2(inten, axes=(1, 2), workers=-1) * otf,
                                   axes=(1, 2), workers=-1).real
            speckled = contrast * speckled + (1.0 - contrast) * np.maximum(mean, 0.0)
        for k, (r, c) in enumerate(group):
            core = speckled[k, _HALO:_HALO + step, _HALO:_HALO + step]
            rr, cc = min(step, hf - r), min(step, wf - c)
            out[r:r + rr, c:c + cc] = core[:rr, :cc]
    return out.reshape(hf // oversample, oversample, wf // oversample,
                       oversample).mean(axis=(1, 3))
