"""Board corners in projector pixels, from a camera view and its structured-light maps.

A projector cannot see, so its "view" of a board is borrowed from the camera:
structured light (Gray code, phase shift) tells, for every camera pixel, which
projector pixel lit it.  `corner_projector_points` turns those dense
correspondence maps into the projector coordinates of each board corner with a
robust local fit; `calibration.projector.calibrate_projector` then fits the
projector from them.

Conventions are those of `scanner.processing.geometry`: pixels of both devices
with centres at integer ``(u, v)`` (``u`` the column).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CornerProjection", "corner_projector_points"]


# Window half-width as a fraction of the distance to the nearest other corner.
# Wider windows average more quantisation error away (on synthetic Gray-code
# maps 0.6 / 0.8 / 1.0 gave corner RMS 0.025 / 0.017 / 0.013 px) and a
# quadratic still fits to < 0.001 px, but beyond 1.0 the window of an outer
# corner leaves the printed squares.
_WINDOW_FRACTION = 0.9
_MIN_WINDOW_PX = 4.0
_RANSAC_TRIALS = 100
_RANSAC_SCORE_SAMPLES = 300
# Consensus threshold of the affine RANSAC start, projector px: above Gray-code
# quantisation (<= 0.71 px in 2-D) plus the curvature an affine model misses.
_RANSAC_PX = 3.0
_IRLS_ROUNDS = 12
_TUKEY_C = 4.685
# Lower bound on the residual scale (px) so that nearly exact maps (synthetic,
# or a very good phase decoder) do not shrink the inlier band to nothing.
_MIN_SCALE_PX = 0.05
# A corner must lie inside the inliers' convex hull with some margin: the
# largest angle, seen from the corner, without a sample.  A chessboard's black
# square leaves a gap of ~90° (up to ~140° under strong tilt); 180° means the
# corner would be extrapolated.
_MAX_GAP_DEG = 160.0


@dataclass(frozen=True)
class CornerProjection:
    """Projector coordinates of board corners, from decoded correspondence maps.

    Attributes
    ----------
    points : (K, 2) float array
        Projector pixel ``(x, y)`` of each corner; NaN where not found.
    ok : (K,) bool array
        True where a point was found.
    residual_px : (K,) float array
        RMS of the 2-D residuals of the local fit over its inlier samples,
        projector pixels (about 0.41 px for ideal integer Gray-code maps, the
        quantisation); NaN where no fit was made.
    n_samples : (K,) int array
        Decoded samples the final local fit kept (its inliers).
    reasons : tuple of str
        One line per corner not found, e.g. ``"corner 12: only 9 decoded pixels
        within 21.0 px (need 40)"``, in corner order.
    """

    points: np.ndarray
    ok: np.ndarray
    residual_px: np.ndarray
    n_samples: np.ndarray
    reasons: tuple[str, ...]


def _design(d: np.ndarray) -> np.ndarray:
    """Quadratic design matrix (N, 6) of local offsets ``d`` (N, 2)."""
    x, y = d[:, 0], d[:, 1]
    return np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])


def _ransac_affine(
    d: np.ndarray, q: np.ndarray, threshold: float, rng: np.random.Generator
) -> np.ndarray:
    """Inlier mask (N,) of the affine map ``d -> q`` with the largest consensus."""
    n = len(d)
    idx = rng.integers(0, n, size=(_RANSAC_TRIALS, 3))
    a = np.concatenate([np.ones((_RANSAC_TRIALS, 3, 1)), d[idx]], axis=2)  # (T, 3, 3)
    det = np.linalg.det(a)
    good = np.abs(det) > 1e-6  # offsets are normalised to the window, so this is scale-free
    if not good.any():
        return np.ones(n, dtype=bool)
    coef = np.linalg.solve(a[good], q[idx[good]])  # (T', 3, 2)
    # Score on a random subset: the consensus ranking needs a few hundred samples, not all.
    sub = rng.choice(n, size=min(n, _RANSAC_SCORE_SAMPLES), replace=False)
    pred = coef[:, :1] + d[sub][None] @ coef[:, 1:]  # (T', S, 2)
    score = (np.sum((pred - q[sub][None]) ** 2, axis=2) < threshold**2).sum(axis=1)
    best = coef[int(np.argmax(score))]
    return np.sum((best[:1] + d @ best[1:] - q) ** 2, axis=1) < threshold**2


def _max_angle_gap_deg(d: np.ndarray) -> float:
    """Largest angular gap (degrees) between the directions of offsets ``d`` (N, 2)."""
    ang = np.sort(np.arctan2(d[:, 1], d[:, 0]))
    if len(ang) < 2:
        return 360.0
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    return float(np.degrees(gaps.max()))


def _fit_corner(
    d: np.ndarray, q: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust quadratic fit of ``q`` (N, 2) projector px over offsets ``d`` (N, 2).

    Returns the value at ``d = 0`` (2,), the inlier mask (N,) and the inlier
    RMS of the 2-D residuals (px).
    """
    inl = _ransac_affine(d, q, _RANSAC_PX, rng)
    a = _design(d)
    w = inl.astype(np.float64)
    coef = np.zeros((6, 2))
    for _ in range(_IRLS_ROUNDS):
        # Normal equations: 6 unknowns on offsets scaled to [-1, 1] are well conditioned.
        aw = a * w[:, None]
        coef = np.linalg.solve(aw.T @ a + 1e-12 * np.eye(6), aw.T @ q)
        r = np.linalg.norm(a @ coef - q, axis=1)
        # Scale from the median 2-D residual of the current inliers; for Gaussian
        # errors the 2-D norm's median is 1.18 times the per-axis sigma.
        scale = max(float(np.median(r[w > 0])) / 1.1774, _MIN_SCALE_PX)
        c = _TUKEY_C * scale
        new_w = np.where(r < c, (1.0 - (r / c) ** 2) ** 2, 0.0)
        converged = np.allclose(new_w, w, atol=1e-4)
        w = new_w
        if converged:
            break
    inl = w > 0
    rms = float(np.sqrt(np.mean(np.sum((a[inl] @ coef - q[inl]) ** 2, axis=1))))
    return coef[0], inl, rms


def _nearest_spacing(corners: np.ndarray) -> np.ndarray:
    """Distance (K,) px from each corner to its nearest other (finite) corner."""
    diff = corners[:, None, :] - corners[None, :, :]
    dist = np.linalg.norm(diff, axis=2)
    np.fill_diagonal(dist, np.inf)
    dist[~np.isfinite(dist)] = np.inf
    return dist.min(axis=1)


def corner_projector_points(
    proj_x: np.ndarray,
    proj_y: np.ndarray,
    corners: np.ndarray,
    *,
    window_px: float | np.ndarray | None = None,
    min_samples: int = 40,
    max_residual_px: float = 1.5,
    rng: np.random.Generator | None = None,
) -> CornerProjection:
    """Projector coordinates of camera corners, by a robust local fit of decoded maps.

    For each corner the decoded pixels in a square window around it are fitted
    with a quadratic map from camera offset to projector pixel: an affine
    RANSAC picks the consistent samples, then iteratively reweighted least
    squares (Tukey biweight) refines the quadratic.  Its value at the corner is
    the corner's projector point, subpixel even from integer Gray-code maps.
    The samples need not reach the corner itself: a chessboard's black squares,
    which decode poorly, may be missing entirely, as long as decoded samples
    surround the corner (white squares on opposite sides).

    Parameters
    ----------
    proj_x, proj_y : (H, W) float arrays
        Projector column and row, projector pixels, decoded at each camera pixel
        (row ``v``, column ``u``); NaN where not decoded.  A sample is used only
        where both are finite.
    corners : (K, 2) array
        Camera corner positions ``(u, v)``, subpixel, camera pixels.
    window_px : float or (K,) array, optional
        Half-width of the square window around each corner, camera pixels.
        Default: 0.9 times the distance from each corner to its nearest
        neighbour in ``corners`` (so ``corners`` must then hold at least two).
    min_samples : int
        Fewest decoded samples (and fewest inliers) a corner's fit needs.
    max_residual_px : float
        A corner whose fit has an inlier RMS above this, projector pixels, is
        not found (the map is not smooth there: a depth edge, a bad decode).
    rng : numpy.random.Generator, optional
        Source for the RANSAC samples; default ``np.random.default_rng(0)`` so
        that results repeat.

    Returns
    -------
    CornerProjection

    Raises
    ------
    ValueError
        Maps of different or non-2-D shapes, corners not (K, 2), a window that
        cannot be derived (fewer than two corners), or ``min_samples < 6``.
    """
    # Left in their own dtype (float32 from decoders): only windows are converted.
    px, py = np.asarray(proj_x), np.asarray(proj_y)
    if px.ndim != 2 or px.shape != py.shape:
        raise ValueError(
            f"proj_x and proj_y must be 2-D arrays of one shape, got {px.shape} and {py.shape}"
        )
    c = np.asarray(corners, dtype=np.float64)
    if c.ndim == 3 and c.shape[1] == 1:
        c = c[:, 0]  # OpenCV's (K, 1, 2)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"corners must have shape (K, 2), got {np.shape(corners)}")
    if min_samples < 6:
        raise ValueError(f"min_samples must be at least 6 (a quadratic), got {min_samples}")
    k = len(c)
    if window_px is None:
        if k < 2:
            raise ValueError("window_px is needed when fewer than two corners are given")
        half = _WINDOW_FRACTION * _nearest_spacing(c)
    else:
        half = np.broadcast_to(np.asarray(window_px, dtype=np.float64), (k,)).copy()
    rng = np.random.default_rng(0) if rng is None else rng

    h, w = px.shape
    points = np.full((k, 2), np.nan)
    residual = np.full(k, np.nan)
    n_kept = np.zeros(k, dtype=np.int64)
    reasons: list[str] = []
    for i in range(k):
        cu, cv = c[i]
        hw = half[i]
        if not (np.isfinite(cu) and np.isfinite(cv)):
            reasons.append(f"corner {i}: camera position not finite")
            continue
        if not (np.isfinite(hw) and hw >= _MIN_WINDOW_PX):
            reasons.append(f"corner {i}: window {hw:.1f} px too small (need {_MIN_WINDOW_PX})")
            continue
        u0, u1 = max(int(np.ceil(cu - hw)), 0), min(int(np.floor(cu + hw)), w - 1)
        v0, v1 = max(int(np.ceil(cv - hw)), 0), min(int(np.floor(cv + hw)), h - 1)
        if u1 < u0 or v1 < v0:
            reasons.append(f"corner {i}: outside the decoded image")
            continue
        sx, sy = px[v0 : v1 + 1, u0 : u1 + 1], py[v0 : v1 + 1, u0 : u1 + 1]
        vv, uu = np.nonzero(np.isfinite(sx) & np.isfinite(sy))
        n = len(uu)
        if n < min_samples:
            reasons.append(
                f"corner {i}: only {n} decoded pixels within {hw:.1f} px (need {min_samples})"
            )
            continue
        # Offsets scaled to the window keep the quadratic's normal equations well conditioned.
        d = np.column_stack([uu + u0 - cu, vv + v0 - cv]) / hw
        q = np.column_stack([sx[vv, uu], sy[vv, uu]]).astype(np.float64)
        value, inl, rms = _fit_corner(d, q, rng)
        n_in = int(inl.sum())
        residual[i] = rms
        if n_in < min_samples:
            reasons.append(
                f"corner {i}: only {n_in} of {n} decoded pixels agree on a smooth map "
                f"(need {min_samples})"
            )
            continue
        gap = _max_angle_gap_deg(d[inl])
        if gap > _MAX_GAP_DEG:
            reasons.append(
                f"corner {i}: decoded pixels on one side only (gap {gap:.0f}° around the "
                f"corner, max {_MAX_GAP_DEG:.0f}°)"
            )
            continue
        if not rms <= max_residual_px:
            reasons.append(
                f"corner {i}: local fit RMS {rms:.2f} px (max {max_residual_px:.2f} px)"
            )
            continue
        points[i] = value
        n_kept[i] = n_in
    return CornerProjection(
        points=points,
        ok=np.all(np.isfinite(points), axis=1),
        residual_px=residual,
        n_samples=n_kept,
        reasons=tuple(reasons),
    )
