"""What a webcam does to the image after the optics: pixel formats, vignetting, defocus.

* **MJPG**: a USB webcam at 1280x960 and 30 frames/s sends motion JPEG with
  4:2:2 chroma (colour at half the horizontal resolution), quality 70-90;
  :func:`mjpg` encodes and decodes a frame exactly so (libjpeg through OpenCV).
* **YUYV**: raw 4:2:2, BT.601 studio range (Y 16-235): no blocks, but colour
  halved across the rows and levels requantised (:func:`yuyv`).
* **Vignetting**: the natural ``cos^4`` fall-off of a wide lens's field
  (:func:`vignetting`).
* **Defocus**: a fixed-focus lens is sharp at one distance; the blur circle
  elsewhere follows thin-lens optics (:func:`defocus_sigma_px`) and is applied
  per pixel by blending a few blurred copies (:func:`defocus`).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["ENCODINGS", "defocus", "defocus_sigma_px", "encode", "mjpg", "vignetting", "yuyv"]

#: Pixel formats a simulated webcam can deliver.
ENCODINGS = ("raw", "yuyv", "mjpg")


def mjpg(frame: np.ndarray, quality: int) -> np.ndarray:
    """A BGR frame (H, W, 3) uint8 after JPEG 4:2:2 at ``quality`` (1-100) and decoding."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality),
              cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422]
    ok, data = cv2.imencode(".jpg", frame, params)
    if not ok:  # pragma: no cover - libjpeg refuses only impossible input
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(data, cv2.IMREAD_COLOR)


def yuyv(frame: np.ndarray) -> np.ndarray:
    """A BGR frame (H, W, 3) uint8 (W even) sent as YUYV 4:2:2 (BT.601 studio range)."""
    h, w = frame.shape[:2]
    if w % 2:
        raise ValueError(f"YUYV needs an even width, got {w}")
    bgr = frame.astype(np.float32)
    b, g, r = bgr[..., 0], bgr[..., 1], bgr[..., 2]
    y = 16.0 + (65.481 * r + 128.553 * g + 24.966 * b) / 255.0
    u = 128.0 + (-37.797 * r - 74.203 * g + 112.0 * b) / 255.0
    v = 128.0 + (112.0 * r - 93.786 * g - 18.214 * b) / 255.0
    # One U and one V per pixel pair (the average of the two, as a webcam's ISP does).
    u2 = 0.5 * (u[:, 0::2] + u[:, 1::2])
    v2 = 0.5 * (v[:, 0::2] + v[:, 1::2])
    packed = np.empty((h, w, 2), np.uint8)
    packed[..., 0] = np.clip(np.rint(y), 0, 255)
    packed[:, 0::2, 1] = np.clip(np.rint(u2), 0, 255)
    packed[:, 1::2, 1] = np.clip(np.rint(v2), 0, 255)
    return cv2.cvtColor(packed, cv2.COLOR_YUV2BGR_YUYV)


def encode(frame: np.ndarray, encoding: str, quality: int = 85) -> np.ndarray:
    """The frame as the host receives it in ``encoding`` (one of :data:`ENCODINGS`)."""
    if encoding == "raw":
        return frame
    if encoding == "mjpg":
        return mjpg(frame, quality)
    if encoding == "yuyv":
        return yuyv(frame)
    raise ValueError(f"unknown webcam encoding {encoding!r} (known: {', '.join(ENCODINGS)})")


def vignetting(rays_cam: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Relative illumination ``cos^4`` of each pixel's field angle.

    Parameters
    ----------
    rays_cam : (H*W, 3) array
        Pixel rays in the camera frame (any length).
    shape : (int, int)
        ``(H, W)``.

    Returns
    -------
    (H, W) float32 array
        1 on the optical axis, less toward the corners.
    """
    d = np.asarray(rays_cam, np.float64)
    cos = d[:, 2] / np.linalg.norm(d, axis=1)
    return (cos ** 4).reshape(shape).astype(np.float32)


def defocus_sigma_px(depth_mm: np.ndarray, *, focal_length_mm: float, f_number: float,
                     focus_mm: float, pixel_pitch_um: float) -> np.ndarray:
    """Gaussian sigma, pixels, of the defocus blur of points at ``depth_mm`` (thin lens).

    The blur circle's diameter at the sensor is
    ``c = (f / N) * f * |z - s| / (z * (s - f))`` for an object at distance ``z``
    and the lens focused at ``s``; a uniform disc of diameter ``c`` has the
    second moment of a Gaussian of sigma ``c / 4``.

    Parameters
    ----------
    depth_mm : array
        Distances along the optical axis, mm (non-positive or infinite: no blur).
    focal_length_mm, f_number, focus_mm, pixel_pitch_um : float
        The lens and the sensor.

    Returns
    -------
    array, the shape of ``depth_mm``
        Sigma in pixels.
    """
    z = np.asarray(depth_mm, np.float64)
    f = focal_length_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        c_mm = (f / f_number) * f * np.abs(z - focus_mm) / (z * (focus_mm - f))
    c_mm = np.where(np.isfinite(c_mm) & (z > f), c_mm, 0.0)
    return (c_mm * 1e3 / pixel_pitch_um / 4.0).astype(np.float32)


def defocus(image: np.ndarray, sigma_px: np.ndarray, *, step_px: float = 0.35) -> np.ndarray:
    """Blur each pixel of ``image`` by its own sigma, blending copies blurred at a few levels.

    Parameters
    ----------
    image : (H, W) or (H, W, C) float32 array
        Linear light.
    sigma_px : (H, W) array
        Blur sigma per pixel, pixels.
    step_px : float
        Spacing of the blur levels, pixels (linear blending in between).

    Returns
    -------
    float32 array, the shape of ``image``
    """
    sigma = np.asarray(sigma_px, np.float32)
    top = float(sigma.max()) if sigma.size else 0.0
    if top < 0.05:
        return image
    levels = np.arange(0.0, top + step_px, step_px, dtype=np.float32)
    pos = np.clip(sigma / step_px, 0.0, len(levels) - 1.0)
    lo = np.floor(pos).astype(np.int32)
    frac = (pos - lo).astype(np.float32)
    out = np.zeros_like(image, np.float32)
    for k, s in enumerate(levels):
        w = np.where(lo == k, 1.0 - frac, 0.0) + np.where(lo == k - 1, frac, 0.0)
        if not w.any():
            continue
        blurred = image if s == 0 else cv2.GaussianBlur(image, (0, 0), float(s))
        if image.ndim == 3:
            w = w[..., None]
        out += blurred * w.astype(np.float32)
    return out
