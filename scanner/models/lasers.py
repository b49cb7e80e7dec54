"""How well the lasers of one turntable scan agree, and their points merged into one cloud.

A scanner with several lasers sees each part of the object along each laser's
own stripes; a calibration error between the laser planes shows as an offset
between the surfaces the lasers give.  :func:`merge_lasers` measures it (mm,
turntable frame) before the points are joined for meshing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from scanner.models.cloud import PointCloud

__all__ = ["LaserAgreement", "LaserPair", "merge_lasers"]


@dataclass(frozen=True)
class LaserPair:
    """How two lasers' surfaces agree where both saw the object.

    Attributes
    ----------
    first, second : int
        Laser indices (``PointCloud.laser`` values), ``first < second``.
    patches : int
        Neighbourhoods examined (centred on points of either laser).
    overlap : float
        Fraction of ``patches`` in which both lasers have enough points,
        spread over an area, to fit a surface: where they overlap.
    rms_mm : float
        RMS separation of the two lasers' local surfaces over the overlap, mm.
    p95_mm : float
        95th percentile of the absolute separation, mm.
    mean_mm : float
        Mean signed separation, mm: how far ``second``'s surface lies outside
        ``first``'s (along the outward normal); a calibration error between
        the laser planes shows here as a bias.
    noise_mm : float
        RMS scatter of single points about the fitted local surfaces, mm (the
        scan's noise, for comparison).
    """

    first: int
    second: int
    patches: int
    overlap: float
    rms_mm: float
    p95_mm: float
    mean_mm: float
    noise_mm: float


@dataclass(frozen=True)
class LaserAgreement:
    """Disagreement between the lasers of one scan, pooled over every pair.

    Attributes
    ----------
    lasers : tuple of int
        Laser indices present in the cloud, ascending.
    points : tuple of int
        Points of each laser, in the order of ``lasers``.
    pairs : tuple of LaserPair
        One entry per pair of lasers.
    rms_mm, p95_mm : float
        RMS and 95th percentile of the absolute separation of the lasers'
        local surfaces, mm, over all pairs' overlaps; NaN without overlap.
    overlap : float
        Fraction of examined neighbourhoods where two lasers overlap (0 with
        fewer than two lasers).
    radius_mm : float
        Neighbourhood radius used, mm.
    note : str
        Empty when the figures are defined, else why they are NaN (one line).
    """

    lasers: tuple[int, ...]
    points: tuple[int, ...]
    pairs: tuple[LaserPair, ...]
    rms_mm: float
    p95_mm: float
    overlap: float
    radius_mm: float
    note: str = ""

    def summary(self) -> str:
        """One line: the figures, or why there are none."""
        if self.note:
            return f"laser agreement: {self.note}"
        mean = ", ".join(f"{p.first}->{p.second} {p.mean_mm:+.3f}" for p in self.pairs)
        return (f"laser agreement over {100 * self.overlap:.0f} % overlap: RMS "
                f"{self.rms_mm:.3f} mm, p95 {self.p95_mm:.3f} mm (mean offset {mean} mm)")


def merge_lasers(
    cloud: PointCloud,
    *,
    radius_mm: float = 2.0,
    min_points: int = 8,
    max_patches: int = 20000,
    seed: int = 0,
) -> tuple[PointCloud, LaserAgreement]:
    """Merge the points of every laser and measure how well the lasers agree.

    Each laser of a turntable scan sees the object along its own stripes, so
    the points of two lasers are never at the same places; the nearest
    neighbour distance between them would mostly measure the stripe spacing
    and the noise.  Instead, around sampled points, the points of both lasers
    within ``radius_mm`` are fitted together with one plane plus an offset
    between the lasers (least squares, in the frame of the neighbourhood's
    principal axes); the offset is the separation of the two lasers' local
    surfaces, with the noise of single points averaged out.  A neighbourhood
    counts only where each laser has ``min_points`` points spread over an area
    (not one stripe): its smaller principal spread must be at least 0.15
    ``radius_mm``.

    Parameters
    ----------
    cloud : PointCloud
        One scan; ``cloud.laser`` says which laser produced each point.
    radius_mm : float
        Neighbourhood radius, mm.  It must be larger than the spacing of one
        laser's stripes (about ``2 pi r / steps`` at radius ``r``) and small
        against the surface's radius of curvature.
    min_points : int
        Fewest points of each laser in a neighbourhood.
    max_patches : int
        Most neighbourhoods examined per pair (chosen at random, reproducibly).
    seed : int
        Seed of that choice.

    Returns
    -------
    merged : PointCloud
        Every point of ``cloud``, the lasers' points in order of laser index
        (within a laser, in their original order).
    agreement : LaserAgreement
        With NaN figures and a ``note`` when the cloud has fewer than two
        lasers or they do not overlap.
    """
    if radius_mm <= 0 or min_points < 3 or max_patches < 1:
        raise ValueError("need radius_mm > 0, min_points >= 3 and max_patches >= 1")
    ids = np.unique(cloud.laser)
    merged = cloud.select(np.argsort(cloud.laser, kind="stable"))
    counts = tuple(int(np.count_nonzero(cloud.laser == i)) for i in ids)
    lasers = tuple(int(i) for i in ids)
    nan = float("nan")
    if len(ids) < 2:
        what = "no points" if len(ids) == 0 else f"only laser {lasers[0]}"
        return merged, LaserAgreement(lasers, counts, (), nan, nan, 0.0, radius_mm,
                                      note=f"{what}: nothing to compare")

    rng = np.random.default_rng(seed)
    outward = _outward_reference(cloud)
    pairs = []
    offsets: list[np.ndarray] = []
    total = valid = 0
    for i, a in enumerate(lasers):
        for b in lasers[i + 1:]:
            pair, delta = _laser_pair(cloud, a, b, radius_mm, min_points, max_patches, rng,
                                      outward)
            pairs.append(pair)
            offsets.append(delta)
            total += pair.patches
            valid += delta.size
    delta = np.concatenate(offsets)
    if delta.size == 0:
        return merged, LaserAgreement(
            lasers, counts, tuple(pairs), nan, nan, 0.0, radius_mm,
            note=f"the lasers' points do not overlap within {radius_mm:g} mm")
    return merged, LaserAgreement(
        lasers, counts, tuple(pairs),
        rms_mm=float(np.sqrt(np.mean(delta ** 2))),
        p95_mm=float(np.percentile(np.abs(delta), 95)),
        overlap=valid / max(total, 1), radius_mm=radius_mm)


def _outward_reference(cloud: PointCloud) -> np.ndarray:
    """Per-point positions that outward normals point toward: viewpoints, else away from centre."""
    if len(cloud) and np.any(cloud.viewpoints):
        return cloud.viewpoints
    centre = cloud.points.mean(axis=0) if len(cloud) else np.zeros(3)
    return cloud.points + (cloud.points - centre)


def _laser_pair(
    cloud: PointCloud, a: int, b: int, radius: float, min_points: int, max_patches: int,
    rng: np.random.Generator, outward: np.ndarray,
) -> tuple[LaserPair, np.ndarray]:
    ia = np.flatnonzero(cloud.laser == a)
    ib = np.flatnonzero(cloud.laser == b)
    both = np.concatenate([ia, ib])
    centres = both if both.size <= max_patches else rng.choice(both, max_patches, replace=False)
    pa, pb = cloud.points[ia], cloud.points[ib]
    q = cloud.points[centres]
    near_a = cKDTree(pa).query_ball_point(q, radius)
    near_b = cKDTree(pb).query_ball_point(q, radius)
    # Cap each laser's share of a neighbourhood: the fit needs tens, not thousands.
    cap = 48
    m = len(centres)
    xa = np.zeros((m, cap, 3))
    xb = np.zeros((m, cap, 3))
    ma = np.zeros((m, cap), bool)
    mb = np.zeros((m, cap), bool)
    enough = np.zeros(m, bool)
    for k in range(m):
        la, lb = near_a[k], near_b[k]
        if len(la) < min_points or len(lb) < min_points:
            continue
        enough[k] = True
        for idx, pts, x, mask in ((la, pa, xa, ma), (lb, pb, xb, mb)):
            if len(idx) > cap:
                idx = rng.choice(idx, cap, replace=False)
            x[k, :len(idx)] = pts[idx]
            mask[k, :len(idx)] = True
    sel = np.flatnonzero(enough)
    delta, noise = _offset_fit(xa[sel], ma[sel], xb[sel], mb[sel], q[sel],
                               outward[centres[sel]] - q[sel], radius)
    ok = np.isfinite(delta)
    delta = delta[ok]
    nan = float("nan")
    pair = LaserPair(
        first=a, second=b, patches=m, overlap=delta.size / max(m, 1),
        rms_mm=float(np.sqrt(np.mean(delta ** 2))) if delta.size else nan,
        p95_mm=float(np.percentile(np.abs(delta), 95)) if delta.size else nan,
        mean_mm=float(np.mean(delta)) if delta.size else nan,
        noise_mm=float(np.sqrt(np.mean(noise[ok] ** 2))) if delta.size else nan)
    return pair, delta


def _offset_fit(
    xa: np.ndarray, ma: np.ndarray, xb: np.ndarray, mb: np.ndarray, centre: np.ndarray,
    toward_out: np.ndarray, radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Fit ``h = c0 + c1 x + c2 y + delta [point is b's]`` in each neighbourhood.

    ``xa``/``xb`` (M, K, 3) padded points with masks ``ma``/``mb`` (M, K);
    returns ``delta`` (M,) mm (NaN where a laser's points do not span an area)
    and the RMS residual (M,) mm.
    """
    m = xa.shape[0]
    if m == 0:
        return np.zeros(0), np.zeros(0)
    x = np.concatenate([xa, xb], axis=1) - centre[:, None, :]
    w = np.concatenate([ma, mb], axis=1).astype(np.float64)
    isb = np.concatenate([np.zeros_like(ma), mb], axis=1).astype(np.float64)
    n = w.sum(axis=1)
    mean = np.einsum("mk,mkj->mj", w, x) / n[:, None]
    d = (x - mean[:, None, :]) * w[..., None]
    cov = np.einsum("mki,mkj->mij", d, d) / n[:, None, None]
    _, vecs = np.linalg.eigh(cov)  # ascending: the first axis is the normal
    normal = vecs[:, :, 0]
    flip = np.einsum("mj,mj->m", normal, toward_out) < 0
    normal[flip] *= -1.0
    e1, e2 = vecs[:, :, 2], vecs[:, :, 1]
    u = np.einsum("mkj,mj->mk", x, e1) / radius
    v = np.einsum("mkj,mj->mk", x, e2) / radius
    h = np.einsum("mkj,mj->mk", x, normal)

    def spread(mask: np.ndarray) -> np.ndarray:
        # Smaller principal spread of one laser's points in the tangent plane (units of radius).
        wm = mask.astype(np.float64)
        cnt = wm.sum(axis=1)
        mu_u = (wm * u).sum(1) / cnt
        mu_v = (wm * v).sum(1) / cnt
        suu = (wm * (u - mu_u[:, None]) ** 2).sum(1) / cnt
        svv = (wm * (v - mu_v[:, None]) ** 2).sum(1) / cnt
        suv = (wm * (u - mu_u[:, None]) * (v - mu_v[:, None])).sum(1) / cnt
        tr, det = suu + svv, suu * svv - suv ** 2
        small = tr / 2 - np.sqrt(np.maximum(tr ** 2 / 4 - det, 0.0))
        return np.sqrt(np.maximum(small, 0.0))

    k = xa.shape[1]
    ok = (spread(np.concatenate([ma, np.zeros_like(mb)], 1)) >= 0.15) & (
        spread(np.concatenate([np.zeros((m, k), bool), mb], 1)) >= 0.15)
    design = np.stack([w, u * w, v * w, isb], axis=-1)  # (M, 2K, 4), padded rows are zero
    ata = np.einsum("mki,mkj->mij", design, design) + 1e-9 * np.eye(4)
    atb = np.einsum("mki,mk->mi", design, h * w)
    coef = np.linalg.solve(ata, atb[..., None])[..., 0]
    resid = (h - np.einsum("mki,mi->mk", design, coef)) * w
    rms = np.sqrt((resid ** 2).sum(1) / np.maximum(n - 4, 1))
    delta = np.where(ok, coef[:, 3], np.nan)
    return delta, rms
