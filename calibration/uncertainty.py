"""Parameter uncertainty of least-squares fits, and warnings when a fit is poorly pinned down.

Every calibration fit here is a least-squares problem: residuals ``r`` (pixels
or mm) of parameters ``x``, with Jacobian ``J = dr/dx`` at the optimum.  To
first order, with independent residuals of equal variance, the parameters'
covariance is ``s² (JᵀJ)⁻¹`` where ``s² = RSS / (m - n)`` estimates the
residual variance from the fit itself (``m`` residuals, ``n`` parameters).
This is what OpenCV's ``calibrateCameraExtended`` reports for the camera, and
what :func:`parameter_std` computes for any other fit (turntable axis, laser
plane, projector).

A parameter the data do not determine (a direction in which ``J`` is
singular) has no finite uncertainty: :func:`covariance_from_normal` reports it
as infinite instead of silently dropping that direction as a plain
pseudo-inverse does.

The figures are conditional on everything the fit held fixed (the turntable
axis on the camera, a laser plane on the board poses), so they are a lower
bound on the real error whenever those inputs are themselves uncertain.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = [
    "AXIS_DEG_WARN",
    "AXIS_MM_WARN",
    "CENTRE_REL_WARN",
    "DISTORTION_PX_WARN",
    "FOCAL_REL_WARN",
    "PLANE_DEG_WARN",
    "PLANE_MM_WARN",
    "conditioning_warnings",
    "covariance_from_normal",
    "distortion_std_px",
    "fit_warnings",
    "parameter_covariance",
    "parameter_std",
    "tangent_angle_std_deg",
]

FOCAL_REL_WARN = 0.003
"""A focal length whose σ exceeds this fraction of it (0.3 %) gets a warning."""
CENTRE_REL_WARN = 0.003
"""A principal point coordinate whose σ exceeds this fraction of the image size gets a warning."""
DISTORTION_PX_WARN = 1.0
"""Lens distortion uncertain by more than this at the image corners (pixels) gets a warning."""

# Relative singular value below which a (column-scaled) direction counts as undetermined.
_RANK_RCOND = 1e-9


def covariance_from_normal(normal: np.ndarray, s2: float) -> np.ndarray:
    """Covariance ``s² N⁻¹`` of a normal matrix, infinite where ``N`` is singular.

    Parameters
    ----------
    normal : (n, n) array
        The normal matrix ``JᵀJ`` (or a Schur complement of it), in the
        parameters' units.
    s2 : float
        Residual variance ``s²`` (residual units squared).

    Returns
    -------
    (n, n) array
        The covariance.  Columns are scaled to unit diagonal before the rank
        check, so parameters of different units (px and unitless distortion)
        are judged alike; a parameter with a noticeable share (1e-6) in a
        direction whose relative eigenvalue is under 1e-9 gets an infinite
        variance (and infinite covariances), as does one with a zero column.
    """
    a = np.asarray(normal, dtype=np.float64)
    n = a.shape[0]
    if a.shape != (n, n):
        raise ValueError(f"normal matrix must be square, got {a.shape}")
    diag = np.diag(a).copy()
    dead = ~(diag > 0)
    scale = np.where(dead, 1.0, np.sqrt(np.where(dead, 1.0, diag)))
    scaled = a / np.outer(scale, scale)
    scaled[dead, :] = 0.0
    scaled[:, dead] = 0.0
    w, v = np.linalg.eigh(0.5 * (scaled + scaled.T))
    keep = w > _RANK_RCOND * max(float(w.max(initial=0.0)), 1e-300)
    inv = (v[:, keep] / w[keep]) @ v[:, keep].T
    cov = float(s2) * inv / np.outer(scale, scale)
    # A parameter that moves along an undetermined direction is itself undetermined.
    null_share = np.sum(v[:, ~keep] ** 2, axis=1)
    bad = dead | (null_share > 1e-6)
    cov[bad, :] = np.inf
    cov[:, bad] = np.inf
    return cov


def parameter_covariance(jacobian: np.ndarray, residuals: np.ndarray,
                         n_params: int | None = None) -> np.ndarray:
    """Covariance of least-squares parameters, ``s² (JᵀJ)⁻¹`` with ``s² = RSS / (m - n)``.

    Parameters
    ----------
    jacobian : (m, k) array
        Derivatives of the ``m`` residuals with respect to the ``k``
        parameters, at the optimum.
    residuals : (m,) array
        The residuals at the optimum (any unit: pixels, mm).
    n_params : int or None
        Parameters fitted, for the degrees of freedom ``m - n``; default ``k``.
        Give it when the fit had more parameters than ``jacobian`` has columns
        (e.g. the Jacobian of the camera's intrinsics with the poses left out).

    Returns
    -------
    (k, k) array
        Covariance, parameter units squared; ``inf`` rows and columns for
        parameters the data do not determine (see :func:`covariance_from_normal`),
        all ``inf`` when ``m <= n``.
    """
    j = np.asarray(jacobian, dtype=np.float64)
    r = np.asarray(residuals, dtype=np.float64).reshape(-1)
    if j.ndim != 2 or j.shape[0] != r.size:
        raise ValueError(f"jacobian must be (m, k) with m = {r.size} residuals, got {j.shape}")
    n = j.shape[1] if n_params is None else int(n_params)
    dof = r.size - n
    if dof <= 0:
        return np.full((j.shape[1], j.shape[1]), np.inf)
    return covariance_from_normal(j.T @ j, float(r @ r) / dof)


def parameter_std(jacobian: np.ndarray, residuals: np.ndarray,
                  n_params: int | None = None) -> np.ndarray:
    """Standard deviation of each least-squares parameter.

    Parameters
    ----------
    jacobian : (m, k) array
        Derivatives of the residuals with respect to the parameters, at the optimum.
    residuals : (m,) array
        The residuals at the optimum.
    n_params : int or None
        Parameters fitted, for the degrees of freedom; default ``k``.

    Returns
    -------
    (k,) array
        ``sqrt(diag(s² (JᵀJ)⁻¹))``, in each parameter's unit; ``inf`` for a
        parameter the data do not determine.

    Examples
    --------
    A straight line ``y = a x + b`` fitted to noisy points:

    >>> x = np.linspace(0.0, 1.0, 50)
    >>> y = 2.0 * x + 1.0 + np.random.default_rng(0).normal(0.0, 0.1, 50)
    >>> j = np.column_stack([x, np.ones_like(x)])
    >>> coef = np.linalg.lstsq(j, y, rcond=None)[0]
    >>> std = parameter_std(j, j @ coef - y)   # about [0.05, 0.03]
    """
    return np.sqrt(np.diag(parameter_covariance(jacobian, residuals, n_params)))


def tangent_angle_std_deg(cov: np.ndarray) -> float:
    """RMS angle (degrees) of a unit vector's error from the covariance of its tangent part.

    Parameters
    ----------
    cov : (2, 2) or (3, 3) array
        Covariance of the small rotation of a unit vector in two tangent
        directions (radians²), or of the vector itself (unitless²; its
        component along the vector is second order).

    Returns
    -------
    float
        ``sqrt(trace(cov))`` in degrees: the RMS angle between the estimate
        and the truth.
    """
    return float(np.degrees(np.sqrt(max(float(np.trace(np.asarray(cov))), 0.0))))


def distortion_std_px(matrix: np.ndarray, image_size: tuple[int, int],
                      distortion_cov: np.ndarray) -> float:
    """How far the lens distortion is uncertain at the image corners, pixels.

    The coefficients ``(k1, k2, p1, p2, k3)`` are strongly correlated (``k2``
    and ``k3`` nearly cancel over the image), so each one's σ says little; the
    displacement they give together at the image corners is what matters.

    Parameters
    ----------
    matrix : (3, 3) array
        Camera matrix, pixels.
    image_size : (int, int)
        ``(width, height)``, pixels.
    distortion_cov : (5, 5) array
        Covariance of ``(k1, k2, p1, p2, k3)``.

    Returns
    -------
    float
        The largest, over the four image corners and both image axes, σ of
        the distortion displacement (pixels; inf when a coefficient is
        undetermined).  The corners are taken at their undistorted normalized
        coordinates ``((u - cx) / fx, (v - cy) / fy)``, a first-order
        approximation adequate for an uncertainty.
    """
    m = np.asarray(matrix, dtype=np.float64)
    cov = np.asarray(distortion_cov, dtype=np.float64)
    if not np.all(np.isfinite(cov)):
        return float("inf")
    w, h = image_size
    worst = 0.0
    for u, v in ((0.0, 0.0), (w - 1.0, 0.0), (0.0, h - 1.0), (w - 1.0, h - 1.0)):
        x, y = (u - m[0, 2]) / m[0, 0], (v - m[1, 2]) / m[1, 1]
        r2 = x * x + y * y
        # d(displacement)/d(k1, k2, p1, p2, k3), OpenCV's model, times the focal lengths.
        gu = m[0, 0] * np.array([x * r2, x * r2**2, 2 * x * y, r2 + 2 * x * x, x * r2**3])
        gv = m[1, 1] * np.array([y * r2, y * r2**2, r2 + 2 * y * y, 2 * x * y, y * r2**3])
        worst = max(worst, float(gu @ cov @ gu), float(gv @ cov @ gv))
    return float(np.sqrt(worst))


def conditioning_warnings(matrix: np.ndarray, image_size: tuple[int, int],
                          std: Mapping[str, float], *, what: str = "camera") -> list[str]:
    """Warnings, in words, for camera (or projector) intrinsics the views leave uncertain.

    Parameters
    ----------
    matrix : (3, 3) array
        Fitted camera matrix, pixels.
    image_size : (int, int)
        ``(width, height)``, pixels.
    std : mapping of str to float
        Standard deviations: ``"fx"``, ``"fy"``, ``"cx"``, ``"cy"`` (pixels)
        and, optionally, ``"distortion_px"`` (from :func:`distortion_std_px`).
        Missing keys are not checked; NaN or inf counts as undetermined.
    what : str
        What was calibrated, for the messages (``"camera"``, ``"projector"``).

    Returns
    -------
    list of str
        One line per problem, e.g. ``"fx is uncertain by 0.8 % (σ 5.1 px): the
        views do not pin the focal length down; add views tilted 30-45° toward
        the corners"``; empty for a well-conditioned set.  Thresholds:
        `FOCAL_REL_WARN`, `CENTRE_REL_WARN`, `DISTORTION_PX_WARN`.
    """
    m = np.asarray(matrix, dtype=np.float64)
    views = "views" if what == "camera" else f"{what} views"

    def by(pairs: list[tuple[str, float, float]], of: str) -> str:
        # fx and fy move together: one figure, the worse one's.
        names = " and ".join(p[0] for p in pairs)
        verb = "are" if len(pairs) > 1 else "is"
        _, s, ref = max(pairs, key=lambda p: p[1] / p[2] if np.isfinite(p[1]) else np.inf)
        if not np.isfinite(s):
            return f"{names} {verb} not determined"
        return f"{names} {verb} uncertain by {100 * s / ref:.2g} %{of} (σ {s:.2g} px)"

    out = []
    focal = [(n, float(std[n]), m[i, i]) for i, n in enumerate(("fx", "fy")) if n in std]
    bad = [(n, s, f) for n, s, f in focal if not s <= FOCAL_REL_WARN * f]
    if bad:
        out.append(f"{by(bad, '')}: the {views} do not pin the focal length down; "
                   "add views tilted 30-45° toward the corners")
    for n, size, axis, tilt in (("cx", image_size[0], "width", "left and right"),
                                ("cy", image_size[1], "height", "up and down")):
        s = float(std.get(n, 0.0))
        if not s <= CENTRE_REL_WARN * size:
            out.append(f"{by([(n, s, size)], f' of the image {axis}')}: the {views} do "
                       f"not pin the image centre down; add views tilted 30-45° {tilt}")
    s = float(std.get("distortion_px", 0.0))
    if not s <= DISTORTION_PX_WARN:
        sd = f"uncertain by {s:.2g} px" if np.isfinite(s) else "not determined"
        out.append(f"the lens distortion is {sd} at the image corners: add views with "
                   "the board near the corners of the image (or fix k3)")
    return out


AXIS_DEG_WARN = 0.05
"""Turntable axis direction σ (degrees) above which the calibration warns."""
AXIS_MM_WARN = 0.1
"""Turntable axis position σ (mm) above which the calibration warns."""
PLANE_DEG_WARN = 0.05
"""Laser plane normal σ (degrees) above which the calibration warns."""
PLANE_MM_WARN = 0.05
"""Laser plane distance σ (mm) above which the calibration warns."""


def fit_warnings(axis: tuple[float, float] | None = None,
                 planes: Mapping[str, tuple[float, float]] | None = None) -> list[str]:
    """Warnings, in words, for a turntable axis or laser planes the views leave uncertain.

    Parameters
    ----------
    axis : (float, float) or None
        σ of the axis direction (degrees) and of its position (mm).
    planes : mapping of str to (float, float) or None
        Per laser name: σ of the plane's normal (degrees) and distance (mm).

    Returns
    -------
    list of str
        One line per problem, prefixed ``"turntable: "`` or ``"laser NAME: "``;
        thresholds `AXIS_DEG_WARN`, `AXIS_MM_WARN`, `PLANE_DEG_WARN`,
        `PLANE_MM_WARN` (the accuracy bars of the calibration).
    """
    out = []
    if axis is not None:
        deg, mm = axis
        if not (deg <= AXIS_DEG_WARN and mm <= AXIS_MM_WARN):
            out.append(f"turntable: the axis is uncertain (direction σ {deg:.2g}°, position σ "
                       f"{mm:.2g} mm): turn the table through more angles, over a wider range, "
                       "with the whole board in view")
    for name, (deg, mm) in (planes or {}).items():
        if not (deg <= PLANE_DEG_WARN and mm <= PLANE_MM_WARN):
            out.append(f"laser {name}: the plane is uncertain (normal σ {deg:.2g}°, distance σ "
                       f"{mm:.2g} mm): stand the board where more of the laser line crosses it")
    return out
